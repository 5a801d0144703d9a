"""The real-R1 backend over rosbridge, against a local stand-in speaking the rosbridge JSON protocol on a
loopback websocket: topics, types, rates, state getters, and a dropped connection."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.hw import ros_msgs as msgs
from brs_jax.hw.robot import NEUTRAL, R1Interface
from brs_jax.hw.ros_backend import RosR1Backend
from brs_jax.hw.rosbridge import RosbridgeClient, wait_until
from tests.hw.rosbridge_standin import RosbridgeStandIn, image, joint_feedback, odometry

LIVENESS_S = 10.0  # generous: only for "eventually"; behaviour is asserted exactly


def test_pointcloud2_decoding_unpacks_rgb_and_drops_nans(rng):
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    xyz[7] = np.nan
    rgb = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    d = msgs.decode_pointcloud2(msgs.pointcloud2(xyz, rgb, 12.5))
    keep = np.arange(50) != 7
    np.testing.assert_array_equal(d["xyz"], xyz[keep])
    np.testing.assert_array_equal(d["rgb"], rgb[keep])
    assert d["stamp"] == 12.5


def test_pointcloud2_records_decode_alone_as_with_the_whole_cloud(rng):
    """The ZED driver's organized cloud (NaN holes, BGRA bytes with alpha 255): a few records gathered from the
    base64 text equal the same records of the fully decoded cloud, and the alpha byte never reaches rgb."""
    xyz = rng.normal(size=(36, 64, 3)).astype(np.float32)
    xyz[rng.random((36, 64)) < 0.2] = np.nan
    rgb = rng.integers(0, 256, (36, 64, 3)).astype(np.uint8)
    msg = msgs.pointcloud2(xyz, rgb, 3.0, frame_id=msgs.ZED_FRAME["head"], alpha=255)
    assert (msg["height"], msg["width"], msg["row_step"], msg["is_dense"]) == (36, 64, 16 * 64, False)
    idx = rng.choice(36 * 64, 100, replace=False)  # few enough for the gather path
    few_xyz, few_rgb = msgs.PointCloud2View(msg).points(idx)
    all_xyz, all_rgb = msgs.PointCloud2View(msg).points()
    np.testing.assert_array_equal(few_xyz, xyz.reshape(-1, 3)[idx])
    np.testing.assert_array_equal(few_rgb, rgb.reshape(-1, 3)[idx])
    np.testing.assert_array_equal(all_xyz, xyz.reshape(-1, 3))
    np.testing.assert_array_equal(all_rgb, rgb.reshape(-1, 3))
    short = {**msg, "data": msg["data"][: len(msg["data"]) // 2]}
    with pytest.raises(msgs.MessageError, match="need 36864"):
        msgs.PointCloud2View(short, "/zed/cloud")


def test_decoders_name_the_missing_field():
    with pytest.raises(msgs.MessageError, match="'position'"):
        msgs.decode_joint_state({"header": {}}, "left_arm feedback")
    assert msgs.stamp(3.25) == {"secs": 3, "nsecs": 250_000_000}


def publish_robot_state(
    standin: RosbridgeStandIn, seq: int = 1, arm_extra: int = 2, odom: bool = True
) -> None:
    """What HDAS, the T265 (unless ``odom`` is False) and the fusion node publish (arm messages longer than 6,
    as on the robot)."""
    t = 1000.0 + seq
    for side in ("left", "right"):
        q = list(NEUTRAL[f"{side}_arm"]) + [0.0] * arm_extra
        standin.publish(msgs.ARM_FEEDBACK[side], joint_feedback(q, [0.1] * len(q), [0.2] * len(q), t, seq))
        standin.publish(
            msgs.GRIPPER_FEEDBACK[side],
            joint_feedback([42.0 if side == "left" else 7.0], [0.5], [1.5], t, seq),
        )
    standin.publish(msgs.TORSO_FEEDBACK, joint_feedback([0, 0, 0, 0], [0] * 4, [0] * 4, t, seq))
    # T265 at the rear, yawed 180°: moving the base forward reads as −x in the sensor frame.
    if odom:
        standin.publish(msgs.ODOMETRY, odometry([1, 2, 0], [0, 0, 0, 1], [-0.2, 0.1, 0.0], [0, 0, 0.3], t))
    xyz = np.array([[0.5, 0.0, 0.8], [1.0, -0.2, 0.3]], np.float32)
    standin.publish(msgs.FUSED_POINTCLOUD, msgs.pointcloud2(xyz, np.array([[255, 0, 0], [0, 128, 255]]), t))


@contextlib.contextmanager
def robot_link(*, images: bool = False, odom: bool = True):
    """The stand-in, a connected backend (7 state subscriptions, + 6 ZED image topics with ``images``) and
    the interface over it, with the robot's first state published and received."""
    standin = RosbridgeStandIn().start()
    backend = RosR1Backend.connect(standin.url, timeout_s=LIVENESS_S, images=images)
    assert wait_until(lambda: len(standin.subs) == 7 + 6 * images, LIVENESS_S)
    publish_robot_state(standin, odom=odom)

    def arrived() -> bool:  # the state no longer waits for odometry: wait for all that was published
        s = backend.state()
        return s is not None and (s.odom is not None or not odom) and s.pointcloud is not None

    assert wait_until(arrived, LIVENESS_S)
    r1 = R1Interface(backend)
    try:
        yield standin, backend, r1
    finally:
        r1.close()
        standin.stop()


