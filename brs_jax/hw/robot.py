"""The R1 interface: ``control(arm_cmd, gripper_cmd, torso_cmd, base_cmd)`` and state getters in robot
units, over a backend — the simulated R1 (:mod:`brs_jax.hw.sim_backend`) or the real one over rosbridge
(:mod:`brs_jax.hw.ros_backend`) — with the same safety layer for both.

``control()`` only records the wish (validated, clipped to the joint limits, base deadband and clip as the
original); a 100 Hz tick thread turns it into commands:

* **homing first**: from the measured pose the targets move slowly (``home_speed``) to the neutral pose, or
  to a task's start pose (``start(pose=...)``, the reference rollouts' ``INITIAL_QPOS``); commands are
  ignored (and the base held) until that is done;
* **rate-limited tracking**: each joint target follows the wish with bounded velocity and acceleration
  (braking in time to stop on the wish), so a jump of the wish never becomes a jump of the robot;
* **base**: bounded acceleration; a **watchdog** stops it when ``control()`` calls cease for
  ``watchdog_s``, and so does a dropped link; after either, the base stays stopped until a zero base
  command has been seen (re-arm), so a stick still held never restarts it by surprise;
* **software e-stop** (:meth:`R1Interface.estop`): in the calling thread, at once, the base is zeroed and
  the joint targets stop where they are, and that command is sent; commands are ignored until
  :meth:`R1Interface.release_estop` (then the base needs its zero command again).

Actions become commands through :mod:`brs_jax.command`, the function the simulator uses too; the
deployment settings of a reference task (deploy base range, close stroke) come from
:meth:`SafetyConfig.for_task`.

The original had none of this (``hardware_spec.md`` c: "no velocity/acceleration limits, no watchdog; the
first control() call drives the arms straight to wherever JoyLo maps").
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from brs_jax import command, layout
from brs_jax.hw.looping import PeriodicThread

ARM_SIDES = ("left", "right")
JOINT_GROUPS = ("left_arm", "right_arm", "torso")
_LOW = {"left_arm": np.asarray(layout.ARM_LOW), "right_arm": np.asarray(layout.ARM_LOW),
        "torso": np.asarray(layout.TORSO_LOW)}  # fmt: skip
_HIGH = {"left_arm": np.asarray(layout.ARM_HIGH), "right_arm": np.asarray(layout.ARM_HIGH),
         "torso": np.asarray(layout.TORSO_HIGH)}  # fmt: skip
NEUTRAL = {
    "left_arm": np.asarray(layout.NEUTRAL_LEFT_ARM),
    "right_arm": np.asarray(layout.NEUTRAL_RIGHT_ARM),
    "torso": np.asarray(layout.TORSO_STAND),
}


# --- state ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class JointGroupState:
    position: np.ndarray
    velocity: np.ndarray  # may be empty: a JointState is allowed to carry no velocities
    effort: np.ndarray
    seq: int = 0
    stamp: float = 0.0


@dataclasses.dataclass(frozen=True)
class GripperState:
    position: float  # stroke, mm (0 closed … 100 open)
    velocity: float = 0.0
    effort: float = 0.0
    seq: int = 0
    stamp: float = 0.0


@dataclasses.dataclass(frozen=True)
class OdomState:
    """Raw odometry in the T265 pose-tracking frame, as the recorder stores it."""

    position: np.ndarray  # (3,)
    orientation: np.ndarray  # (4,) x, y, z, w
    linear_velocity: np.ndarray  # (3,)
    angular_velocity: np.ndarray  # (3,)
    stamp: float = 0.0


@dataclasses.dataclass(frozen=True)
class RobotState:
    joints: Mapping[str, JointGroupState]  # JOINT_GROUPS
    grippers: Mapping[str, GripperState]  # "left", "right"
    odom: OdomState | None  # None: no odometry received (base_velocity is then zero)
    base_velocity: np.ndarray  # (3,) v_x, v_y, ω_z in the base frame
    pointcloud: Mapping[str, np.ndarray] | None = None  # xyz (N, 3) f32 base-COM frame, rgb (N, 3) u8
    stamp: float = 0.0
    goal: np.ndarray | None = None  # state-based tasks (simulation): the goal in the base-COM frame
    # The three ZED cameras (optional, for recordings with save_rgbd): {"head", "left_wrist", "right_wrist"}
    # → {"rgb": (H, W, 3) uint8, "depth": (H, W) float32 m, "stamp": float}.
    images: Mapping[str, Mapping[str, Any]] | None = None


@dataclasses.dataclass(frozen=True)
class Command:
    """What a backend executes in one tick: joint targets (rad), base velocity, gripper strokes (mm)."""

    joints: Mapping[str, np.ndarray]
    base: np.ndarray
    gripper_strokes: Mapping[str, float]


class Backend(Protocol):
    def send(self, command: Command) -> None: ...

    def state(self) -> RobotState | None: ...

    @property
    def connected(self) -> bool: ...

    def close(self) -> None: ...


# --- safety -----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    arm_speed: float = 2.0  # rad/s, max target speed per joint while tracking
    arm_accel: float = 10.0  # rad/s²
    torso_speed: float = 0.5
    torso_accel: float = 2.0
    home_speed: float = 0.3  # rad/s of the slow move to the neutral pose
    home_tolerance: float = 1e-3  # rad: homing is done when every target is this close to neutral
    base_accel: tuple[float, float, float] = layout.BASE_ACC_LIMIT
    watchdog_s: float = 0.25  # base stops when control() has not been called for this long
    base_rearm: bool = True  # after a watchdog stop or link loss, move again only after a zero base command
    # Action → command (base deadband/limit, gripper strokes); the default is the teleop scripts' (1 mm close).
    limits: command.CommandLimits = dataclasses.field(default_factory=command.CommandLimits)

    @classmethod
    def for_task(cls, spec: layout.TaskSpec, **changes: Any) -> SafetyConfig:
        """The deployment settings of a reference rollout of ``spec`` (``CommandLimits.for_task``)."""
        return cls(limits=command.CommandLimits.for_task(spec), **changes)


def rate_limit(
    pos: np.ndarray, vel: np.ndarray, goal: np.ndarray, speed: float, accel: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """One step of a target that moves toward ``goal`` with |v| ≤ speed, |a| ≤ accel, braking so that it
    stops on the goal without overshoot; returns (position, velocity)."""
    err = goal - pos
    # The fastest speed from which whole-tick decelerations of accel·dt still stop within |err|:
    # dt·Δ·n(n+1)/2 ≤ |err| with v = n·Δ, Δ = accel·dt (the discrete form of √(2·a·|err|)).
    dv = accel * dt
    v_brake = np.sign(err) * dv * 0.5 * (np.sqrt(1.0 + 8.0 * np.abs(err) / (dt * dv)) - 1.0)
    v_want = np.clip(np.clip(v_brake, -speed, speed), -np.abs(err) / dt, np.abs(err) / dt)
    v = vel + np.clip(v_want - vel, -dv, dv)
    new = pos + v * dt
    # Arrived (or crossed): sit on the goal at rest.
    done = (np.abs(goal - new) < 1e-9) | (np.sign(goal - new) != np.sign(err))
    return np.where(done, goal, new), np.where(done, 0.0, v)


def gripper_stroke(a: float, cfg: SafetyConfig) -> float:
    """Closedness command a ∈ [0, 1] (1 = close) → stroke in mm (``brs_jax.command.gripper_stroke``)."""
    if not (0.0 <= a <= 1.0) or math.isnan(a):
        raise ValueError(f"gripper command must be in [0, 1] (1 = close), got {a}")
    return float(command.gripper_stroke(float(a), cfg.limits))


class RobotError(RuntimeError):
    """The robot gave no state in time, or a command was malformed."""


def start_for_deployment(
    r1: R1Interface,
    spec: layout.TaskSpec,
    *,
    confirm: Callable[[str], object] | None = input,
    timeout_s: float = 120.0,
    state_timeout_s: float = 10.0,
) -> None:
    """The reference rollouts' reset: once the operator confirms (``confirm(prompt)`` returns; ``None``:
    scripted, no questions), move slowly to the task's start pose with the grippers at
    ``layout.START_GRIPPER_CLOSEDNESS`` (a task without one: the neutral pose, grippers as they are — a
    simulated task may start holding its tool), wait until there, and ask again before the policy runs.
    Nothing is sent to the robot before the first confirmation."""
    pose = spec.start_pose
    where = "the task's start pose" if pose is not None else "the neutral pose"
    if confirm is not None:
        confirm(f"Press ENTER to move the R1 slowly to {where} ...")
    gripper = layout.START_GRIPPER_CLOSEDNESS if pose is not None else None
    r1.start(pose=pose, gripper=gripper, state_timeout_s=state_timeout_s)
    if not r1.wait_homed(timeout_s):
        raise RobotError(f"the R1 did not reach {where} within {timeout_s} s")
    if confirm is not None:
        confirm("At the start pose. Press ENTER to start the policy ...")


# --- the interface ----------------------------------------------------------------------------------
class R1Interface:
    """One R1 (simulated or real): see the module docstring. ``start()`` begins homing and ticking."""

    def __init__(
        self,
        backend: Backend,
        safety: SafetyConfig = SafetyConfig(),
        *,
        hz: float = layout.CONTROL_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.backend = backend
        self.safety = safety
        self.dt = 1.0 / hz
        self._hz = hz
        self._clock = clock
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._thread: PeriodicThread | None = None
        self._target: dict[str, np.ndarray] = {}
        self._target_vel: dict[str, np.ndarray] = {}
        self._wish: dict[str, np.ndarray] = {}
        self._base = np.zeros(3)
        self._base_wish = np.zeros(3)
        self._strokes = {s: safety.limits.gripper_open_stroke for s in ARM_SIDES}
        self._home: dict[str, np.ndarray] = {g: q.copy() for g, q in NEUTRAL.items()}
        self._last_control = -math.inf
        self.homed = False
        self.estopped = False
        self.base_armed = True
        self.clipped_commands = 0
        self.watchdog_trips = 0
        self.link_losses = 0
        self._was_connected = True

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(
        self,
        *,
        state_timeout_s: float = 10.0,
        thread: bool = True,
        pose: Mapping[str, Any] | None = None,
        gripper: float | None = None,
    ) -> R1Interface:
        """Wait for the first state, begin homing from it to ``pose`` ({torso, left_arm, right_arm}; default
        the neutral pose), grippers to closedness ``gripper`` (default: kept as measured); with ``thread``,
        tick at 100 Hz in the background (otherwise the caller calls :meth:`tick`)."""
        home = {g: NEUTRAL[g].copy() for g in JOINT_GROUPS}
        for g, q in (pose or {}).items():
            if g not in home:
                raise ValueError(f"start pose: unknown joint group {g!r}, expected one of {JOINT_GROUPS}")
            home[g] = self._checked(f"start pose {g!r}", q, len(_LOW[g]))
            if np.any(home[g] < _LOW[g]) or np.any(home[g] > _HIGH[g]):
                raise ValueError(
                    f"start pose {g!r} {home[g]} is outside the joint limits {_LOW[g]} … {_HIGH[g]}"
                )
        deadline = time.monotonic() + state_timeout_s
        state = self.backend.state()
        while state is None and time.monotonic() < deadline:
            time.sleep(0.01)
            state = self.backend.state()
        if state is None:
            raise RobotError(f"no robot state within {state_timeout_s} s (is the robot/bridge running?)")
        with self._lock:
            for g in JOINT_GROUPS:
                q = np.clip(
                    np.asarray(state.joints[g].position[: len(_LOW[g])], np.float64), _LOW[g], _HIGH[g]
                )
                self._target[g] = q
                self._target_vel[g] = np.zeros_like(q)
                self._wish[g] = home[g].copy()
            self._home = home
            self._strokes = {s: float(state.grippers[s].position) for s in ARM_SIDES}
            if gripper is not None:
                self._strokes = {s: gripper_stroke(gripper, self.safety) for s in ARM_SIDES}
            self.homed = False
        if thread:
            self._thread = PeriodicThread("r1-interface", self._hz, self.tick, self._on_tick_error).start()
        return self

    def close(self) -> None:
        """Stop the base, stop ticking, close the backend."""
        if self._thread is not None:
            self._thread.stop()
        self.stop_mobile_base()
        try:
            if self._target:
                self.backend.send(self._command())
        finally:
            self.backend.close()

    def wait_homed(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self.homed and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.homed

    # --- commands ------------------------------------------------------------------------------------
    def control(
        self,
        arm_cmd: Mapping[str, Any] | None = None,
        gripper_cmd: Mapping[str, float] | None = None,
        torso_cmd: Any = None,
        base_cmd: Any = None,
    ) -> dict[str, np.ndarray]:
        """Set what the robot should do (``None`` keeps the previous wish). Arms: {"left", "right"} → (6,)
        rad; grippers: {"left", "right"} → closedness in [0, 1]; torso (4,) rad; base (3,) m/s, m/s, rad/s.
        Returns the action as recorded (limits, deadband and clip applied; grippers as strokes)."""
        wish: dict[str, np.ndarray] = {}
        if arm_cmd is not None:
            for side in ARM_SIDES:
                if side in arm_cmd:
                    wish[f"{side}_arm"] = self._checked(f"arm_cmd[{side!r}]", arm_cmd[side], 6)
        if torso_cmd is not None:
            wish["torso"] = self._checked("torso_cmd", torso_cmd, 4)
        for g, q in wish.items():
            clipped = np.clip(q, _LOW[g], _HIGH[g])
            if not np.array_equal(clipped, q):
                self.clipped_commands += 1
            wish[g] = clipped
        base = None
        if base_cmd is not None:
            base = command.base_command(self._checked("base_cmd", base_cmd, 3), self.safety.limits)
        strokes = {s: gripper_stroke(float(a), self.safety) for s, a in (gripper_cmd or {}).items()}
        with self._lock:
            self._last_control = self._clock()
            if self.estopped:  # commands are ignored until release_estop(); the watchdog stays fed
                wish, base, strokes = {}, None, {}
            self._wish.update(wish)
            if base is not None:
                self._base_wish = base
                if not self.base_armed and not np.any(base):
                    self.base_armed = True
            self._strokes.update(strokes)
            action = {g: self._wish[g].copy() for g in JOINT_GROUPS if g in self._wish}
            action["mobile_base"] = self._base_wish.copy()
            for s in ARM_SIDES:
                action[f"{s}_gripper"] = np.float64(self._strokes[s])
        return action

    def estop(self) -> Command:
        """Software e-stop, effective in this call: base zero, joint targets held where they are, and that
        command sent now (not at the next tick). Latched until :meth:`release_estop`."""
        with self._send_lock:
            with self._lock:
                self.estopped = True
                self._base = np.zeros(3)
                self._base_wish = np.zeros(3)
                self.base_armed = not self.safety.base_rearm
                for g in self._target:
                    self._wish[g] = self._target[g].copy()
                    self._target_vel[g] = np.zeros_like(self._target[g])
                cmd = self._command()
            self.backend.send(cmd)
        return cmd

    def release_estop(self) -> None:
        """Accept commands again (the base after a zero base command, as after a watchdog stop)."""
        with self._lock:
            self.estopped = False

    def stop_mobile_base(self) -> None:
        """Zero base velocity now (no deceleration ramp), and require a zero command before moving again."""
        with self._lock:
            self._base = np.zeros(3)
            self._base_wish = np.zeros(3)
            self.base_armed = not self.safety.base_rearm

    @staticmethod
    def _checked(name: str, value: Any, width: int) -> np.ndarray:
        a = np.asarray(value, np.float64).reshape(-1)
        if a.shape != (width,):
            raise ValueError(f"{name} must have {width} values, got shape {np.shape(value)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has non-finite values: {a}")
        return a

    # --- the tick ------------------------------------------------------------------------------------
    def tick(self) -> Command:
        """One control period: watchdog, homing or rate-limited tracking, base ramp; sends the command."""
        with self._send_lock:  # an e-stop's command is never overtaken by a tick computed before it
            return self._tick()

    def _tick(self) -> Command:
        now = self._clock()
        connected = self.backend.connected
        with self._lock:
            if not connected and self._was_connected:
                self.link_losses += 1
            stale = now - self._last_control > self.safety.watchdog_s
            if (stale or not connected) and (np.any(self._base) or np.any(self._base_wish)):
                if connected:
                    self.watchdog_trips += 1
                self._base = np.zeros(3)
                self._base_wish = np.zeros(3)
                self.base_armed = not self.safety.base_rearm
            self._was_connected = connected
            cfg = self.safety
            if not self.homed and not self.estopped:
                for g in JOINT_GROUPS:
                    accel = cfg.torso_accel if g == "torso" else cfg.arm_accel
                    self._target[g], self._target_vel[g] = rate_limit(
                        self._target[g], self._target_vel[g], self._home[g], cfg.home_speed, accel, self.dt
                    )
                self.homed = all(np.all(np.abs(self._target[g] - self._home[g]) < cfg.home_tolerance)
                                 for g in JOINT_GROUPS)  # fmt: skip
                self._base = np.zeros(3)
            else:
                for g in JOINT_GROUPS:
                    speed, accel = (
                        (cfg.torso_speed, cfg.torso_accel) if g == "torso" else (cfg.arm_speed, cfg.arm_accel)
                    )
                    self._target[g], self._target_vel[g] = rate_limit(
                        self._target[g], self._target_vel[g], self._wish[g], speed, accel, self.dt
                    )
                goal = self._base_wish if self.base_armed else np.zeros(3)
                step = np.asarray(cfg.base_accel) * self.dt
                self._base = self._base + np.clip(goal - self._base, -step, step)
            command = self._command()
        self.backend.send(command)
        return command

    def _command(self) -> Command:
        return Command(
            {g: self._target[g].copy() for g in JOINT_GROUPS}, self._base.copy(), dict(self._strokes)
        )

    def _on_tick_error(self, e: BaseException) -> None:
        # The tick thread died (a backend failure): best effort to leave the base stopped.
        self._base = np.zeros(3)
        with contextlib.suppress(Exception):
            self.backend.send(self._command())

    @property
    def tick_error(self) -> BaseException | None:
        return None if self._thread is None else self._thread.error

    @property
    def tick_hz(self) -> float:
        return 0.0 if self._thread is None else self._thread.achieved_hz

    # --- getters (robot units) -----------------------------------------------------------------------
    def state(self) -> RobotState:
        s = self.backend.state()
        if s is None:
            raise RobotError("the robot has not sent any state yet")
        return s

    @property
    def last_joint_position(self) -> dict[str, np.ndarray]:
        """{left_arm (6), right_arm (6), torso (4)}, clipped to the joint limits."""
        s = self.state()
        return {g: np.clip(s.joints[g].position[: len(_LOW[g])], _LOW[g], _HIGH[g]) for g in JOINT_GROUPS}

    @property
    def last_joint_velocity(self) -> dict[str, np.ndarray]:
        """As the robot reports them; a group whose state carries no velocities gives an empty array."""
        s = self.state()
        return {g: np.asarray(s.joints[g].velocity[: len(_LOW[g])]) for g in JOINT_GROUPS}

    @property
    def last_gripper_state(self) -> dict[str, GripperState]:
        return dict(self.state().grippers)

    @property
    def curr_base_velocity(self) -> np.ndarray:
        return np.asarray(self.state().base_velocity)

    @property
    def last_pointcloud(self) -> Mapping[str, np.ndarray] | None:
        return self.state().pointcloud

    def raw_obs(self) -> dict[str, np.ndarray]:
        """The raw observation of ``docs/architecture.md`` §1 (what a policy's ``act`` takes)."""
        s = self.state()
        obs = {
            "odom/base_velocity": np.asarray(s.base_velocity, np.float32),
            "qpos/torso": np.asarray(s.joints["torso"].position[:4], np.float32),
            "qpos/left_arm": np.asarray(s.joints["left_arm"].position, np.float32),
            "qpos/right_arm": np.asarray(s.joints["right_arm"].position, np.float32),
            "qpos/left_gripper": np.float32(s.grippers["left"].position),
            "qpos/right_gripper": np.float32(s.grippers["right"].position),
        }
        if s.pointcloud is not None:
            obs[layout.POINTCLOUD_XYZ] = np.asarray(s.pointcloud["xyz"], np.float32)
            obs[layout.POINTCLOUD_RGB] = np.asarray(s.pointcloud["rgb"], np.uint8)
        if s.goal is not None:
            obs[layout.GOAL] = np.asarray(s.goal, np.float32)
        return obs
