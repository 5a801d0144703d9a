"""Integrity checks of BRS files: every problem found, each naming the file, the episode, the key, what was
expected and what was found.

``verify_files`` is what ``python -m brs_jax.data verify`` prints and what the training loader runs before it
builds anything, so training never starts on bad data silently. The cheap mode opens every object (a corrupt
header is named by its key), reads structure, shapes, dtypes, the low-dimensional values (NaN/inf, and the
robot's physical ranges of ``brs_jax.observation``) and the point clouds' padding masks (episodes without a
single real point); ``deep=True`` also scans every point cloud for NaN/inf.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Sequence
from typing import Literal

import h5py
import numpy as np

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.data.h5io import (
    DataError,
    DataReadError,
    dataset_names,
    demo_names,
    detect_layout,
    episode_length,
    read_object,
    read_values,
    reading,
)
from brs_jax.data.taskspec import task_spec_from_json
from brs_jax.observation import PHYSICAL_RANGES


@dataclasses.dataclass(frozen=True)
class Problem:
    """One finding. ``severity="error"`` stops training; a ``"warning"`` is printed and training goes on."""

    file: str
    key: str
    expected: str
    found: str
    episode: str = ""
    severity: Literal["error", "warning"] = "error"

    def __str__(self) -> str:
        where = f"{self.file}:{self.episode}" if self.episode else self.file
        key = f" [{self.key}]" if self.key else ""
        return f"{self.severity}: {where}{key}: expected {self.expected}, found {self.found}"


def raise_on_errors(problems: Sequence[Problem], what: str = "data") -> None:
    """Raise one :class:`DataError` listing every error (warnings alone pass)."""
    errors = [p for p in problems if p.severity == "error"]
    if errors:
        lines = "\n  ".join(str(p) for p in errors)
        raise DataError(
            f"{len(errors)} problem(s) in the {what}; fix or remove these files "
            f"(`python -m brs_jax.data verify` lists them):\n  {lines}"
        )


# Trailing shape per key: an int is exact, ("min", n) at least n columns, a str a size shared across keys.
_Dim = int | tuple[str, int] | str


@dataclasses.dataclass(frozen=True)
class _Spec:
    key: str
    trailing: tuple[_Dim, ...]
    kind: Literal["float", "uint8", "bool"] = "float"
    scalar_ok: bool = False  # grippers: (T,) or (T, 1)
    physical: str = ""  # the proprioception key whose physical range the values must lie in


# Values beyond the physical range by more than this many times its width are no reading or command of that
# joint at all (garbage, other units, 3e38): an error. Values just beyond the range are a warning (a real
# recording may hold a few, e.g. JoyLo targets past a joint limit that the robot clips).
_GARBAGE_SPANS = 1.0
_ACTION_PHYSICAL = {"mobile_base": "odom/base_velocity", **{k: f"qpos/{k}" for k in layout.ACTION_KEYS[1:]}}
_LOWDIM_SPECS = (
    _Spec(keys.joint_state("left_arm"), (("min", 6),), physical="qpos/left_arm"),
    _Spec(keys.joint_state("right_arm"), (("min", 6),), physical="qpos/right_arm"),
    _Spec(keys.joint_state("torso"), (("min", 4),), physical="qpos/torso"),
    _Spec(keys.gripper_state("left_gripper"), (), scalar_ok=True, physical="qpos/left_gripper"),
    _Spec(keys.gripper_state("right_gripper"), (), scalar_ok=True, physical="qpos/right_gripper"),
    *(
        _Spec(
            keys.ACTION[k],
            () if layout.ACTION_DIMS[k] == 1 else (("min", layout.ACTION_DIMS[k]),),
            scalar_ok=layout.ACTION_DIMS[k] == 1,
            physical=_ACTION_PHYSICAL[k],
        )
        for k in layout.ACTION_KEYS
    ),
)
_ODOM_TRAINING = _Spec(keys.ODOM_BASE_VELOCITY, (3,), physical="odom/base_velocity")
_ODOM_RAW = (_Spec(keys.ODOM_LINEAR_VELOCITY, (3,)), _Spec(keys.ODOM_ANGULAR_VELOCITY, (3,)))
_PCD_SPECS = (
    _Spec(keys.PCD_XYZ, ("N", 3)),
    _Spec(keys.PCD_RGB, ("N", 3), "uint8"),
    _Spec(keys.PCD_MASK, ("N",), "bool"),
)
_GOAL_SPEC = _Spec(keys.GOAL, ("G",))
_GRIPPER_KEYS = (
    *(keys.gripper_state(s) for s in keys.GRIPPER_SIDES),
    *(keys.ACTION[s] for s in keys.GRIPPER_SIDES),
)
_CHUNK_FRAMES = 256  # point-cloud frames read at a time by the deep scan


def _fmt_trailing(spec: _Spec) -> str:
    dims = ["T"]
    for d in spec.trailing:
        dims.append(f">={d[1]}" if isinstance(d, tuple) else str(d))
    shape = f"({', '.join(dims)}{',' if len(dims) == 1 else ''})"
    if spec.scalar_ok:
        shape += " or (T, 1)"
    return f"{shape} {spec.kind}"


def _kind_ok(dtype: np.dtype, kind: str) -> bool:
    if kind == "float":
        return np.issubdtype(dtype, np.floating)
    if kind == "uint8":
        return dtype == np.uint8
    return dtype == np.bool_


def _nonfinite(x: np.ndarray, first_step: int = 0) -> str | None:
    """None if all finite, else the counts and the first bad element (``x`` starts at step ``first_step``)."""
    bad = ~np.isfinite(x)
    if not bad.any():
        return None
    first = np.unravel_index(int(np.argmax(bad)), x.shape)
    index = (int(first[0]) + first_step, *(int(i) for i in first[1:]))
    return (
        f"{int(np.isnan(x).sum())} NaN and {int(np.isinf(x).sum())} inf values (first at step {index[0]}, "
        f"index {index})"
    )


class _EpisodeChecker:
    def __init__(self, file: str, episode: str, group: h5py.Group, layout_: str, deep: bool, min_length: int):
        self.file, self.episode, self.g, self.layout, self.deep = file, episode, group, layout_, deep
        self.min_length = min_length
        self.problems: list[Problem] = []
        self.T = episode_length(group)
        self.sizes: dict[str, int] = {}

    def add(self, key: str, expected: str, found: str, severity: str = "error") -> None:
        self.problems.append(Problem(self.file, key, expected, found, self.episode, severity))  # type: ignore[arg-type]

    def check_spec(self, spec: _Spec, *, values: bool) -> bool:
        """Shape/dtype of one key (and NaN/inf and the physical range if ``values``). False if the key is
        unusable."""
        if spec.key not in self.g or not isinstance(read_object(self.g, spec.key), h5py.Dataset):
            self.add(spec.key, f"dataset of shape {_fmt_trailing(spec)}", "missing key")
            return False
        d = read_object(self.g, spec.key)
        shape, ok = d.shape, True
        trailing = shape[1:]
        if spec.scalar_ok and trailing == (1,):
            trailing = ()
        if len(trailing) != len(spec.trailing):
            ok = False
        else:
            for want, got in zip(spec.trailing, trailing):
                if isinstance(want, int):
                    ok &= got == want
                elif isinstance(want, tuple):
                    ok &= got >= want[1]
                else:
                    ok &= self.sizes.setdefault(want, got) == got
        if not _kind_ok(d.dtype, spec.kind):
            ok = False
        if not ok:
            self.add(spec.key, _fmt_trailing(spec), f"{shape} {d.dtype}")
            return False
        if values and spec.kind == "float":
            x = read_values(self.g, spec.key)
            bad = _nonfinite(x)
            if bad:
                self.add(spec.key, "finite values", bad)
                return False
            if spec.physical:
                return self.check_range(spec, x)
        return True

    def check_range(self, spec: _Spec, x: np.ndarray) -> bool:
        """Values of ``spec.key`` against the physical range of ``spec.physical`` (its first columns)."""
        r = PHYSICAL_RANGES[spec.physical]
        if x.ndim == 2 and len(r.low) > 1:
            x = x[:, : len(r.low)]
        levels = [(_GARBAGE_SPANS, "error")]
        if len(r.low) > 1:  # grippers get their stroke-range warnings from check_grippers
            levels.append((0.0, "warning"))
        for slack, severity in levels:
            bad = r.outside(x, slack)
            if bad is not None:
                count, index, value = bad
                self.add(
                    spec.key,
                    f"values in {r.bounds(index, slack)}"
                    + (f", the robot's range widened by {slack:g}× its width" if slack else ""),
                    f"{count} value(s) outside, the first {value:.6g} at step {index[0]}, index {index}",
                    severity,
                )
                return severity != "error"
        return True

    def check_padding(self) -> None:
        """Point clouds without a real point: an error if every frame is so, a warning for some frames."""
        d = read_object(self.g, keys.PCD_MASK)
        with reading(self.file, self.episode, keys.PCD_MASK):
            real = np.concatenate(
                [d[s : s + _CHUNK_FRAMES].any(axis=1) for s in range(0, d.shape[0], _CHUNK_FRAMES)]
            )
        empty = np.flatnonzero(~real)
        if len(empty) == len(real):
            self.add(
                keys.PCD_MASK,
                "at least one real point (mask True) in the episode's clouds",
                f"all {len(real)} frames are padding only (an empty point cloud everywhere)",
            )
        elif len(empty):
            self.add(
                keys.PCD_MASK,
                "at least one real point per frame",
                f"{len(empty)} of {len(real)} frames are padding only, the first at step {int(empty[0])}",
                "warning",
            )

    def check_lengths(self) -> None:
        for name in dataset_names(self.g):
            d = read_object(self.g, name)
            n = d.shape[0] if d.ndim else None
            if n != self.T:
                self.add(name, f"{self.T} steps on the first axis (the episode length)", f"shape {d.shape}")

    def check_pointcloud_values(self) -> None:
        d = read_object(self.g, keys.PCD_XYZ)
        for start in range(0, d.shape[0], _CHUNK_FRAMES):
            with reading(self.file, self.episode, keys.PCD_XYZ):
                chunk = d[start : start + _CHUNK_FRAMES]
            bad = _nonfinite(chunk, start)
            if bad:  # the first bad chunk is enough to name the problem
                self.add(keys.PCD_XYZ, "finite values", bad)
                return

    def check_grippers(self) -> None:
        for key in _GRIPPER_KEYS:
            if key in self.g:
                x = np.asarray(read_values(self.g, key), np.float64)
                if x.size and np.all(np.isfinite(x)) and (x.min() < -1e-6 or x.max() > 100.0 + 1e-6):
                    self.add(
                        key,
                        "gripper strokes in [0, 100] mm",
                        f"range [{x.min():.3g}, {x.max():.3g}]",
                        "warning",
                    )
                elif x.size > 1 and np.all(np.isfinite(x)) and x.max() <= 1.0 and x.min() < x.max():
                    self.add(
                        key,
                        "gripper strokes in [0, 100] mm (≤ 50 = closed)",
                        f"values in [{x.min():.3g}, {x.max():.3g}]: looks like [0, 1] commands, which "
                        "would all read as closed",
                        "warning",
                    )

    def run(self) -> tuple[list[Problem], str]:
        """Problems, and the episode's modality ("pointcloud", "goal", "both" or "" if unusable)."""
        if self.T == 0:
            self.add("", "a non-empty episode", "0 steps (empty episode)")
            return self.problems, ""
        if self.min_length > self.T:
            self.add("", f"at least {self.min_length} steps (the observation window)", f"{self.T} steps")
        self.check_lengths()
        for spec in _LOWDIM_SPECS:
            self.check_spec(spec, values=True)
        if keys.ODOM_BASE_VELOCITY in self.g or self.layout == keys.TRAINING:
            self.check_spec(_ODOM_TRAINING, values=True)
        else:
            for spec in _ODOM_RAW:
                self.check_spec(spec, values=True)
        has_goal = keys.GOAL in self.g
        has_pcd = any(k in self.g for k in keys.PCD_KEYS) or not has_goal
        if has_goal:
            self.check_spec(_GOAL_SPEC, values=True)
        if has_pcd:
            pcd_ok = all([self.check_spec(s, values=False) for s in _PCD_SPECS])
            if pcd_ok:
                self.check_padding()
            if pcd_ok and self.deep:
                self.check_pointcloud_values()
        self.check_grippers()
        modality = "both" if has_goal and has_pcd else "goal" if has_goal else "pointcloud"
        return self.problems, modality