@pytest.fixture
def rig():
    with robot_link() as link:
        yield link


def test_commands_arrive_on_the_spec_topics_with_their_types_and_rate(rig):
    standin, backend, r1 = rig
    r1.start(state_timeout_s=LIVENESS_S)
    assert standin.adverts[msgs.ARM_TARGET["left"]]["type"] == "sensor_msgs/JointState"
    assert standin.adverts[msgs.ARM_TARGET["right"]]["type"] == "sensor_msgs/JointState"
    assert standin.adverts[msgs.TORSO_TARGET]["type"] == "sensor_msgs/JointState"
    assert standin.adverts[msgs.CHASSIS_TARGET]["type"] == "geometry_msgs/Twist"
    for side in ("left", "right"):
        g = standin.adverts[msgs.GRIPPER_TARGET[side]]
        assert g["type"] == "std_msgs/Float32" and g["latch"] is True and g["queue_size"] == 1
    assert standin.subs == {
        "/hdas/feedback_arm_left": "sensor_msgs/JointState", "/hdas/feedback_arm_right": "sensor_msgs/JointState",
        "/hdas/feedback_torso": "sensor_msgs/JointState", "/hdas/feedback_gripper_left": "sensor_msgs/JointState",
        "/hdas/feedback_gripper_right": "sensor_msgs/JointState", "/camera/odom/sample": "nav_msgs/Odometry",
        "/r1_jetson/fused_pcd": "sensor_msgs/PointCloud2",
    }  # fmt: skip
    assert r1.wait_homed(LIVENESS_S)  # the robot is already at neutral
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        r1.control(arm_cmd={"left": NEUTRAL["left_arm"]}, base_cmd=[0.0, 0.0, 0.0])
        time.sleep(0.02)
    window = standin.messages(msgs.ARM_TARGET["left"], since=t0 + 0.2)
    times = np.array([t for t, _ in window])
    rate = (len(times) - 1) / (times[-1] - times[0])
    assert 40.0 < rate <= 102.0, rate  # 100 Hz target, never faster; slower only under heavy load
    for topic in (
        msgs.ARM_TARGET["right"],
        msgs.TORSO_TARGET,
        msgs.CHASSIS_TARGET,
        msgs.GRIPPER_TARGET["left"],
    ):
        n = len(standin.messages(topic, since=t0 + 0.2))
        assert abs(n - len(window)) <= 3, topic  # every topic on every tick
    _, last = window[-1]
    np.testing.assert_allclose(last["position"], NEUTRAL["left_arm"])
    assert len(last["position"]) == 6 and last["header"]["seq"] > 0
    assert standin.errors == []  # every message matched its advertised type's schema
    assert backend.client.status_messages == []  # and the bridge never complained


