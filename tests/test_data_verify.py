"""Bad input: every problem is found and named (file, key, expected, found); training refuses to start."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from brs_jax import layout
from brs_jax.data import (
    DataConfig,
    DataError,
    TrainLoader,
    keys,
    synthetic,
    verify_files,
    write_training_file,
)
from brs_jax.data.cli import main as cli_main


def _good(seed=0, n=6):
    return synthetic.synthetic_episode(seed, n, num_points=(3, 5))


def _write(path, **changes):
    ep = _good()
    for k, v in changes.items():
        k = k.replace("__", "/")
        if v is None:
            del ep[k]
        else:
            ep[k] = v
    write_training_file(path, [ep])
    return str(path)


def _only(problems, severity="error"):
    found = [p for p in problems if p.severity == severity]
    assert len(found) == 1, [str(p) for p in problems]
    return found[0]


@pytest.fixture
def broken_dir(tmp_path):
    """A directory with one good file and one file per kind of damage."""
    d = tmp_path / "data"
    d.mkdir()
    files = {"good": _write(d / "good.hdf5")}
    files["missing"] = _write(d / "missing.hdf5", action__torso=None)
    files["shape"] = _write(
        d / "shape.hdf5", **{keys.joint_state("torso").replace("/", "__"): np.zeros((6, 3))}
    )
    nan = _good()[keys.ACTION["left_arm"]].copy()
    nan[4, 2] = np.nan
    files["nan"] = _write(d / "nan.hdf5", action__left_arm=nan)
    xyz = _good()[keys.PCD_XYZ].copy()
    xyz[2, 0, 1] = np.inf
    files["inf_pcd"] = _write(d / "inf_pcd.hdf5", **{keys.PCD_XYZ.replace("/", "__"): xyz})
    files["empty"] = str(d / "empty.hdf5")
    write_training_file(files["empty"], [{k: v[:0] for k, v in _good().items()}])
    files["short_episode"] = _write(d / "short_episode.hdf5")
    with h5py.File(files["short_episode"], "a") as f:  # the recorder stopped writing actions early
        data = f["demo_0/action/mobile_base"][:4]
        del f["demo_0/action/mobile_base"]
        f["demo_0/action/mobile_base"] = data
    files["truncated"] = _write(d / "truncated.hdf5")
    raw = (d / "truncated.hdf5").read_bytes()
    (d / "truncated.hdf5").write_bytes(raw[: len(raw) // 2])
    files["not_hdf5"] = str(d / "notes.h5")
    (d / "notes.h5").write_text("these are not the droids\n")
    return d, files


def test_each_kind_of_damage_is_named(broken_dir):
    _, f = broken_dir
    assert verify_files([f["good"]], deep=True) == []
    p = _only(verify_files([f["missing"]]))
    assert (p.file, p.episode, p.key, p.found) == (f["missing"], "demo_0", "action/torso", "missing key")
    assert "(T, >=4) float" in p.expected
    p = _only(verify_files([f["shape"]]))
    assert p.key == keys.joint_state("torso") and "(T, >=4)" in p.expected and "(6, 3) float64" in p.found
    p = _only(verify_files([f["nan"]]))
    assert (
        p.key == "action/left_arm"
        and p.expected == "finite values"
        and "1 NaN" in p.found
        and "step 4" in p.found
    )
    assert verify_files([f["inf_pcd"]]) == []  # the quick check leaves point-cloud values to the loader ...
    p = _only(verify_files([f["inf_pcd"]], deep=True))  # ... the deep one scans them
    assert p.key == keys.PCD_XYZ and "1 inf" in p.found and "step 2" in p.found
    p = _only(verify_files([f["empty"]]))
    assert "empty episode" in p.found
    p = _only(verify_files([f["short_episode"]]))
    assert p.key == "action/mobile_base" and "6 steps" in p.expected and "(4, 3)" in p.found
    p = _only(verify_files([f["truncated"]]))
    assert p.file == f["truncated"] and "truncated" in p.found
    p = _only(verify_files([f["not_hdf5"]]))
    assert "HDF5" in p.expected and "these ar" in p.found
    assert _only(verify_files([f["good"]], min_length=7)).expected.startswith("at least 7 steps")


def test_verify_cli_lists_every_problem_in_a_directory(broken_dir, capsys):
    d, f = broken_dir
    (d / "README.txt").write_text("notes")
    assert cli_main(["verify", str(d)]) == 1
    out = capsys.readouterr().out
    for name in ("missing", "shape", "nan", "inf_pcd", "empty", "short_episode", "truncated", "not_hdf5"):
        assert f[name] in out, name
    assert f["good"] + ":" not in out and "error: " + f["good"] not in out
    assert "9 file(s) checked: 8 error(s)" in out and "README.txt" in out
    assert cli_main(["verify", f["good"]]) == 0


def test_training_refuses_bad_data(broken_dir, tmp_path):
    d, f = broken_dir
    cfg = DataConfig(paths=(str(d),), task=synthetic.SYNTHETIC_TASK, num_points=5, cache_dir=str(tmp_path / "c"),
                     progress=False)  # fmt: skip
    with pytest.raises(DataError) as err:
        TrainLoader(cfg, 4)
    msg = str(err.value)
    assert "7 problem(s)" in msg and f["missing"] in msg and "action/torso" in msg and "missing key" in msg
    # NaN/inf in point clouds passes the quick check but stops the cache build, naming file, key and step.
    cfg = DataConfig(paths=(f["inf_pcd"],), task=synthetic.SYNTHETIC_TASK, num_points=5,
                     cache_dir=str(tmp_path / "c"), progress=False)  # fmt: skip
    with pytest.raises(
        DataError, match=r"inf_pcd.hdf5:demo_0: 'obs/point_cloud/fused/xyz' has NaN/inf .* step 2"
    ):
        TrainLoader(cfg, 4)


def test_warnings_do_not_stop_training(tmp_path):
    ep = _good()
    ep[keys.ACTION["left_gripper"]] = np.linspace(0, 1, 6)  # [0, 1] commands instead of strokes
    path = tmp_path / "w.hdf5"
    write_training_file(path, [ep, _good(1)], file_attrs={keys.ATTR_NUM_DEMOS: 3})
    problems = verify_files([str(path)])
    assert {p.severity for p in problems} == {"warning"} and len(problems) == 2
    assert any("looks like [0, 1] commands" in p.found for p in problems)
    cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=5, cache_dir=str(tmp_path / "c"),
                     progress=False)  # fmt: skip
    assert TrainLoader(cfg, 2).num_windows > 0


def test_mixed_modalities_and_bad_task_attribute(tmp_path):
    a, b = tmp_path / "pcd.hdf5", tmp_path / "goal.hdf5"
    synthetic.write_synthetic_training_file(a, num_demos=1, num_points=(2, 3))
    synthetic.write_synthetic_training_file(b, num_demos=1, goal_dim=3, pointcloud=False)
    p = _only(verify_files([str(a), str(b)]))
    assert "same observations" in p.expected and "goal: 1" in p.found and "pointcloud: 1" in p.found
    with h5py.File(b, "a") as f:
        f.attrs[keys.ATTR_TASK_SPEC] = '{"pcd_x_range": [0, 1]}'
    p = _only(verify_files([str(b)]))
    assert p.key == "@" + keys.ATTR_TASK_SPEC and "TaskSpec" in p.found


def _corrupt_object_header(path, key):
    """Overwrite the object header of ``key`` (found with h5py's low-level API) in a file written by the
    project's writer: what a disk or a copy gone wrong does to one dataset."""
    with h5py.File(path, "r") as f:
        addr = h5py.h5o.get_info(f[key].id).addr
    raw = bytearray((path).read_bytes())
    raw[addr : addr + 16] = b"\xff" * 16
    path.write_bytes(bytes(raw))


def _problem(path, episode, key, severity="error"):
    p = _only(verify_files([str(path)]), severity)
    assert (p.file, p.episode, p.key) == (str(path), episode, key), str(p)
    return p


def test_corrupt_header_huge_values_and_empty_clouds_are_named_by_file_episode_and_key(tmp_path, capsys):
    from brs_jax.train import main as train_main

    corrupt, huge, empty = tmp_path / "corrupt.hdf5", tmp_path / "huge.hdf5", tmp_path / "empty_clouds.hdf5"
    write_training_file(corrupt, [_good(0), _good(1)])
    _corrupt_object_header(corrupt, "demo_1/action/torso")
    torso = _good()[keys.ACTION["torso"]].copy()
    torso[3, 1] = 3e38  # finite: passes a NaN/inf check, overflows float32 normalisation
    _write(huge, action__torso=torso)
    mask = _good()[keys.PCD_MASK]
    _write(empty, **{keys.PCD_MASK.replace("/", "__"): np.zeros_like(mask)})

    p = _problem(corrupt, "demo_1", "action/torso")
    assert "bad object header" in p.found and "corrupt" in p.found
    p = _problem(huge, "demo_0", "action/torso")
    assert "3e+38 at step 3" in p.found and "rad" in p.expected
    p = _problem(empty, "demo_0", keys.PCD_MASK)
    assert "all 6 frames are padding only" in p.found

    expected = {
        corrupt: "demo_1 [action/torso]",
        huge: "demo_0 [action/torso]",
        empty: f"demo_0 [{keys.PCD_MASK}]",
    }
    for path, where in expected.items():
        cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=5,
                         cache_dir=str(tmp_path / "c"), progress=False)  # fmt: skip
        with pytest.raises(DataError) as err:
            TrainLoader(cfg, 2)
        assert f"{path}:{where}" in str(err.value)
        workdir = tmp_path / f"run_{path.stem}"
        argv = ["--config", str(Path(__file__).parents[1] / "configs" / "smoke.py"), "--workdir", str(workdir), f"data.paths=('{path}',)",
                f"data.cache_dir={tmp_path / 'c'}"]  # fmt: skip
        assert train_main(argv) == 1
        err = capsys.readouterr().err
        assert f"{path}:{where}" in err and "Traceback" not in err


def test_some_empty_clouds_and_values_just_past_a_limit_are_warnings(tmp_path):
    ep = _good()
    ep[keys.PCD_MASK] = ep[keys.PCD_MASK].copy()
    ep[keys.PCD_MASK][[1, 4]] = False
    arm = ep[keys.joint_state("left_arm")].copy()
    arm[2, 1] = layout.ARM_HIGH[1] + 0.5  # past the limit and its margin, but a joint reading
    ep[keys.joint_state("left_arm")] = arm
    path = tmp_path / "w.hdf5"
    write_training_file(path, [ep])
    problems = verify_files([str(path)])
    assert {p.severity for p in problems} == {"warning"}, [str(p) for p in problems]
    found = {p.key: p.found for p in problems}
    assert found[keys.PCD_MASK] == "2 of 6 frames are padding only, the first at step 1"
    assert "3.72" in found[keys.joint_state("left_arm")] and "step 2" in found[keys.joint_state("left_arm")]
