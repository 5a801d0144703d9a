"""The sim↔real check of the point-cloud fusion: rendered ZED depth + RGB of the head and wrist cameras, turned
into the ZED driver's PointCloud2 messages and fused as on the robot, against the simulator's ray-cast cloud of
the same state (``brs_jax.sim.cameras``)."""

from __future__ import annotations

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.hw import pcd_fusion
from brs_jax.hw import ros_msgs as msgs
from brs_jax.sim import cameras

TASK = "put_box_on_shelf"
# Standing, arms at the teleop neutral pose: the wrist cameras look down past the body at the floor.
POSE = {
    **{f"left_arm_joint{i + 1}": v for i, v in enumerate(layout.NEUTRAL_LEFT_ARM)},
    **{f"right_arm_joint{i + 1}": v for i, v in enumerate(layout.NEUTRAL_RIGHT_ARM)},
}


@pytest.fixture(scope="module")
def zed(env):
    import mujoco

    cams = cameras.ZedCameras(env)
    cams.data.qpos[:] = env.q_home()
    for joint, value in POSE.items():
        cams.data.qpos[cams.model.joint(joint).qposadr[0]] = value
    mujoco.mj_forward(cams.model, cams.data)
    yield cams
    cams.close()


def test_zed_messages_are_the_drivers_organized_clouds(zed):
    images = zed.render()
    messages = cameras.zed_messages(images, zed.intrinsics, 7.5)
    for cam, msg in messages.items():
        intr = zed.intrinsics[cam]
        assert msg["header"]["frame_id"] == msgs.ZED_FRAME[cam] == f"zed2_{cam}_left_camera_frame"
        assert (msg["height"], msg["width"], msg["point_step"]) == (intr.height, intr.width, 16)
        assert msg["is_dense"] is False  # pixels out of the depth range are NaN, as the ZED's
        xyz, rgb = msgs.PointCloud2View(msg).points()
        rgb_img, depth = images[cam]
        in_range = (depth >= intr.near) & (depth <= intr.far)
        np.testing.assert_array_equal(np.isfinite(xyz[:, 0]), in_range.reshape(-1))
        np.testing.assert_allclose(xyz[in_range.reshape(-1), 0], depth[in_range])  # x forward = planar depth
        np.testing.assert_array_equal(rgb, rgb_img.reshape(-1, 3))
        # The outermost pixel centres look along the field of view's edges (the ray-caster's grid).
        corner = intr.unproject(np.ones((intr.height, intr.width), np.float32))[0, 0]
        spec = zed.cameras[cam]
        np.testing.assert_allclose(corner[1:], [np.tan(np.radians(spec.hfov / 2)), np.tan(np.radians(spec.vfov / 2))],
                                   rtol=1e-6)  # fmt: skip


def test_fused_rendered_clouds_match_the_ray_cast_cloud(env, zed):
    """Bound: 0.1 mm Chamfer, 1 mm at the 95th percentile, equal counts, colour within 1 level.

    Pixel centres and rays share directions, so what is left is the depth buffer's float rounding (~1e-6 of
    the depth), the polygons that draw round geoms (≤ 0.03 % of a radius with 128 slices), float32 transforms
    (µm) and the odd pixel on a silhouette. A camera pose 1 mm off, the optical instead of the body frame, a
    missing base-COM shift (14 cm) or swapped colour channels each exceed it (see the next test)."""
    r = cameras.sim_real_check(env, zed)
    for name, e in [*r["cameras"].items(), ("fused", r["fused"])]:
        assert e["ref_points"] > 300, (name, e)  # each camera sees a good part of the scene
        assert abs(e["points"] - e["ref_points"]) <= 0.005 * e["ref_points"], (name, e)
        assert e["chamfer_mm"] <= 0.1 and e["p95_mm"] <= 1.0, (name, e)
        assert e["colour_mae"] <= 1.0, (name, e)
    assert r["fused"]["points"] <= env.sensor.cfg.num_points


def test_the_check_sees_a_millimetre_camera_error(env, zed, monkeypatch):
    poses = pcd_fusion.camera_poses

    def off_by_a_millimetre(*q):
        out = poses(*q)
        out["left_wrist"][:3, 3] += out["left_wrist"][:3, 0] * 1e-3  # 1 mm along the optical axis
        return out

    monkeypatch.setattr(pcd_fusion, "camera_poses", off_by_a_millimetre)
    r = cameras.sim_real_check(env, zed)
    assert r["cameras"]["left_wrist"]["chamfer_mm"] > 0.5
    assert r["cameras"]["head"]["chamfer_mm"] <= 0.1
