"""Which ``layout.TaskSpec`` a dataset was made for: from the files' ``brs_jax_task_spec`` attribute (written by
our simulator and by ``convert``), else from a reference task name.

The spec fixes the normalisation (point-cloud box, base-velocity range, goal range), so training, the
simulator and deployment must agree on it; this module is the one place that decides.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import h5py

from brs_jax import config, layout
from brs_jax.data import keys
from brs_jax.data.h5io import DataError


def task_spec_to_json(spec: layout.TaskSpec) -> str:
    """The value to store in a file's root attribute ``brs_jax_task_spec``."""
    return json.dumps(config.to_dict(spec), sort_keys=True)


def task_spec_from_json(text: str | bytes, where: str = "<json>") -> layout.TaskSpec:
    """Strict inverse of :func:`task_spec_to_json`: unknown or ill-typed fields are an error."""
    if isinstance(text, bytes):
        text = text.decode()
    try:
        return config.from_dict(layout.TaskSpec, json.loads(text), "TaskSpec")
    except (json.JSONDecodeError, config.ConfigError, TypeError) as e:
        raise DataError(
            f"{where}: attribute {keys.ATTR_TASK_SPEC!r} is not a valid TaskSpec JSON: {e}"
        ) from e


def file_task_spec(path: str | os.PathLike) -> layout.TaskSpec | None:
    """The spec stored in the file's root attribute, or None."""
    path = os.fspath(path)
    with h5py.File(path, "r") as f:
        if keys.ATTR_TASK_SPEC not in f.attrs:
            return None
        return task_spec_from_json(f.attrs[keys.ATTR_TASK_SPEC], path)


def resolve_task_spec(paths: Sequence[str], task: str = "") -> layout.TaskSpec:
    """The dataset's TaskSpec: the files' attribute when present (all files must agree, and a reference
    ``task`` name, if given, must match it), else ``layout.REFERENCE_TASKS[task]``."""
    found: dict[layout.TaskSpec, list[str]] = {}
    for p in paths:
        spec = file_task_spec(p)
        if spec is not None:
            found.setdefault(spec, []).append(p)
    if len(found) > 1:
        detail = "; ".join(f"{files[0]} (+{len(files) - 1} more): {s}" for s, files in found.items())
        raise DataError(f"files carry different {keys.ATTR_TASK_SPEC!r} attributes: {detail}")
    if found:
        (spec,) = found
        ref = layout.REFERENCE_TASKS.get(task)
        if ref is not None and ref != spec:
            raise DataError(
                f"DataConfig.task={task!r} names a reference task whose spec differs from the files' "
                f"{keys.ATTR_TASK_SPEC!r} attribute: {ref} != {spec}; leave task empty or fix the files"
            )
        return spec
    if task in layout.REFERENCE_TASKS:
        return layout.REFERENCE_TASKS[task]
    raise DataError(
        f"cannot tell the task of {len(paths)} file(s) (e.g. {paths[0] if paths else '-'}): they carry no "
        f"{keys.ATTR_TASK_SPEC!r} attribute and task={task!r} is not one of {sorted(layout.REFERENCE_TASKS)}; "
        "pass the task name (DataConfig.task / --task)"
    )
