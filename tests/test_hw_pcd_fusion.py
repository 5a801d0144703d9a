"""The point-cloud fusion (``brs_jax.hw.pcd_fusion``): camera poses by forward kinematics against the R1 data and
the simulator, the fused cloud on the rosbridge stand-in (the reference's topic, fields, frame and point count),
the random and FPS downsampling, and crop mismatches."""

from __future__ import annotations

import base64
import time

import mujoco
import numpy as np
import pytest

from brs_jax import config as config_lib
from brs_jax import layout, networks
from brs_jax.hw import pcd_fusion as pf
from brs_jax.hw import ros_msgs as msgs
from brs_jax.hw.robot import NEUTRAL
from brs_jax.hw.ros_backend import RosR1Backend
from brs_jax.hw.rosbridge import RosbridgeClient, wait_until
from brs_jax.normalize import NormStats
from brs_jax.sim import r1, scene
from tests.hw.rosbridge_standin import RosbridgeStandIn, joint_feedback, odometry

LIVENESS_S = 10.0
CAMERA_LINKS = {
    "head": r1.HEAD_CAMERA,
    "left_wrist": r1.WRIST_CAMERAS["left"],
    "right_wrist": r1.WRIST_CAMERAS["right"],
}
TASK = layout.REFERENCE_TASKS["put_items_onto_shelves"]  # crop x 0..2, y -0.5..0.5, z -0.3..2


def _groups(q: dict[str, float]) -> tuple[list[float], list[float], list[float]]:
    pick = lambda names: [q.get(n, 0.0) for n in names]  # noqa: E731
    return pick(r1.TORSO_JOINTS), pick(r1.LEFT_ARM_JOINTS), pick(r1.RIGHT_ARM_JOINTS)


@pytest.mark.parametrize("pose", ["zero_pose", "neutral_pose", "squat_pose"])
def test_camera_poses_match_the_fk_oracles(pose):
    orc = r1.kinematics()["fk_oracles"][pose]
    q, frames = orc.get("q", {}), orc.get("frames", orc)
    poses = pf.camera_poses(*_groups(q))
    for cam, link in CAMERA_LINKS.items():
        pos_base_link = poses[cam][:3, 3] + r1.base_com_offset()  # the oracles are in base_link
        np.testing.assert_allclose(pos_base_link, frames[link]["xyz"], atol=1e-6, err_msg=f"{pose} {cam}")
        np.testing.assert_allclose(poses[cam][:3, :3], frames[link]["R"], atol=2e-6, err_msg=f"{pose} {cam}")
    # The base-COM frame: 0.14087 m below base_link, axes equal (hardware_spec d: head at z 1.4687 at q = 0).
    if pose == "zero_pose":
        assert poses["head"][2, 3] == pytest.approx(1.4687, abs=1e-4)


@pytest.fixture(scope="module")
def r1_model() -> mujoco.MjModel:
    return scene.build_model(scene.Scene(), robot=r1.RobotConfig(), physics=scene.PhysicsConfig(),
                             colliding_links={}, model_name="r1")  # fmt: skip


def simulator_camera_poses(model: mujoco.MjModel, q: dict[str, float]) -> dict[str, np.ndarray]:
    """The camera sites' poses in the base-COM frame by the simulator's (MuJoCo's) kinematics."""
    d = mujoco.MjData(model)
    for name, value in q.items():
        d.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, d)
    base = model.site("base_link").id
    r_base, p_base = d.site_xmat[base].reshape(3, 3), d.site_xpos[base]
    out = {}
    for cam, link in CAMERA_LINKS.items():
        s = model.site(link).id
        pose = np.eye(4)
        pose[:3, :3] = r_base.T @ d.site_xmat[s].reshape(3, 3)
        pose[:3, 3] = r1.to_base_com(r_base.T @ (d.site_xpos[s] - p_base))
        out[cam] = pose
    return out


def named(torso, left, right) -> dict[str, float]:
    return dict(zip((*r1.TORSO_JOINTS, *r1.LEFT_ARM_JOINTS, *r1.RIGHT_ARM_JOINTS), [*torso, *left, *right]))


