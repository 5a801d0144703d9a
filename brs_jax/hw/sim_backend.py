"""The simulated R1 as a real-time robot: native MuJoCo stepping of a task's MJCF from ``brs_jax.sim``.

The environment supplies the compiled model, the randomised start (``env.reset``), the task's command
restrictions (``wipe_table`` locks the base and torso joints 1–2) and the 100 Hz controllers of
``brs_jax.sim.controllers`` — the same code the batched MJX simulation runs. Each :meth:`send` is one
controller tick followed by ``PhysicsConfig.substeps`` native ``mj_step`` calls, so an
:class:`~brs_jax.hw.robot.R1Interface` ticking at 100 Hz runs the robot in real time.

Odometry is reported like the T265's raw stream (velocities in the pose-tracking frame, which is yawed 180°
at the rear), so recordings post-process exactly as real ones; a task's goal (state-based tasks) comes with
the state in the base-COM frame. With ``rgbd=(width, height)`` the three ZED cameras are rendered
(``brs_jax.sim.cameras.ZedCameras``, lit) on their own thread at ``rgbd_hz`` from a copy of the newest state
and come with it as ``RobotState.images`` (depth outside a camera's range is NaN, as the ZED reports it), for
``Recorder(save_rgbd=True)``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import mujoco
import numpy as np

from brs_jax import layout
from brs_jax.data.lowdim import T265_TO_BASE_ROTATION, odom_to_base_velocity
from brs_jax.hw.looping import PeriodicThread
from brs_jax.hw.robot import ARM_SIDES, Command, GripperState, JointGroupState, OdomState, RobotState

_GROUP_SLICES = {"torso": slice(0, 4), "left_arm": slice(4, 10), "right_arm": slice(10, 16)}


class SimR1Backend:
    """``SimR1Backend("wipe_table", seed=0)``: one simulated R1 for :class:`R1Interface`."""

    def __init__(
        self,
        task: str = "wipe_table",
        *,
        seed: int = 0,
        config: Any = None,
        rgbd: tuple[int, int] | None = None,
        rgbd_hz: float = layout.POLICY_HZ,
    ) -> None:
        import jax
        import jax.numpy as jnp

        from brs_jax.sim import controllers, r1, registry

        self.env = env = registry.make(task, config)
        self.task = task
        self.task_spec: layout.TaskSpec = env.task_spec
        self.model = env.mj_model
        self.data = mujoco.MjData(self.model)
        state0 = jax.jit(env.reset)(jax.random.key(seed))
        for field in ("qpos", "qvel", "mocap_pos", "mocap_quat"):
            getattr(self.data, field)[:] = np.asarray(getattr(state0.data, field))
        mujoco.mj_forward(self.model, self.data)
        # A state-based task's goal is fixed in the world: recover it from the reset observation (base-COM
        # frame) so that it can be re-expressed as the base moves.
        self._world_goal = None
        if layout.GOAL in state0.obs:
            site = env.site["base_link"]
            p, rot = self.data.site_xpos[site], self.data.site_xmat[site].reshape(3, 3)
            self._world_goal = p + rot @ (
                np.asarray(state0.obs[layout.GOAL], np.float64) + r1.base_com_offset()
            )
        self._substeps = env.physics.substeps
        self._upper_act = np.arange(3, 19)  # r1.ACTUATOR_ORDER: base (3), upper (16), fingers (4)
        self._finger_act = np.arange(19, 23)

        def control(cs: Any, upper: Any, base: Any, strokes: Any) -> Any:
            cmd = controllers.Command(base, upper, strokes)
            cmd = env.restrict_command(state0, cmd)  # the task's restrictions, as in the batched env
            return controllers.tick(cs, cmd, env.base_kp, env.base_kv, env.upper_step)

        self._control = jax.jit(control)
        q = self.data.qpos
        self._cs = controllers.init_controller(
            jnp.asarray(q[env.base_qadr]), jnp.asarray(q[env.upper_qadr]), jnp.asarray(q[env.finger_qadr])
        )
        self._lock = threading.Lock()
        self._step_lock = threading.Lock()
        self._seq = 0
        self._t0 = time.time()
        self._state = self._read_state()
        # Compile the tick now (not in the first real-time tick).
        self._control(self._cs, self._cs.upper, np.zeros(3, np.float32), np.zeros(2, np.float32))
        self._images: dict[str, dict[str, Any]] | None = None
        self._cameras: Any = None
        self._camera_thread = None
        if rgbd is not None:
            # The GL context belongs to the thread that makes it: the renderer is built on its own thread.
            self._camera_thread = PeriodicThread(
                "sim-zed-cameras", rgbd_hz, lambda: self._render(rgbd)
            ).start()

    @property
    def camera_error(self) -> BaseException | None:
        """Why the camera thread stopped (e.g. no offscreen GL), or None."""
        return None if self._camera_thread is None else self._camera_thread.error

    def _render(self, size: tuple[int, int]) -> None:
        from brs_jax.sim.cameras import ZedCameras
        from brs_jax.sim.pointcloud import default_cameras

        if self._cameras is None:
            cams = default_cameras()
            self._cameras = ZedCameras(self.env, cams, size={k: size for k in ("head", "left_wrist", "right_wrist")},
                                       shading="lit")  # fmt: skip
        cams = self._cameras
        with self._step_lock:
            for field in ("qpos", "mocap_pos", "mocap_quat"):
                getattr(cams.data, field)[:] = getattr(self.data, field)
            stamp = self._t0 + self.data.time
        mujoco.mj_forward(cams.model, cams.data)
        images = {}
        for cam, (rgb, depth) in cams.render().items():
            intr = cams.intrinsics[cam]
            depth = np.where((depth >= intr.near) & (depth <= intr.far), depth, np.nan).astype(np.float32)
            images[cam] = {"rgb": rgb, "depth": depth, "stamp": stamp}
        with self._lock:
            self._images = images

    # --- Backend -------------------------------------------------------------------------------------
    def send(self, command: Command) -> None:
        upper = np.concatenate([command.joints[g] for g in ("torso", "left_arm", "right_arm")]).astype(
            np.float32
        )
        strokes = np.asarray([command.gripper_strokes[s] for s in ARM_SIDES], np.float32)
        with self._step_lock:  # one tick at a time: MjData is not thread-safe
            self._cs, ctrl = self._control(self._cs, upper, np.asarray(command.base, np.float32), strokes)
            self.data.ctrl[:] = np.asarray(ctrl)
            for _ in range(self._substeps):
                mujoco.mj_step(self.model, self.data)
            state = self._read_state()
        with self._lock:
            self._state = state

    def state(self) -> RobotState | None:
        with self._lock:
            if self._images is None:
                return self._state
            return dataclasses.replace(self._state, images=self._images)

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:
        if self._camera_thread is not None:
            self._camera_thread.stop()

    # --- state ---------------------------------------------------------------------------------------
    def _read_state(self) -> RobotState:
        env, d = self.env, self.data
        self._seq += 1
        t = self._t0 + d.time  # simulated time on a wall-clock epoch: stamps advance with the physics
        q, qd = d.qpos[env.upper_qadr], d.qvel[env.upper_dadr]
        tau = d.actuator_force[self._upper_act]
        joints = {g: JointGroupState(q[s].copy(), qd[s].copy(), tau[s].copy(), self._seq, t)
                  for g, s in _GROUP_SLICES.items()}  # fmt: skip
        fq = d.qpos[env.finger_qadr].reshape(2, 2)
        fd = d.qvel[env.finger_qadr].reshape(2, 2)  # finger joints: qpos address == dof address
        ff = d.actuator_force[self._finger_act].reshape(2, 2)
        # A squeezing finger sinks slightly past its joint range (soft contact); the real gripper's stroke
        # reading stays within its 0–100 mm travel.
        stroke = np.clip(1000 * fq.sum(axis=1), *layout.GRIPPER_STROKE_RANGE)
        grippers = {s: GripperState(float(stroke[i]), float(1000 * fd[i].sum()), float(ff[i].sum()),
                                    self._seq, t) for i, s in enumerate(ARM_SIDES)}  # fmt: skip
        x, y, yaw = d.qpos[env.base_qadr]
        vw = d.qvel[env.base_dadr]
        c, s = np.cos(yaw), np.sin(yaw)
        v_base = np.array([c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1], 0.0])
        w_base = np.array([0.0, 0.0, vw[2]])
        # Velocities as the rear, 180°-yawed T265 reports them (T265_TO_BASE_ROTATION maps them back).
        lin = v_base @ T265_TO_BASE_ROTATION
        ang = w_base @ T265_TO_BASE_ROTATION
        odom = OdomState(
            np.array([x, y, 0.0]), np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]), lin, ang, t
        )
        goal = None
        if self._world_goal is not None:
            goal = np.asarray(env.to_base_com(d, self._world_goal), np.float32)
        return RobotState(joints, grippers, odom, odom_to_base_velocity(lin, ang), None, t, goal)