def _episodes(f: h5py.File, layout_: str) -> Iterator[tuple[str, h5py.Group]]:
    if layout_ == keys.TRAINING:
        for n in demo_names(f):
            yield n, f[n]
    else:
        yield "", f


def verify_file(
    path: str, *, deep: bool = False, min_length: int = 1
) -> tuple[list[Problem], dict[str, str]]:
    """Problems of one file, and the modality of each of its episodes (keyed by episode name)."""
    problems: list[Problem] = []
    modalities: dict[str, str] = {}
    if not os.path.isfile(path):
        return [Problem(path, "", "a readable file", "no such file")], modalities
    if not h5py.is_hdf5(path):
        with open(path, "rb") as fh:
            head = fh.read(8)
        return [
            Problem(path, "", "an HDF5 file (signature \\x89HDF\\r\\n\\x1a\\n)", f"first bytes {head!r}")
        ], {}
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        return [Problem(path, "", "a complete HDF5 file", f"unreadable ({e}); truncated or corrupt?")], {}
    try:
        _verify_open_file(f, path, deep, min_length, problems, modalities)
    except DataReadError as e:  # an object outside the episodes' datasets (a demo group, the root)
        problems.append(_unreadable(e))
    finally:
        f.close()
    return problems, modalities


def _unreadable(e: DataReadError) -> Problem:
    return Problem(
        e.file, e.key, "a readable HDF5 object (header and data)",
        f"unreadable ({type(e.cause).__name__}: {e.cause}); the file is corrupt", e.episode,
    )  # fmt: skip