def test_camera_poses_match_the_simulators_kinematics_at_random_joints(r1_model, rng):
    for _ in range(5):
        q = {}
        for name in (*r1.TORSO_JOINTS, *r1.LEFT_ARM_JOINTS, *r1.RIGHT_ARM_JOINTS):
            lo, hi = r1_model.jnt_range[r1_model.joint(name).id]
            q[name] = float(rng.uniform(lo, hi))
        want = simulator_camera_poses(r1_model, q)
        poses = pf.camera_poses(*_groups(q))
        for cam in CAMERA_LINKS:
            np.testing.assert_allclose(poses[cam][:3, 3], want[cam][:3, 3], atol=1e-6, err_msg=cam)
            np.testing.assert_allclose(poses[cam][:3, :3], want[cam][:3, :3], atol=1e-9, err_msg=cam)


def test_joint_values_name_a_short_group():
    with pytest.raises(ValueError, match="left_arm joint positions: need 6"):
        pf.camera_poses([0, 0, 0, 0], [0.0] * 5, [0.0] * 6)


# --- synthetic ZED clouds: every point's id in its colour, its base-COM position known ----------------------------
def synthetic_zed(poses: dict[str, np.ndarray], rng: np.random.Generator, shape=(30, 40)):
    """Per camera an organized cloud (camera frame, NaN holes) and the base-COM truth of each colour id."""
    truth, messages, next_id = {}, {}, 1
    for cam, pose in poses.items():
        h, w = shape
        base = rng.uniform([-0.2, -0.8, -0.5], [2.4, 0.8, 2.2], (h * w, 3))  # partly outside the crop box
        cam_xyz = (base - pose[:3, 3]) @ pose[:3, :3]  # base-COM → camera frame
        cam_xyz[rng.random(h * w) < 0.1] = np.nan  # the ZED's invalid pixels
        ids = np.arange(next_id, next_id + h * w)
        next_id += h * w
        rgb = np.stack([(ids >> 16) & 255, (ids >> 8) & 255, ids & 255], axis=-1).astype(np.uint8)
        truth.update({int(i): p for i, p, c in zip(ids, base, cam_xyz) if np.isfinite(c).all()})
        messages[cam] = msgs.pointcloud2(cam_xyz.reshape(h, w, 3), rgb.reshape(h, w, 3), 5.0,
                                         frame_id=msgs.ZED_FRAME[cam], alpha=255)  # fmt: skip
    return messages, truth


def ids_of(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.int64)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


def inside(xyz: np.ndarray, cfg: pf.FusionConfig) -> np.ndarray:
    return np.all((xyz >= cfg.xyz_min) & (xyz <= cfg.xyz_max), axis=-1)


def publish_hdas(standin: RosbridgeStandIn, t: float, torso, left, right) -> None:
    standin.publish(msgs.TORSO_FEEDBACK, joint_feedback(torso, [0] * 4, [0] * 4, t, 1))
    for side, q in (("left", left), ("right", right)):
        standin.publish(msgs.ARM_FEEDBACK[side], joint_feedback([*list(q), 0.0, 0.0], [0] * 8, [0] * 8, t, 1))
        standin.publish(msgs.GRIPPER_FEEDBACK[side], joint_feedback([50.0], [0.0], [0.0], t, 1))


