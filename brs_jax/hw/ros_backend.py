"""The real R1 over rosbridge: the Galaxea ROS1 topics of ``hardware_spec.md`` c, no ROS on the workstation.

Each tick publishes the two arm and the torso targets (``sensor_msgs/JointState``, positions only), the
chassis velocity (``geometry_msgs/Twist``) and both gripper strokes (``std_msgs/Float32``, latched) at the
interface's 100 Hz. Feedback (HDAS joint states, grippers, T265 odometry, optionally the fused point cloud)
updates the state the getters read. The cloud comes from ``/r1_jetson/fused_pcd`` (the reference's Jetson node
or ``python -m brs_jax.hw.pcd_fusion``), throttled by rosbridge to ``pointcloud_throttle_ms`` (a 4096-point
cloud is ~87 KB of base64 JSON; the recorder and the policy read 10 Hz), or from a callable such as
``FusionNode.latest`` in the same process. The T265 publishes at 200 Hz; ``odom_throttle_ms`` thins it. The
link state is :attr:`connected`; :class:`R1Interface` stops the base when it drops, and the client reconnects
and re-advertises by itself.

The state is there once the arms, the torso and the grippers have reported; odometry is not waited for (the
reference does not): until the T265 reports, ``RobotState.odom`` is None and the base velocity zero.

With ``images=True`` (recordings with ``save_rgbd``) the three ZED cameras' rgb and depth images are subscribed
as the reference's recorder reads them (``ros_msgs.ZED_RGB`` / ``ZED_DEPTH``), throttled to
``image_throttle_ms`` with queue length 1, decoded on arrival (``ros_msgs.decode_rgb`` / ``decode_depth``) and
handed out as ``RobotState.images`` ({camera: {"rgb", "depth", "stamp", "depth_stamp"}}, the cameras that have
sent both). Each image is raw pixels in base64 JSON: a 640 × 360 camera is ~1.2 MB per image, so six of them at
10 Hz are ~74 MB/s on the link; record at a low ZED resolution (docs/hardware.md).

The arm feedback keeps the full message arrays (the original sliced ``[data.velocity][:6]``, a list of one,
``hardware_spec.md`` §11.4); the interface cuts positions to 6/4 where it needs to.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from brs_jax.data.lowdim import odom_to_base_velocity
from brs_jax.hw import ros_msgs as msgs
from brs_jax.hw.robot import ARM_SIDES, Command, GripperState, JointGroupState, OdomState, RobotState
from brs_jax.hw.rosbridge import Callback, RosbridgeClient


class RosR1Backend:
    """Backend for :class:`~brs_jax.hw.robot.R1Interface` on a rosbridge websocket (``ws://host:9090``)."""

    def __init__(
        self,
        client: RosbridgeClient,
        *,
        pointcloud: bool | Callable[[], Mapping[str, Any] | None] = True,
        pointcloud_throttle_ms: int = 100,
        odom_throttle_ms: int = 10,
        images: bool = False,
        image_throttle_ms: int = 100,
        clock: Any = time.time,
    ) -> None:
        self.client = client
        self._clock = clock
        self._pcd_source = pointcloud if callable(pointcloud) else None
        self._lock = threading.Lock()
        self._joints: dict[str, JointGroupState] = {}
        self._grippers: dict[str, GripperState] = {}
        self._odom: OdomState | None = None
        self._pcd: dict[str, Any] | None = None
        self._rgb: dict[str, dict[str, Any]] = {}
        self._depth: dict[str, dict[str, Any]] = {}
        self._images = images
        self._seq = 0
        for side in ARM_SIDES:
            client.advertise(msgs.ARM_TARGET[side], msgs.JOINT_STATE, queue_size=10)
            client.advertise(msgs.GRIPPER_TARGET[side], msgs.FLOAT32, latch=True, queue_size=1)
        client.advertise(msgs.TORSO_TARGET, msgs.JOINT_STATE, queue_size=10)
        client.advertise(msgs.CHASSIS_TARGET, msgs.TWIST, queue_size=10)
        for side in ARM_SIDES:
            client.subscribe(msgs.ARM_FEEDBACK[side], msgs.JOINT_STATE, self._on_joints(f"{side}_arm"))
            client.subscribe(msgs.GRIPPER_FEEDBACK[side], msgs.JOINT_STATE, self._on_gripper(side))
        client.subscribe(msgs.TORSO_FEEDBACK, msgs.JOINT_STATE, self._on_joints("torso"))
        client.subscribe(msgs.ODOMETRY, msgs.ODOMETRY_TYPE, self._on_odom, throttle_ms=odom_throttle_ms)
        if pointcloud is True:
            client.subscribe(msgs.FUSED_POINTCLOUD, msgs.POINTCLOUD2, self._on_pcd,
                             throttle_ms=pointcloud_throttle_ms, queue_length=1)  # fmt: skip
        for cam in msgs.ZED_CAMERAS if images else ():
            for topic, store, decode in ((msgs.ZED_RGB[cam], self._rgb, msgs.decode_rgb),
                                         (msgs.ZED_DEPTH[cam], self._depth, msgs.decode_depth)):  # fmt: skip
                client.subscribe(topic, msgs.IMAGE, self._on_image(cam, topic, store, decode),
                                 throttle_ms=image_throttle_ms, queue_length=1)  # fmt: skip

    @classmethod
    def connect(cls, url: str, *, timeout_s: float = 5.0, **kwargs: Any) -> RosR1Backend:
        """A started backend on ``url`` (keyword arguments as the constructor's)."""
        client = RosbridgeClient(url)
        backend = cls(client, **kwargs)
        client.start()
        if not client.wait_connected(timeout_s):
            client.close()
            raise ConnectionError(
                f"no rosbridge at {url} within {timeout_s} s ({client.last_error}); on the robot run "
                "roslaunch rosbridge_server rosbridge_websocket.launch (docs/hardware.md)"
            )
        return backend

    # --- callbacks -----------------------------------------------------------------------------------
    def _on_joints(self, group: str) -> Callback:
        def cb(m: Mapping[str, Any]) -> None:
            d = msgs.decode_joint_state(m, f"{group} feedback")
            state = JointGroupState(d["position"], d["velocity"], d["effort"], d["seq"], d["stamp"])
            with self._lock:
                self._joints[group] = state

        return cb

    def _on_gripper(self, side: str) -> Callback:
        def cb(m: Mapping[str, Any]) -> None:
            d = msgs.decode_joint_state(m, f"{side} gripper feedback")
            first = lambda a: float(a[0]) if len(a) else 0.0  # noqa: E731
            state = GripperState(
                first(d["position"]), first(d["velocity"]), first(d["effort"]), d["seq"], d["stamp"]
            )
            with self._lock:
                self._grippers[side] = state

        return cb

    def _on_odom(self, m: Mapping[str, Any]) -> None:
        d = msgs.decode_odometry(m)
        with self._lock:
            self._odom = OdomState(
                d["position"], d["orientation"], d["linear_velocity"], d["angular_velocity"], d["stamp"]
            )

    def _on_pcd(self, m: Mapping[str, Any]) -> None:
        d = msgs.decode_pointcloud2(m)
        with self._lock:
            self._pcd = d

    def _on_image(
        self, cam: str, topic: str, store: dict[str, dict[str, Any]], decode: Callable[..., dict[str, Any]]
    ) -> Callback:
        def cb(m: Mapping[str, Any]) -> None:
            image = decode(m, topic)  # a malformed image is rejected here; the last good one stays
            with self._lock:
                store[cam] = image

        return cb

    # --- Backend -------------------------------------------------------------------------------------
    def send(self, command: Command) -> None:
        t = self._clock()
        self._seq += 1
        c = self.client
        for side in ARM_SIDES:
            c.publish(msgs.ARM_TARGET[side], msgs.joint_state(command.joints[f"{side}_arm"], t, self._seq))
        c.publish(msgs.TORSO_TARGET, msgs.joint_state(command.joints["torso"], t, self._seq))
        c.publish(msgs.CHASSIS_TARGET, msgs.twist(*command.base))
        for side in ARM_SIDES:
            c.publish(msgs.GRIPPER_TARGET[side], msgs.float32(command.gripper_strokes[side]))

    def state(self) -> RobotState | None:
        """None until the arms, the torso and both grippers have reported (odometry is optional)."""
        with self._lock:
            if len(self._joints) < 3 or len(self._grippers) < 2:
                return None
            odom = self._odom
            base_velocity = np.zeros(3, np.float32)
            if odom is not None:
                base_velocity = odom_to_base_velocity(odom.linear_velocity, odom.angular_velocity)
            pcd = self._pcd
            images = None
            if self._images:
                images = {cam: {"rgb": self._rgb[cam]["rgb"], "depth": self._depth[cam]["depth"],
                                "stamp": self._rgb[cam]["stamp"], "depth_stamp": self._depth[cam]["stamp"]}
                          for cam in msgs.ZED_CAMERAS if cam in self._rgb and cam in self._depth}  # fmt: skip
            joints, grippers = dict(self._joints), dict(self._grippers)
        if self._pcd_source is not None:
            pcd = self._pcd_source()
        return RobotState(joints, grippers, odom, np.asarray(base_velocity), pcd, self._clock(), None, images)

    @property
    def connected(self) -> bool:
        return self.client.connected

    def close(self) -> None:
        self.client.close()
