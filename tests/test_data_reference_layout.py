"""A recording written by brs-jax has every key the reference's tools read, with their dtypes and shapes:
brs-algo ``scripts/merge_data_files.py`` (on the raw recording) and ``brs_algo/learning/data/dataset.py``
(``SeqChunkDataset._load_single_demo`` on the merged file, here written by ``brs_jax.data convert``)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from brs_jax import layout, r1_kinematics
from brs_jax.data import keys
from brs_jax.data.convert import convert_recordings
from brs_jax.hw.recorder import Recorder
from brs_jax.hw.robot import GripperState, JointGroupState, OdomState, RobotState

T, N, H, W = 6, 50, 12, 16
CAMS = ("head", "left_wrist", "right_wrist")
F, U8, B = "float", np.uint8, bool  # "float": any floating dtype (the reference casts with astype)

# (key, dtype, shape with "T" for the episode length) — what merge_data_files.py reads from a recording:
# every dataset of obs/joint_state/* and obs/gripper_state/* (it copies the groups), obs/link_poses/*, the
# fused cloud, obs/odom/base_velocity, the three cameras' rgb/depth, and every action.
MERGE_READS = [
    *[(f"obs/joint_state/{p}/{f}", None, None) for p in ("left_arm", "right_arm", "torso")
      for f in ("joint_position", "joint_velocity", "joint_effort", "seq", "stamp")],
    *[(f"obs/gripper_state/{g}/{f}", None, None) for g in ("left_gripper", "right_gripper")
      for f in ("gripper_position", "gripper_velocity", "gripper_effort", "seq", "stamp")],
    *[(f"obs/link_poses/{k}", F, ("T", 7)) for k in ("left_eef", "right_eef", "head")],
    ("obs/point_cloud/fused/xyz", F, ("T", "N", 3)),
    ("obs/point_cloud/fused/rgb", U8, ("T", "N", 3)),
    ("obs/point_cloud/fused/padding_mask", B, ("T", "N")),
    ("obs/odom/base_velocity", F, ("T", 3)),
    *[(f"obs/rgb/{c}/img", U8, ("T", H, W, 3)) for c in CAMS],
    *[(f"obs/depth/{c}/depth", np.float32, ("T", H, W)) for c in CAMS],
    ("action/mobile_base", F, ("T", 3)), ("action/torso", F, ("T", 4)),
    ("action/left_arm", F, ("T", 6)), ("action/right_arm", F, ("T", 6)),
    ("action/left_gripper", F, ("T",)), ("action/right_gripper", F, ("T",)),
]  # fmt: skip
# What the training dataset reads from each demo_i (``[:, :6]`` of the arms; torso, grippers, base whole).
DATASET_READS = [
    ("action/mobile_base", F, ("T", 3)), ("action/left_arm", F, ("T", 6)), ("action/right_arm", F, ("T", 6)),
    ("action/torso", F, ("T", 4)), ("action/left_gripper", F, ("T",)), ("action/right_gripper", F, ("T",)),
    ("obs/joint_state/left_arm/joint_position", F, ("T", 6)),
    ("obs/joint_state/right_arm/joint_position", F, ("T", 6)),
    ("obs/joint_state/torso/joint_position", F, ("T", 4)),
    ("obs/gripper_state/left_gripper/gripper_position", F, ("T",)),
    ("obs/gripper_state/right_gripper/gripper_position", F, ("T",)),
    ("obs/odom/base_velocity", F, ("T", 3)),
    ("obs/link_poses/left_eef", F, ("T", 7)), ("obs/link_poses/right_eef", F, ("T", 7)),
    ("obs/link_poses/head", F, ("T", 7)),
    ("obs/point_cloud/fused/xyz", F, ("T", "N", 3)),
    ("obs/point_cloud/fused/rgb", U8, ("T", "N", 3)),
    ("obs/point_cloud/fused/padding_mask", B, ("T", "N")),
    *[(f"obs/rgb/{c}/img", U8, ("T", H, W, 3)) for c in CAMS],  # multi_view_cameras (optional there)
    *[(f"obs/depth/{c}/depth", np.float32, ("T", H, W)) for c in CAMS],
]  # fmt: skip


def _state(t: int, rng: np.random.Generator) -> RobotState:
    q = {"torso": np.array(layout.TORSO_STAND) + 0.01 * t, "left_arm": np.array(layout.NEUTRAL_LEFT_ARM),
         "right_arm": np.array(layout.NEUTRAL_RIGHT_ARM) - 0.02 * t}  # fmt: skip
    joints = {
        g: JointGroupState(v, np.zeros_like(v), np.zeros_like(v), t, 100.0 + 0.1 * t) for g, v in q.items()
    }
    grippers = {s: GripperState(90.0 - 10 * t, 0.0, 0.0, t, 100.0 + 0.1 * t) for s in ("left", "right")}
    odom = OdomState(
        np.zeros(3), np.array([0, 0, 0, 1.0]), np.array([-0.1, 0.0, 0.0]), np.zeros(3), 100 + 0.1 * t
    )
    n = N - t  # the fused cloud's size varies from frame to frame
    cloud = {"xyz": rng.uniform(0, 1, (n, 3)).astype(np.float32), "rgb": rng.integers(0, 255, (n, 3), np.uint8),
             "stamp": 100.0 + 0.1 * t}  # fmt: skip
    images = {c: {"rgb": rng.integers(0, 255, (H, W, 3), np.uint8), "depth": rng.uniform(0.3, 3, (H, W)).astype(np.float32),
                  "stamp": 100.0 + 0.1 * t} for c in CAMS}  # fmt: skip
    return RobotState(joints, grippers, odom, np.zeros(3), cloud, 100.0 + 0.1 * t, None, images)


def _action(t: int) -> dict[str, np.ndarray]:
    return {"mobile_base": np.array([0.1, 0.0, 0.0]), "torso": np.zeros(4), "left_arm": np.array(layout.NEUTRAL_LEFT_ARM),
            "right_arm": np.array(layout.NEUTRAL_RIGHT_ARM), "left_gripper": np.float64(90.0 - 10 * t),
            "right_gripper": np.float64(1.0)}  # fmt: skip


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rec")
    clock = iter(np.arange(100) * 0.1)
    rec = Recorder(str(folder), save_rgbd=True, clock=lambda: float(next(clock)))
    rng = np.random.default_rng(0)
    rec.handle("start_stop")
    for t in range(T):
        rec.sample(_state(t, rng), _action(t))
    rec.handle("start_stop")
    rec.handle("save")
    rec.wait(30)
    assert rec.errors == [] and len(rec.saved) == 1
    return rec.saved[0]


def _check(group: h5py.Group, reads, where: str) -> None:
    for key, dtype, shape in reads:
        assert key in group, f"{where}: {key} missing"
        d = group[key]
        if dtype == F:
            assert np.issubdtype(d.dtype, np.floating), (where, key, d.dtype)
        elif dtype is not None:
            assert d.dtype == dtype, (where, key, d.dtype)
        if shape is not None:
            n = group["obs/point_cloud/fused/xyz"].shape[1]
            want = tuple({"T": T, "N": n}.get(s, s) if isinstance(s, str) else s for s in shape)
            assert d.shape == want, (where, key, d.shape, want)
        assert d.shape[0] == T, (where, key)  # get_batch_size(strict=True): one length


def test_a_brs_jax_recording_has_what_merge_data_files_reads(recording):
    with h5py.File(recording, "r") as f:
        _check(f, MERGE_READS, recording)
        assert set(f["obs/joint_state"]) == {"left_arm", "right_arm", "torso"}  # the groups it iterates
        assert set(f["obs/link_poses"]) == {"left_eef", "right_eef", "head"}
        for k in f["obs/link_poses"]:  # the reference's FK (post_process.py), quaternions xyzw
            q = {g: f[keys.joint_state(g)][()] for g in ("torso", "left_arm", "right_arm")}
            np.testing.assert_array_equal(f[f"obs/link_poses/{k}"][()], r1_kinematics.link_poses(q)[k])
        np.testing.assert_allclose(f["obs/odom/base_velocity"][()], [[0.1, 0.0, 0.0]] * T)  # T265 rear-facing


def test_its_conversion_has_what_the_training_dataset_reads(recording, tmp_path):
    out = tmp_path / "train.hdf5"
    convert_recordings([recording], str(out), task_spec=layout.REFERENCE_TASKS["put_items_onto_shelves"],
                       progress=False)  # fmt: skip
    with h5py.File(out, "r") as f, h5py.File(recording, "r") as raw:
        assert list(f) == ["demo_0"] and int(f.attrs["num_demos"]) == 1
        demo = f["demo_0"]
        _check(demo, DATASET_READS, f"{out}:demo_0")
        # The dataset's own operations go through: arms [:, :6], grippers (x <= 50)[..., None].
        assert demo["obs/joint_state/left_arm/joint_position"][:, :6].shape == (T, 6)
        closed = (demo["action/left_gripper"][:] <= 50).astype(np.float32)[..., np.newaxis]
        assert closed.shape == (T, 1) and closed[:, 0].tolist() == [
            0,
            0,
            0,
            0,
            1,
            1,
        ]  # 90 … 40 mm, 50 is closed
        # The clouds are as recorded (no crop, no subsampling in the file).
        for k in ("xyz", "rgb", "padding_mask"):
            np.testing.assert_array_equal(
                demo[f"obs/point_cloud/fused/{k}"][()], raw[f"obs/point_cloud/fused/{k}"][()]
            )
        assert demo["obs/point_cloud/fused/padding_mask"][()].sum(1).tolist() == [N - t for t in range(T)]


def test_save_rgbd_names_a_missing_camera(tmp_path):
    rec = Recorder(str(tmp_path), save_rgbd=True, clock=iter(np.arange(10.0)).__next__)
    rng = np.random.default_rng(1)
    rec.handle("start_stop")
    for t in range(3):
        s = _state(t, rng)
        if t == 2:
            s = RobotState(s.joints, s.grippers, s.odom, s.base_velocity, s.pointcloud, s.stamp, None,
                           {c: v for c, v in s.images.items() if c != "left_wrist"})  # fmt: skip
        rec.sample(s, _action(t))
    rec.handle("start_stop")
    path = rec.save()
    rec.wait(30)
    assert rec.saved == [] and "sample 2 has no rgb/depth of the 'left_wrist' camera" in rec.errors[0]
    assert path in rec.errors[0]