def test_fused_cloud_on_the_standin_has_the_references_topic_fields_frame_and_count(r1_model, rng):
    torso, left, right = [0.3, -0.5, 0.2, 0.1], NEUTRAL["left_arm"], NEUTRAL["right_arm"]
    # Ground truth placed with the simulator's kinematics, not the fusion's own.
    clouds, truth = synthetic_zed(
        simulator_camera_poses(r1_model, named(torso, left, right)), rng, shape=(60, 80)
    )
    cfg = pf.FusionConfig.from_task(TASK)
    with RosbridgeStandIn() as standin:
        client = RosbridgeClient(standin.url)
        node = pf.FusionNode(client, cfg, seed=1)
        backend = RosR1Backend(client, pointcloud=node.latest)  # the cloud straight to the client, no ROS hop
        client.start()
        try:
            assert client.wait_connected(LIVENESS_S)
            # The backend's 6 state topics (no fused cloud: it comes in-process) + the 3 ZED clouds; the fusion's
            # HDAS subscriptions share the backend's.
            assert wait_until(lambda: len(standin.subs) == 9, LIVENESS_S)
            assert msgs.FUSED_POINTCLOUD not in standin.subs
            for topic in msgs.ZED_POINTCLOUD.values():
                op = standin.subscribe_ops[topic]
                assert op["type"] == "sensor_msgs/PointCloud2"
                assert (op["throttle_rate"], op["queue_length"]) == (33, 1)  # one 30 Hz period, newest only
            assert standin.subscribe_ops[msgs.ODOMETRY]["throttle_rate"] == 10
            publish_hdas(standin, 5.0, torso, left, right)
            standin.publish(msgs.ODOMETRY, odometry([0, 0, 0], [0, 0, 0, 1], [0, 0, 0], [0, 0, 0], 5.0))
            assert node.step() is None  # no cloud yet
            for cam, m in clouds.items():
                standin.publish(msgs.ZED_POINTCLOUD[cam], m)
            assert wait_until(lambda: not node.waiting_for(), LIVENESS_S), node.waiting_for()
            for _ in range(3):  # the first cycle decodes everything, the next ones random candidates
                node.step()
            assert wait_until(lambda: len(standin.messages(msgs.FUSED_POINTCLOUD)) == 3, LIVENESS_S)
            state = backend.state()
        finally:
            client.close()
    advert = standin.adverts[msgs.FUSED_POINTCLOUD]
    assert advert["type"] == "sensor_msgs/PointCloud2" and advert["queue_size"] == 1
    assert standin.errors == [] and client.status_messages == [] and client.callback_errors == 0
    inside_truth = {i for i, p in truth.items() if inside(p[None], cfg)[0]}
    assert len(inside_truth) > cfg.num_points  # so the fusion had to downsample
    for k, (_, m) in enumerate(standin.messages(msgs.FUSED_POINTCLOUD)):
        assert m["header"]["frame_id"] == "base_link" and m["header"]["seq"] == k + 1
        assert m["fields"] == [{"name": n, "offset": o, "datatype": 7, "count": 1}
                               for n, o in (("x", 0), ("y", 4), ("z", 8), ("rgb", 12))]  # fmt: skip
        assert (m["height"], m["width"], m["point_step"], m["row_step"]) == (1, 4096, 16, 16 * 4096)
        assert m["is_bigendian"] is False and m["is_dense"] is True
        d = msgs.decode_pointcloud2(m)
        ids = ids_of(d["rgb"])
        assert len(set(ids.tolist())) == 4096 and set(ids.tolist()) <= inside_truth  # distinct, all inside
        want = np.array([truth[i] for i in ids.tolist()])
        np.testing.assert_allclose(d["xyz"], want, atol=2e-6)  # FK + transform: float32 rounding only
        raw = np.frombuffer(base64.b64decode(m["data"]), "<u4").reshape(-1, 4)[:, 3]
        assert np.all(raw >> 24 == 0)  # colour 0x00RRGGBB as merge_xyz_rgb (the ZED's alpha is dropped)
    assert state.pointcloud["xyz"].shape == (4096, 3)  # the backend's observation has the newest fused cloud
    np.testing.assert_array_equal(state.pointcloud["rgb"], node.latest()["rgb"])
    assert node.observation()[layout.POINTCLOUD_XYZ].shape == (4096, 3)


def views_of(messages):
    return {cam: msgs.PointCloud2View(m) for cam, m in messages.items()}


