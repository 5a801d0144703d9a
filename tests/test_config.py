"""Config mechanics: overrides, strict round trips, diffs."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest

from brs_jax.config import ConfigError, apply_overrides, diff, from_dict, load_config_file, to_dict


@dataclasses.dataclass(frozen=True)
class Inner:
    width: int = 4
    dims: tuple[int, ...] = (64, 128)
    mode: Literal["a", "b"] = "a"
    lr: float = 1e-3
    path: str | None = None


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    flag: bool = False


def test_overrides_coerce_types():
    cfg = apply_overrides(
        Outer(),
        [
            "inner.width=8",
            "inner.dims=(32,64,96)",
            "inner.mode=b",
            "flag=true",
            "inner.lr=1",
            "inner.path=/tmp/x",
        ],
    )
    assert cfg.inner == Inner(8, (32, 64, 96), "b", 1.0, "/tmp/x") and cfg.flag is True
    assert hash(cfg)  # usable as a static jit argument


def test_unknown_field_lists_valid_ones():
    with pytest.raises(ConfigError, match=r"inner\.width"):
        apply_overrides(Outer(), ["inner.widht=3"])
    with pytest.raises(ConfigError, match="not one of"):
        apply_overrides(Outer(), ["inner.mode=c"])
    with pytest.raises(ConfigError, match="expected an int"):
        apply_overrides(Outer(), ["inner.width=2.5"])
    with pytest.raises(ConfigError, match="section"):
        apply_overrides(Outer(), ["inner=3"])


def test_round_trip_and_diff():
    cfg = apply_overrides(Outer(), ["inner.width=8"])
    assert from_dict(Outer, to_dict(cfg)) == cfg
    assert diff(Outer(), cfg) == ["inner.width: 4 -> 8"]
    bad = to_dict(cfg)
    bad["inner"]["extra"] = 1
    with pytest.raises(ConfigError, match="extra"):
        from_dict(Outer, bad)


def test_load_config_file(tmp_path):
    p = tmp_path / "exp.py"
    p.write_text("from tests.test_config import Outer\ndef get_config():\n    return Outer(flag=True)\n")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config_file(tmp_path / "nope.py")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="get_config"):
        load_config_file(tmp_path / "empty.py")