def test_state_messages_update_the_getters(rig):
    standin, _backend, r1 = rig
    r1.start(state_timeout_s=LIVENESS_S)
    q = r1.last_joint_position
    np.testing.assert_allclose(q["left_arm"], NEUTRAL["left_arm"])
    assert q["left_arm"].shape == (6,) and q["torso"].shape == (4,)
    s = r1.state()
    assert s.joints["right_arm"].velocity.shape == (8,)  # full message kept (the original's [:6] bug)
    assert s.joints["left_arm"].seq == 1 and s.joints["left_arm"].stamp == 1001.0
    g = r1.last_gripper_state
    assert (g["left"].position, g["left"].velocity, g["left"].effort, g["right"].position) == (
        42.0,
        0.5,
        1.5,
        7.0,
    )
    np.testing.assert_allclose(r1.curr_base_velocity, [0.2, -0.1, 0.3])  # rotated into the base frame
    pcd = r1.last_pointcloud
    np.testing.assert_array_equal(pcd["rgb"], [[255, 0, 0], [0, 128, 255]])
    obs = r1.raw_obs()
    assert obs["qpos/left_gripper"] == 42.0 and obs[layout.POINTCLOUD_XYZ].shape == (2, 3)
    # New messages replace the old ones.
    new_q = np.array([0.1, 0.2, -0.3, 0.4, 0.5, 0.6])
    standin.publish(msgs.ARM_FEEDBACK["left"], joint_feedback(new_q, [0] * 6, [0] * 6, 2000.0, 9))
    assert wait_until(lambda: r1.state().joints["left_arm"].seq == 9, LIVENESS_S)
    np.testing.assert_allclose(r1.last_joint_position["left_arm"], new_q)


def test_a_malformed_state_message_is_rejected_without_ending_the_link(rig):
    standin, backend, r1 = rig
    r1.start(state_timeout_s=LIVENESS_S)
    standin.publish(msgs.TORSO_FEEDBACK, {"header": {}})  # no 'position'
    assert wait_until(lambda: backend.client.callback_errors == 1, LIVENESS_S)
    assert "'position'" in backend.client.last_error and backend.connected
    standin.publish(msgs.TORSO_FEEDBACK, joint_feedback([0.1, 0, 0, 0], [0] * 4, [0] * 4, 5.0, 42))
    assert wait_until(lambda: r1.state().joints["torso"].seq == 42, LIVENESS_S)


def test_dropped_connection_stops_the_base_and_reconnects(rig):
    standin, backend, r1 = rig
    r1.start(state_timeout_s=LIVENESS_S)
    assert r1.wait_homed(LIVENESS_S)
    fwd = {"base_cmd": [0.3, 0.0, 0.0]}

    def drive_until(pred, control=fwd):
        deadline = time.monotonic() + LIVENESS_S
        while not pred() and time.monotonic() < deadline:
            r1.control(**control)
            time.sleep(0.01)
        return pred()

    chassis = msgs.CHASSIS_TARGET

    def last_vx() -> float | None:
        got = standin.messages(chassis)
        return got[-1][1]["linear"]["x"] if got else None

    assert drive_until(lambda: last_vx() == pytest.approx(0.3))
    standin.drop(refuse_s=0.3)
    assert drive_until(lambda: not backend.connected)
    assert drive_until(lambda: backend.connected and standin.connected_clients == 1)
    assert standin.connections_accepted == 2 and r1.link_losses == 1
    assert standin.adverts[chassis]["type"] == "geometry_msgs/Twist"
    reconnected = time.monotonic()
    # The operator still holds the stick: the base stays stopped until a zero command re-arms it.
    assert drive_until(lambda: len(standin.messages(chassis, since=reconnected)) >= 20)
    assert all(m["linear"]["x"] == 0.0 for _, m in standin.messages(chassis, since=reconnected))
    r1.control(base_cmd=[0.0, 0.0, 0.0])
    assert drive_until(lambda: (last_vx() or 0.0) > 0.0)


def test_client_without_server_keeps_trying_and_counts_dropped_publishes():
    c = RosbridgeClient("ws://127.0.0.1:9", reconnect_s=0.05).start()  # port 9: nothing listens
    try:
        c.advertise("/x", "std_msgs/Float32")
        assert not c.wait_connected(0.3)
        assert c.publish("/x", {"data": 1.0}) is False and c.dropped_publishes == 1
        assert "cannot connect" in c.last_error
        with pytest.raises(KeyError, match="advertise"):
            c.publish("/never", {})
    finally:
        c.close()