def test_a_cloud_that_fits_passes_whole_and_random_subsets_are_uniform(rng):
    poses = pf.camera_poses([0, 0, 0, 0], NEUTRAL["left_arm"], NEUTRAL["right_arm"])
    clouds, truth = synthetic_zed(poses, rng, shape=(20, 30))
    views = views_of(clouds)
    everything = pf.FusionConfig.from_task(TASK, num_points=5000)
    expect = {i for i, p in truth.items() if inside(p[None], everything)[0]}
    for frac in (0.0, 0.5):  # with or without candidates: fewer than N inside → all of them, as the reference
        out = pf.fuse(views, poses, everything, np.random.default_rng(0), frac)
        assert set(ids_of(out.rgb).tolist()) == expect and len(out.xyz) == len(expect)
    # N of |inside| ≈ 800 over many cycles: each point is picked with probability N / |inside| (the reference's
    # uniform choice); counts per camera follow their share of the inside points.
    cfg = pf.FusionConfig.from_task(TASK, num_points=100)
    counts = dict.fromkeys(expect, 0)
    frac, decoded = 0.0, []
    for _ in range(400):
        out = pf.fuse(views, poses, cfg, rng, frac)
        frac = out.inside_fraction
        decoded.append(out.decoded)
        ids = ids_of(out.rgb).tolist()
        assert len(ids) == 100 == len(set(ids))
        for i in ids:
            counts[i] += 1
    p = 100 / len(expect)
    freq = np.array(list(counts.values())) / 400
    assert np.abs(freq - p).max() < 6 * np.sqrt(p * (1 - p) / 400)
    assert np.median(decoded) < 0.5 * sum(v.size for v in views.values())  # candidates, not whole clouds
    # Candidates sized from too high a fraction find fewer than N inside: the cycle decodes everything.
    n = int(0.9 * len(expect))
    out = pf.fuse(views, poses, pf.FusionConfig.from_task(TASK, num_points=n), rng, 1.0)
    assert out.decoded == sum(v.size for v in views.values())
    assert len(out.xyz) == n and set(ids_of(out.rgb).tolist()) <= expect


def test_fps_downsampling_spreads_the_points(rng):
    poses = pf.camera_poses([0, 0, 0, 0], NEUTRAL["left_arm"], NEUTRAL["right_arm"])
    clouds, _truth = synthetic_zed(poses, rng, shape=(20, 30))
    views = views_of(clouds)
    spread = {}
    for method in ("fps", "random"):
        cfg = pf.FusionConfig.from_task(TASK, num_points=64, downsample=method)
        out = pf.fuse(views, poses, cfg, np.random.default_rng(3))
        assert len(out.xyz) == 64 and np.all(inside(out.xyz, cfg))
        d = np.linalg.norm(out.xyz[:, None] - out.xyz[None], axis=-1) + np.eye(64) * 1e9
        spread[method] = d.min()
    assert spread["fps"] > 2 * spread["random"]  # FPS keeps points apart


def test_crop_mismatch_is_an_error_or_a_loud_warning():
    cfg = pf.FusionConfig.from_task(TASK)
    meta = {
        "norm_stats": NormStats.reference(TASK).to_dict(),
        "model_config": config_lib.to_dict(networks.ModelConfig()),
    }
    assert pf.check_policy_crop(cfg, *pf.policy_crop(meta), source="policy") == []
    other = layout.REFERENCE_TASKS["clean_house_after_a_wild_party"]  # x 0..2, y -1..1, z -0.5..1.6
    meta = {**meta, "norm_stats": NormStats.reference(other).to_dict()}
    with pytest.raises(
        pf.CropMismatch, match=r"crop box: fusion \[0.0, -0.5, -0.3\] .. \[2.0, 0.5, 2.0\], policy"
    ):
        pf.check_policy_crop(cfg, *pf.policy_crop(meta), source="policy")
    with pytest.warns(UserWarning, match="crop mismatch"):
        problems = pf.check_policy_crop(cfg, *pf.policy_crop(meta), source="policy", allow_mismatch=True)
    assert len(problems) == 1
    with pytest.raises(pf.CropMismatch, match="point count: fusion 4096, policy 1024"):
        pf.check_policy_crop(cfg, cfg.xyz_min, cfg.xyz_max, 1024, source="policy")
    # The command line: a --spatial-cutoff other than the task's box is refused (exit 2, the reason on stderr).
    args = ["--task", "put_items_onto_shelves", "--spatial-cutoff", "0", "2", "-1", "1", "-0.5", "1.6"]
    assert pf.main([*args, "--rosbridge", "ws://127.0.0.1:9"]) == 2
    parsed = pf.build_parser().parse_args([*args, "--allow-crop-mismatch"])
    with pytest.warns(UserWarning, match="crop mismatch"):
        assert pf.config_from_args(parsed).xyz_min == (0.0, -1.0, -0.5)
    same = pf.build_parser().parse_args(["--task", "put_items_onto_shelves", "--spatial-cutoff",
                                         "0", "2", "-0.5", "0.5", "-0.3", "2"])  # fmt: skip
    assert pf.config_from_args(same) == cfg