def _verify_open_file(
    f: h5py.File, path: str, deep: bool, min_length: int, problems: list[Problem], modalities: dict[str, str]
) -> None:
    layout_ = detect_layout(f)
    if layout_ is None:
        problems.append(Problem(path, "", "demo_* groups (training file) or obs/ + action/ (recording)",
                                f"top-level entries {sorted(f)}"))  # fmt: skip
        return
    if keys.ATTR_TASK_SPEC in f.attrs:
        try:
            task_spec_from_json(f.attrs[keys.ATTR_TASK_SPEC], path)
        except DataError as e:
            problems.append(Problem(path, f"@{keys.ATTR_TASK_SPEC}", "a TaskSpec as JSON", str(e)))
    if layout_ == keys.TRAINING and keys.ATTR_NUM_DEMOS in f.attrs:
        n = int(np.asarray(f.attrs[keys.ATTR_NUM_DEMOS]))
        if n != len(demo_names(f)):
            problems.append(Problem(path, f"@{keys.ATTR_NUM_DEMOS}", f"{len(demo_names(f))} (demo groups)", str(n),
                                    severity="warning"))  # fmt: skip
    for name, group in _episodes(f, layout_):
        try:
            found, modality = _EpisodeChecker(path, name, group, layout_, deep, min_length).run()
        except DataReadError as e:
            found, modality = [_unreadable(e)], ""
        except (
            OSError,
            RuntimeError,
            KeyError,
        ) as e:  # raw h5py errors outside a named read: name the episode
            found, modality = [Problem(path, "", "readable datasets", f"read error: {e}", name)], ""
        problems += found
        modalities[name] = modality


def verify_files(paths: Sequence[str], *, deep: bool = False, min_length: int = 1) -> list[Problem]:
    """Every problem in ``paths`` (files only; see ``h5io.expand_paths``), including a dataset that mixes
    point-cloud and goal-only episodes. ``min_length``: the fewest steps an episode may have (the obs window)."""
    problems: list[Problem] = []
    modality_files: dict[str, list[str]] = {}
    for path in paths:
        found, modalities = verify_file(path, deep=deep, min_length=min_length)
        problems += found
        for ep, m in modalities.items():
            if m:
                modality_files.setdefault(m, []).append(f"{path}:{ep}" if ep else path)
    if len(modality_files) > 1:
        summary = ", ".join(f"{m}: {len(v)} (e.g. {v[0]})" for m, v in sorted(modality_files.items()))
        problems.append(
            Problem(
                "<dataset>", "", "every episode with the same observations (point cloud or goal)", summary
            )
        )
    return problems