def test_pointcloud_subscription_is_throttled_to_the_newest_message(rig):
    """The fused cloud is subscribed with rosbridge's throttle_rate (100 ms) and queue_length 1: of a 30 Hz stream
    the backend receives one message per 100 ms, the newest at that time."""
    standin, backend, _r1 = rig
    op = standin.subscribe_ops[msgs.FUSED_POINTCLOUD]
    assert (op["throttle_rate"], op["queue_length"]) == (100, 1)
    assert standin.subscribe_ops[msgs.ARM_FEEDBACK["left"]]["throttle_rate"] == 0  # joint states: every one
    xyz = np.zeros((4096, 3), np.float32)
    rgb = np.zeros((4096, 3), np.uint8)
    time.sleep(0.15)  # past the window of the rig's first cloud
    sent, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 1.0:
        sent += standin.publish(msgs.FUSED_POINTCLOUD, msgs.pointcloud2(xyz, rgb, 2000.0 + sent))
        time.sleep(1 / 30)
    assert 4 <= sent <= 11  # 10 Hz out of ~30 offered (fewer only if this machine is very slow)
    assert wait_until(lambda: backend.state().pointcloud["stamp"] >= 2000.0, LIVENESS_S)


def test_images_decode_as_cv_bridge_gives_them_to_the_reference_recorder(rng):
    """sensor_msgs/Image over rosbridge (base64 ``data``, padded rows) → what ``imgmsg_to_cv2(msg, "rgb8")`` and
    ``(msg, "32FC1")`` give the reference's recorder; 16UC1 millimetres become metres (0: no depth, NaN)."""
    rgb = rng.integers(0, 256, (5, 7, 3), np.uint8)
    alpha = np.full((5, 7, 1), 255, np.uint8)
    for enc, pixels in (("rgb8", rgb), ("bgr8", rgb[..., ::-1]), ("rgba8", np.concatenate([rgb, alpha], -1)),
                        ("bgra8", np.concatenate([rgb[..., ::-1], alpha], -1))):  # fmt: skip
        got = msgs.decode_rgb(image(pixels, enc, 12.25, pad=3), "/cam/rgb")
        np.testing.assert_array_equal(got["rgb"], rgb, err_msg=enc)
        assert got["rgb"].dtype == np.uint8 and got["stamp"] == 12.25
    np.testing.assert_array_equal(
        msgs.decode_rgb(image(rgb[..., 0], "mono8", 0.0))["rgb"], rgb[..., [0, 0, 0]]
    )
    depth = rng.uniform(0.3, 5.0, (5, 7)).astype(np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2] = np.nan, np.inf, -np.inf  # the ZED's no-measurement values, kept
    for big in (False, True):
        got = msgs.decode_depth(image(depth, "32FC1", 3.0, pad=4, big_endian=big), "/cam/depth")["depth"]
        assert got.dtype == np.float32 and got.dtype.isnative
        np.testing.assert_array_equal(got, depth)
    mm = np.array([[0, 1000, 2500]], np.uint16)
    np.testing.assert_allclose(msgs.decode_depth(image(mm, "16UC1", 0.0))["depth"], [[np.nan, 1.0, 2.5]])
    with pytest.raises(msgs.MessageError, match=r"/cam/depth: image encoding 'rgb8' .*32FC1"):
        msgs.decode_depth(image(rgb, "rgb8", 0.0), "/cam/depth")
    short = image(depth, "32FC1", 0.0)
    short["data"] = short["data"][:40]
    with pytest.raises(msgs.MessageError, match="/cam/depth: 32FC1 image of 5 x 7 needs rows of 28 bytes"):
        msgs.decode_depth(short, "/cam/depth")


@pytest.fixture
def no_odometry_rig():
    """The real robot's link when the T265 does not publish: joint and gripper states, a fused cloud, no odometry;
    the ZED images subscribed."""
    with robot_link(images=True, odom=False) as link:
        yield link


def test_no_odometry_gives_a_state_with_zero_base_velocity_until_the_t265_reports(no_odometry_rig):
    standin, _backend, r1 = no_odometry_rig
    r1.start(state_timeout_s=LIVENESS_S)  # raised "no robot state" before: the state waited for odometry
    s = r1.state()
    assert s.odom is None and s.base_velocity.tolist() == [0.0, 0.0, 0.0] and s.images == {}
    assert r1.wait_homed(LIVENESS_S)
    standin.publish(msgs.ODOMETRY, odometry([1, 2, 0], [0, 0, 0, 1], [-0.2, 0.1, 0.0], [0, 0, 0.3], 5.0))
    assert wait_until(lambda: r1.state().odom is not None, LIVENESS_S)
    np.testing.assert_allclose(r1.curr_base_velocity, [0.2, -0.1, 0.3])


