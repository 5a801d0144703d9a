"""Writers in the exact reference layouts (atomic), readers of both layouts, key names, task-spec attribute."""

from __future__ import annotations

import json
import os
import sys

import h5py
import numpy as np
import pytest

from brs_jax import layout
from brs_jax.data import (
    DataError,
    keys,
    list_episodes,
    read_attrs,
    read_episode,
    read_lowdim,
    resolve_task_spec,
    synthetic,
    task_spec_from_json,
    task_spec_to_json,
    write_recording,
    write_training_file,
)


def test_key_names_are_the_reference_layout():
    # Spelled out from wbvima_spec a.1 and hardware_spec f, so a typo in keys.py cannot go unnoticed.
    assert keys.joint_state("left_arm") == "obs/joint_state/left_arm/joint_position"
    assert keys.joint_state("torso", "stamp") == "obs/joint_state/torso/stamp"
    assert keys.gripper_state("right_gripper") == "obs/gripper_state/right_gripper/gripper_position"
    assert keys.PCD_KEYS == (
        "obs/point_cloud/fused/xyz", "obs/point_cloud/fused/rgb", "obs/point_cloud/fused/padding_mask",
    )  # fmt: skip
    assert keys.ODOM_BASE_VELOCITY == "obs/odom/base_velocity"
    assert keys.ODOM_LINEAR_VELOCITY == "obs/odom/linear_velocity"
    assert (
        keys.rgb_image("head") == "obs/rgb/head/img"
        and keys.depth_image("left_wrist") == "obs/depth/left_wrist/depth"
    )
    assert dict(keys.ACTION) == {k: f"action/{k}" for k in layout.ACTION_KEYS}
    assert (keys.ATTR_NUM_DEMOS, keys.ATTR_MERGING_TIME, keys.ATTR_MERGED_DATA_FILES) == (
        "num_demos", "merging_time", "merged_data_files",
    )  # fmt: skip


def test_package_import_is_light():
    import subprocess

    code = "import sys, brs_jax.data; print(sorted(m for m in ('jax', 'tensorflow_datasets', 'matplotlib') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_training_file_layout_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    eps = [synthetic.synthetic_episode(rng, n, num_points=(3, 5)) for n in (4, 6)]
    path = tmp_path / "merged.hdf5"
    write_training_file(
        path, eps, file_attrs={keys.ATTR_MERGED_DATA_FILES: ["a.h5", "b.h5"], "extra": 3},
        demo_attrs=[{"horizon": 4, "obs_freq/odom": 10.0}, {"horizon": 6, "obs_freq/odom": 10.0}],
    )  # fmt: skip
    with h5py.File(path, "r") as f:
        assert sorted(f) == ["demo_0", "demo_1"]
        assert int(f.attrs["num_demos"]) == 2 and f.attrs["extra"] == 3
        assert list(f.attrs["merged_data_files"]) == ["a.h5", "b.h5"]
        assert isinstance(f.attrs["merging_time"], str)
        assert f["demo_1"].attrs["horizon"] == 6 and f["demo_1"].attrs["obs_freq/odom"] == 10.0
        assert f["demo_0/obs/point_cloud/fused/xyz"].dtype == np.float32
        assert f["demo_0/obs/point_cloud/fused/padding_mask"].dtype == bool
        assert f["demo_0/action/left_arm"].dtype == np.float64
    refs = list_episodes(path)
    assert [(r.group, r.layout, r.length) for r in refs] == [
        ("demo_0", "training", 4),
        ("demo_1", "training", 6),
    ]
    for ref, ep in zip(refs, eps):
        back = read_episode(ref)
        assert set(back) == set(ep)
        for k in ep:
            assert back[k].dtype == ep[k].dtype and np.array_equal(back[k], ep[k]), k


def test_recording_layout_round_trip(tmp_path):
    ep = synthetic.synthetic_episode(3, 5, layout_=keys.RECORDING, images=(2, 3))
    path = tmp_path / "collected_data-2025.h5"
    attrs = synthetic.recording_attrs(5)
    write_recording(path, ep, attrs=attrs)
    with h5py.File(path, "r") as f:
        assert set(f) == {"obs", "action"}
        assert (
            f.attrs["horizon"] == 5 and f.attrs["recording_freq"] == 10.0 and "obs_freq/pcd_fused" in f.attrs
        )
        assert f["obs/odom/linear_velocity"].shape == (5, 3) and "obs/odom/base_velocity" not in f
        assert f["obs/rgb/head/img"].shape == (5, 2, 3, 3)
    (ref,) = list_episodes(path)
    assert (ref.group, ref.layout, ref.length) == ("", "recording", 5)
    back = read_episode(ref)
    assert all(np.array_equal(back[k], ep[k]) and back[k].dtype == ep[k].dtype for k in ep)
    assert read_attrs(path)["collected_time"] == attrs["collected_time"]


