"""Raw recordings → training files: odometry, link poses, clouds and everything else as recorded, attributes."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from brs_jax import layout, r1_kinematics
from brs_jax.data import (
    DataConfig,
    DataError,
    TrainLoader,
    keys,
    list_episodes,
    odom_to_base_velocity,
    read_episode,
    synthetic,
    task_spec_from_json,
    verify_files,
)
from brs_jax.data.convert import convert_recordings

SPEC = layout.REFERENCE_TASKS[synthetic.SYNTHETIC_TASK]


def test_odometry_rotation_and_deadband_by_hand():
    lin = np.array([[0.2, -0.1, 0.05], [0.01, -0.0100001, 0.0], [0.005, 0.5, 0.0]])
    ang = np.array([[0.01, 0.02, 0.3], [0.0, 0.0, -0.005], [0.0, 0.0, 0.0051]])
    out = odom_to_base_velocity(lin, ang)
    # T265 yawed 180° at the rear: v_base = (−v_x, −v_y), ω_z unchanged; |v| ≤ 1e-2 and |ω| ≤ 5e-3 → 0.
    np.testing.assert_array_equal(
        out, np.array([[-0.2, 0.1, 0.3], [0.0, 0.0100001, 0.0], [0.0, -0.5, 0.0051]], np.float32)
    )
    assert out.dtype == np.float32


def test_convert_recordings_end_to_end(tmp_path):
    paths = synthetic.write_synthetic_recordings(
        tmp_path / "rec", seed=1, num_episodes=3, num_points=(5, 30), outside_fraction=0.3, images=(2, 2)
    )
    out = tmp_path / "train.hdf5"
    assert convert_recordings(paths, str(out), task_spec=SPEC, progress=False) == 3
    assert verify_files([str(out)], deep=True) == []
    with h5py.File(out, "r") as f:
        assert int(f.attrs["num_demos"]) == 3
        assert list(f.attrs["merged_data_files"]) == [p.rsplit("/", 1)[1] for p in paths]
        assert task_spec_from_json(f.attrs[keys.ATTR_TASK_SPEC]) == SPEC
        assert "as recorded" in json.loads(f.attrs[keys.ATTR_POSTPROCESS])["point_cloud"]
        assert f["demo_2"].attrs["horizon"] == f["demo_2/action/mobile_base"].shape[0]
    outside = 0
    for ref, path in zip(list_episodes(out), paths):
        conv, raw = read_episode(ref), read_episode(list_episodes(path)[0])
        for k in raw:  # everything is copied bit for bit: clouds too (grippers stay strokes)
            assert conv[k].dtype == raw[k].dtype and np.array_equal(conv[k], raw[k]), k
        np.testing.assert_array_equal(
            conv[keys.ODOM_BASE_VELOCITY],
            odom_to_base_velocity(raw[keys.ODOM_LINEAR_VELOCITY], raw[keys.ODOM_ANGULAR_VELOCITY]),
        )
        # Link poses the recording lacks: post_process.py's FK of the measured joints.
        want = r1_kinematics.link_poses(
            {g: raw[keys.joint_state(g)] for g in ("torso", "left_arm", "right_arm")}
        )
        for name in keys.LINK_POSE_NAMES:
            np.testing.assert_array_equal(conv[keys.link_pose(name)], want[name])
        real = raw[keys.PCD_XYZ][raw[keys.PCD_MASK]]
        outside += int(np.sum(~np.all((real >= SPEC.pcd_xyz_min) & (real <= SPEC.pcd_xyz_max), -1)))
    assert outside > 0  # points outside the box were kept, as the reference's post-processing does
    dropped = tmp_path / "small.hdf5"
    convert_recordings(paths[:1], str(dropped), task_spec=SPEC, keep_images=False, progress=False)
    assert not [k for k in read_episode(list_episodes(dropped)[0]) if k.startswith(("obs/rgb", "obs/depth"))]
    with pytest.raises(DataError, match="not a recording"):
        convert_recordings([str(out)], str(tmp_path / "again.hdf5"), task_spec=SPEC, progress=False)


def test_loader_reads_recordings_like_their_conversion(tmp_path):
    """With nothing to crop or downsample, recordings and their converted file give identical batches."""
    paths = synthetic.write_synthetic_recordings(tmp_path / "rec", seed=2, num_episodes=4, num_points=(3, 8))
    out = tmp_path / "train.hdf5"
    convert_recordings(paths, str(out), task_spec=SPEC, progress=False)
    kw = dict(task=synthetic.SYNTHETIC_TASK, num_points=8, cache_dir=str(tmp_path / "c"), progress=False)
    raw = TrainLoader(DataConfig(paths=(str(tmp_path / "rec"),), **kw), 4)
    conv = TrainLoader(DataConfig(paths=(str(out),), **kw), 4)
    for s in range(3):
        a, b = raw.batch(s), conv.batch(s)
        for k in a["obs"]:
            np.testing.assert_array_equal(a["obs"][k], b["obs"][k])
        np.testing.assert_array_equal(a["actions"], b["actions"])