def test_teleop_records_the_zed_images_without_odometry_in_the_reference_layout(no_odometry_rig, tmp_path):
    """Teleop of the real R1 (over the stand-in) with save_rgbd and no T265: the three cameras' rgb/depth topics
    are subscribed (throttled, queue 1), decoded, and recorded where merge_data_files.py reads them
    (``obs/rgb/{cam}/img`` uint8 (T, H, W, 3), ``obs/depth/{cam}/depth`` float32 (T, H, W)), with their own
    stamps; base velocity zero; an episode recorded before the cameras sent anything is refused, said once."""
    import h5py

    from brs_jax.data import keys
    from brs_jax.hw.joycon import JoyConDevice
    from brs_jax.hw.recorder import Recorder
    from brs_jax.hw.teleop import JoyLoJoyCons, Teleop
    from tests.hw.hid_reports import FakeJoyConHID
    from tests.test_hw_teleop import STICKS, Operator, wait_for_reports

    standin, backend, r1 = no_odometry_rig
    for cam in msgs.ZED_CAMERAS:
        for topic in (msgs.ZED_RGB[cam], msgs.ZED_DEPTH[cam]):
            op = standin.subscribe_ops[topic]
            assert (op["type"], op["throttle_rate"], op["queue_length"]) == (msgs.IMAGE, 100, 1)
    hids = {s: FakeJoyConHID() for s in ("left", "right")}
    station = JoyLoJoyCons(None, {s: JoyConDevice(s, hids[s]).open() for s in hids}, STICKS, stale_s=5.0)
    rec = Recorder(str(tmp_path), save_rgbd=True)
    r1.start(state_timeout_s=LIVENESS_S, thread=False)
    r1.tick()
    teleop = Teleop(r1, station, rec)
    teleop.begin()
    op = Operator(None, hids)
    clock = [0.0]
    teleop._clock = lambda: clock[0]

    def episode(samples: int) -> None:
        for buttons, steps in ((["a"], 10 * samples), ([], 1), (["a"], 1), ([], 1), (["y"], 1), ([], 1)):
            op.joycons(right_buttons=buttons)  # A starts, (release), A stops, (release), Y saves
            wait_for_reports(station, op.t)
            for _ in range(steps):
                teleop.step()
                r1.tick()
                clock[0] += 0.01
        rec.wait(30)

    episode(2)  # the cameras have not sent anything yet
    assert rec.saved == [] and "has no rgb/depth of the 'head' camera" in rec.errors[0]
    assert sum("no rgb/depth images of the head, left_wrist, right_wrist" in m for m in teleop.warnings) == 1
    rng = np.random.default_rng(3)
    sent = {}
    for k, cam in enumerate(msgs.ZED_CAMERAS):
        rgb = rng.integers(0, 256, (6, 8, 3), np.uint8)
        depth = rng.uniform(0.3, 3.0, (6, 8)).astype(np.float32)
        depth[0, :2] = np.nan
        bgra = np.concatenate([rgb[..., ::-1], np.full((6, 8, 1), 255, np.uint8)], -1)  # the ZED's encoding
        assert standin.publish(msgs.ZED_RGB[cam], image(bgra, "bgra8", 50.0 + k, pad=8)) == 1
        assert standin.publish(msgs.ZED_DEPTH[cam], image(depth, "32FC1", 60.0 + k)) == 1
        sent[cam] = rgb, depth
    assert wait_until(lambda: len(backend.state().images) == 3, LIVENESS_S)
    episode(3)
    station.close()
    assert len(rec.saved) == 1, rec.errors
    assert sum("no odometry" in m for m in teleop.warnings) == 1
    with h5py.File(rec.saved[0]) as f:
        t = f.attrs["horizon"]
        assert t >= 3
        np.testing.assert_array_equal(f[keys.ODOM_BASE_VELOCITY][()], 0.0)
        for k, cam in enumerate(msgs.ZED_CAMERAS):
            img, dep = f[f"obs/rgb/{cam}/img"], f[f"obs/depth/{cam}/depth"]
            assert (img.dtype, img.shape, dep.dtype, dep.shape) == (
                np.uint8,
                (t, 6, 8, 3),
                np.float32,
                (t, 6, 8),
            )
            np.testing.assert_array_equal(img[()], np.broadcast_to(sent[cam][0], (t, 6, 8, 3)))
            np.testing.assert_array_equal(dep[()], np.broadcast_to(sent[cam][1], (t, 6, 8)))
            np.testing.assert_array_equal(f[f"obs/rgb/{cam}/stamp"][()], 50.0 + k)
            np.testing.assert_array_equal(f[f"obs/depth/{cam}/stamp"][()], 60.0 + k)