def test_demo_groups_in_numeric_order(tmp_path):
    path = tmp_path / "many.hdf5"
    eps = [synthetic.synthetic_episode(i, 2 + i, pointcloud=False, goal_dim=3) for i in range(12)]
    write_training_file(path, eps)
    refs = list_episodes(path)
    assert [r.group for r in refs] == [f"demo_{i}" for i in range(12)]
    assert [r.length for r in refs] == [2 + i for i in range(12)]


def test_writes_are_atomic(tmp_path):
    path = tmp_path / "x.hdf5"
    good = [synthetic.synthetic_episode(0, 3, num_points=(2, 2))]
    write_training_file(path, good)
    before = path.read_bytes()
    bad = dict(good[0])
    bad["action/torso"] = bad["action/torso"][:2]  # disagrees on T
    with pytest.raises(DataError, match="action/torso"):
        write_training_file(path, [bad])
    unwritable = dict(good[0])
    unwritable["obs/weird"] = np.array([object(), object(), object()])  # h5py cannot store objects
    with pytest.raises(TypeError):
        write_training_file(path, [unwritable])
    with pytest.raises(TypeError):
        write_recording(tmp_path / "new.h5", unwritable)
    assert path.read_bytes() == before  # the old file is intact
    assert sorted(os.listdir(tmp_path)) == ["x.hdf5"]  # no temp files, no half-written new file
    assert oct(os.stat(path).st_mode & 0o777) == "0o644"


def test_recording_odometry_is_rotated_into_the_base_frame(tmp_path):
    ep = synthetic.synthetic_episode(5, 30, layout_=keys.RECORDING)
    path = tmp_path / "rec.h5"
    write_recording(path, ep)
    low = read_lowdim(list_episodes(path)[0])
    base = ep[keys.ACTION["mobile_base"]]  # the synthetic odometry is the commanded base velocity
    expected = np.where(np.abs(base) <= [1e-2, 1e-2, 5e-3], 0.0, base)
    np.testing.assert_allclose(low.prop["odom/base_velocity"], expected, atol=1e-6)


def test_task_spec_json_round_trip_and_errors(tmp_path):
    for spec in [*layout.REFERENCE_TASKS.values(), synthetic.goal_task_spec(3)]:
        assert task_spec_from_json(task_spec_to_json(spec)) == spec
    bad = json.loads(task_spec_to_json(synthetic.goal_task_spec(3)))
    bad["unknown_field"] = 1
    with pytest.raises(DataError, match="unknown_field"):
        task_spec_from_json(json.dumps(bad), "f.h5")
    with pytest.raises(DataError, match="not a valid TaskSpec"):
        task_spec_from_json("{not json", "f.h5")


def test_resolve_task_spec_rules(tmp_path):
    plain, goal = tmp_path / "plain.hdf5", tmp_path / "goal.hdf5"
    synthetic.write_synthetic_training_file(plain, num_demos=1, num_points=(2, 3))
    synthetic.write_synthetic_training_file(goal, num_demos=1, goal_dim=3, pointcloud=False)
    assert resolve_task_spec([str(plain)], "lay_clothes_out") == layout.REFERENCE_TASKS["lay_clothes_out"]
    assert resolve_task_spec([str(goal)], "") == synthetic.goal_task_spec(3)  # the attribute wins
    assert resolve_task_spec([str(goal)], "wipe_table") == synthetic.goal_task_spec(
        3
    )  # a non-reference label
    with pytest.raises(DataError, match="differs"):
        resolve_task_spec([str(goal)], "clean_the_toilet")
    with pytest.raises(DataError, match="clean_house_after_a_wild_party"):  # lists the valid names
        resolve_task_spec([str(plain)], "")
    other = tmp_path / "other.hdf5"
    synthetic.write_synthetic_training_file(other, num_demos=1, goal_dim=2, pointcloud=False)
    with pytest.raises(DataError, match="different"):
        resolve_task_spec([str(goal), str(other)], "")
