"""Raw recordings → training files: odometry, point-cloud crop + downsample, pass-through, attributes."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from brs_jax import layout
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
from brs_jax.data.convert import convert_recordings, crop_and_downsample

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


def test_crop_and_downsample():
    rng = np.random.default_rng(0)
    t, m = 4, 40
    xyz = rng.uniform(-0.2, 1.2, (t, m, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (t, m, 3), dtype=np.uint8)
    mask = np.ones((t, m), bool)
    mask[0, 10:] = False  # frame 0: 10 recorded points
    inside = np.all((xyz >= SPEC.pcd_xyz_min) & (xyz <= SPEC.pcd_xyz_max), -1) & mask
    out_xyz, out_rgb, out_mask = crop_and_downsample(xyz, rgb, mask, task_spec=SPEC, num_points=8)
    counts = np.minimum(inside.sum(1), 8)
    assert out_mask.sum(1).tolist() == counts.tolist() and out_xyz.shape == (t, counts.max(), 3)
    for f in range(t):
        real = out_xyz[f][out_mask[f]]
        assert np.all((real >= SPEC.pcd_xyz_min) & (real <= SPEC.pcd_xyz_max))
        assert not out_xyz[f][~out_mask[f]].any() and not out_rgb[f][~out_mask[f]].any()
        idx = [
            int(np.flatnonzero((xyz[f] == p).all(-1))[0]) for p in real
        ]  # every point comes from the input
        np.testing.assert_array_equal(out_rgb[f][out_mask[f]], rgb[f][idx])
        if inside[f].sum() <= 8:  # nothing to downsample: the kept points in recorded order
            assert idx == np.flatnonzero(inside[f]).tolist()
        else:  # farthest-point sampling starts at the first kept point and never repeats
            assert idx[0] == np.flatnonzero(inside[f])[0] and len(set(idx)) == 8
    again = crop_and_downsample(xyz, rgb, mask, task_spec=SPEC, num_points=8)
    assert all(np.array_equal(a, b) for a, b in zip(again, (out_xyz, out_rgb, out_mask)))
    rand = crop_and_downsample(xyz, rgb, mask, task_spec=SPEC, num_points=8, method="random")
    np.testing.assert_array_equal(rand[2].sum(1), counts)


def test_convert_recordings_end_to_end(tmp_path):
    paths = synthetic.write_synthetic_recordings(
        tmp_path / "rec", seed=1, num_episodes=3, num_points=(5, 30), outside_fraction=0.3, images=(2, 2)
    )
    out = tmp_path / "train.hdf5"
    assert convert_recordings(paths, str(out), task_spec=SPEC, num_points=16, progress=False) == 3
    assert verify_files([str(out)], deep=True) == []
    with h5py.File(out, "r") as f:
        assert int(f.attrs["num_demos"]) == 3
        assert list(f.attrs["merged_data_files"]) == [p.rsplit("/", 1)[1] for p in paths]
        assert task_spec_from_json(f.attrs[keys.ATTR_TASK_SPEC]) == SPEC
        assert json.loads(f.attrs[keys.ATTR_POSTPROCESS])["num_points"] == 16
        assert f["demo_2"].attrs["horizon"] == f["demo_2/action/mobile_base"].shape[0]
    for ref, path in zip(list_episodes(out), paths):
        conv, raw = read_episode(ref), read_episode(list_episodes(path)[0])
        for k in raw:  # everything but the point cloud is copied bit for bit (grippers stay strokes)
            if k not in keys.PCD_KEYS:
                assert conv[k].dtype == raw[k].dtype and np.array_equal(conv[k], raw[k]), k
        np.testing.assert_array_equal(
            conv[keys.ODOM_BASE_VELOCITY],
            odom_to_base_velocity(raw[keys.ODOM_LINEAR_VELOCITY], raw[keys.ODOM_ANGULAR_VELOCITY]),
        )
        assert conv[keys.PCD_MASK].sum(1).max() <= 16 and conv[keys.PCD_XYZ].dtype == np.float32
    dropped = tmp_path / "small.hdf5"
    convert_recordings(
        paths[:1], str(dropped), task_spec=SPEC, num_points=16, keep_images=False, progress=False
    )
    assert not [k for k in read_episode(list_episodes(dropped)[0]) if k.startswith(("obs/rgb", "obs/depth"))]
    with pytest.raises(DataError, match="not a recording"):
        convert_recordings([str(out)], str(tmp_path / "again.hdf5"), task_spec=SPEC, progress=False)


def test_loader_reads_recordings_like_their_conversion(tmp_path):
    """With nothing to crop or downsample, recordings and their converted file give identical batches."""
    paths = synthetic.write_synthetic_recordings(tmp_path / "rec", seed=2, num_episodes=4, num_points=(3, 8))
    out = tmp_path / "train.hdf5"
    convert_recordings(paths, str(out), task_spec=SPEC, num_points=8, progress=False)
    kw = dict(task=synthetic.SYNTHETIC_TASK, num_points=8, cache_dir=str(tmp_path / "c"), progress=False)
    raw = TrainLoader(DataConfig(paths=(str(tmp_path / "rec"),), **kw), 4)
    conv = TrainLoader(DataConfig(paths=(str(out),), **kw), 4)
    for s in range(3):
        a, b = raw.batch(s), conv.batch(s)
        for k in a["obs"]:
            np.testing.assert_array_equal(a["obs"][k], b["obs"][k])
        np.testing.assert_array_equal(a["actions"], b["actions"])
