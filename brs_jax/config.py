"""Config mechanics shared by every entry point: experiment files, command-line overrides, JSON round trips
and diffs.

Configs are nested frozen dataclasses, so they are hashable and can be passed to ``jax.jit`` as static
arguments. An experiment file under ``configs/`` defines ``get_config()`` returning one; the command line
overrides any leaf with ``path.to.field=value``.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """An unknown field, a value of the wrong type, or a config file that cannot be loaded."""


def import_config_module(path: str | Path) -> types.ModuleType:
    """Import a config file (under ``configs/``, not a package) as a fresh module."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    spec = importlib.util.spec_from_file_location(f"brs_jax_config_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"cannot import config file {str(path)!r}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_config_file(path: str | Path) -> Any:
    """Import an experiment file and return its ``get_config()``."""
    module = import_config_module(path)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {str(path)!r} defines no get_config()")
    cfg = module.get_config()
    if not dataclasses.is_dataclass(cfg):
        raise ConfigError(f"{str(path)!r}: get_config() must return a dataclass, got {type(cfg).__name__}")
    return cfg


def field_names(cfg: Any) -> list[str]:
    """Every leaf path of a nested dataclass config, e.g. ``model.embed_dim``."""
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out += [f"{f.name}.{p}" for p in field_names(v)]
        else:
            out.append(f.name)
    return out


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Convert ``value`` (a Python literal or a string from the command line) to type ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{path}: {value!r} matches none of {tp}: {errors}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: {value!r} is not one of {list(args)}")
        return value
    if origin is tuple:
        if isinstance(value, str | int | float):
            value = (value,)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a tuple, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value)))
        )
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{path}: expected a bool, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an int, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a float, got {value!r}")
        return float(value)
    if tp is str:
        return str(value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return from_dict(tp, value, path)
        raise ConfigError(f"{path}: expected a {tp.__name__} section, got {value!r}")
    return value


def _parse_literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare word, e.g. a Literal choice or a path


def replace_path(cfg: Any, path: str, value: Any, _root: Any = None, _prefix: str = "") -> Any:
    """A copy of ``cfg`` with the leaf at dotted ``path`` set to ``value`` (coerced to the field's type)."""
    root = cfg if _root is None else _root
    head, _, rest = path.partition(".")
    full = _prefix + path
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names:
        raise ConfigError(f"unknown config field {full!r}; valid fields: {', '.join(field_names(root))}")
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"config field {_prefix + head!r} is a leaf; {full!r} does not exist")
        new = replace_path(current, rest, value, root, f"{_prefix}{head}.")
    else:
        if dataclasses.is_dataclass(current) and not isinstance(value, Mapping | type(current)):
            raise ConfigError(
                f"{full!r} is a section; set one of its fields: {', '.join(field_names(current))}"
            )
        new = _coerce(value, _hints(type(cfg))[head], full)
    return dataclasses.replace(cfg, **{head: new})


def apply_overrides(cfg: Any, overrides: Iterable[str]) -> Any:
    """Apply ``path=value`` strings, e.g. ``train.batch_size=64`` or ``model.unet_down_dims=(32,64)``."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like path.to.field=value")
        path, _, text = item.partition("=")
        cfg = replace_path(cfg, path.strip(), _parse_literal(text.strip()))
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready dict (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, Mapping):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


def from_dict(cls: type, d: Mapping[str, Any], where: str = "") -> Any:
    """Strict inverse of :func:`to_dict`: unknown or ill-typed fields raise :class:`ConfigError`."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown fields {unknown}; valid: {sorted(names)}")
    hints = _hints(cls)
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in d.items()}
    return cls(**kwargs)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=1)


def diff(a: Any, b: Any) -> list[str]:
    """Leaf paths whose values differ, as ``path: a -> b``."""
    da, db = _flatten(to_dict(a)), _flatten(to_dict(b))
    return [
        f"{k}: {da.get(k)!r} -> {db.get(k)!r}" for k in sorted(set(da) | set(db)) if da.get(k) != db.get(k)
    ]


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