def test_fusion_node_runs_at_its_rate(rng):
    poses = pf.camera_poses([0, 0, 0, 0], NEUTRAL["left_arm"], NEUTRAL["right_arm"])
    clouds, _ = synthetic_zed(poses, rng, shape=(60, 80))
    with RosbridgeStandIn() as standin:
        client = RosbridgeClient(standin.url)
        node = pf.FusionNode(client, pf.FusionConfig.from_task(TASK, hz=20.0))
        client.start()
        try:
            assert client.wait_connected(LIVENESS_S) and wait_until(
                lambda: len(standin.subs) == 6, LIVENESS_S
            )
            publish_hdas(standin, 1.0, [0, 0, 0, 0], NEUTRAL["left_arm"], NEUTRAL["right_arm"])
            for cam, m in clouds.items():
                standin.publish(msgs.ZED_POINTCLOUD[cam], m)
            assert wait_until(lambda: not node.waiting_for(), LIVENESS_S)
            node.start()
            t0 = time.monotonic()
            assert wait_until(lambda: node.cycles >= 20, LIVENESS_S)
            rate = node.cycles / (time.monotonic() - t0)
        finally:
            node.stop()
            client.close()
    assert node.error is None and 10.0 < rate <= 22.0  # 20 Hz target; slower only on a loaded machine


def test_the_command_line_process_publishes_and_survives_a_malformed_cloud(rng, capsys):
    import json
    import threading

    poses = pf.camera_poses([0, 0, 0, 0], NEUTRAL["left_arm"], NEUTRAL["right_arm"])
    clouds, _ = synthetic_zed(poses, rng, shape=(60, 80))
    with RosbridgeStandIn() as standin:
        result = {}
        argv = ["--rosbridge", standin.url, "--task", "put_items_onto_shelves", "--seconds", "2.5"]
        proc = threading.Thread(target=lambda: result.setdefault("rc", pf.main(argv)))
        proc.start()
        assert wait_until(lambda: len(standin.subs) == 6, LIVENESS_S)
        publish_hdas(standin, 1.0, [0, 0, 0, 0], NEUTRAL["left_arm"], NEUTRAL["right_arm"])
        for cam, m in clouds.items():
            standin.publish(msgs.ZED_POINTCLOUD[cam], m)
        assert wait_until(lambda: len(standin.messages(msgs.FUSED_POINTCLOUD)) >= 3, LIVENESS_S)
        time.sleep(0.05)  # past the camera subscription's 33 ms throttle
        standin.publish(msgs.ZED_POINTCLOUD["head"], {**clouds["head"], "fields": []})  # no x, y, z, rgb
        n = len(standin.messages(msgs.FUSED_POINTCLOUD))
        assert wait_until(lambda: len(standin.messages(msgs.FUSED_POINTCLOUD)) >= n + 3, LIVENESS_S)
        proc.join(LIVENESS_S)
    assert result["rc"] == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["error"] is None and summary["callback_errors"] == 1  # rejected; the fusion went on
    assert summary["cycles"] == len(standin.messages(msgs.FUSED_POINTCLOUD)) and standin.errors == []
