"""The R1's low-level control stack in JAX: the 10 Hz action becomes a command, the 100 Hz tick turns the
command into actuator set-points.

* Action → command: ``brs_jax.command.robot_command``, the function the robot host uses too (base deadband
  and clip, joint-limit clip, gripper strokes with the task's close stroke and the one open stroke).
* Base: the hardware velocity limits, then a per-tick ramp that respects the paper's acceleration limits
  (``layout.BASE_ACC_LIMIT``, in the base frame). The ramped base-frame velocity is rotated into the world
  frame for the planar base's velocity servos.
* Torso and arms: targets clipped to the joint ranges, then a joint tracker moves
  the servo set-point toward the target by at most the R1Interface interpolation step (0.4 rad arms,
  0.1 rad torso per tick), further capped by the URDF joint velocity limits and a tracker speed cap. The servos are MuJoCo
  position actuators with the impedance gains (``r1.RobotConfig``).
* Grippers: each finger moves toward half the commanded stroke at most its URDF speed per tick.

Everything is pure and works on one environment; the batch comes from ``vmap`` in the wrappers.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import layout
from brs_jax.command import CommandLimits, robot_command
from brs_jax.normalize import NormStats
from brs_jax.sim import r1

TICK = 1.0 / layout.CONTROL_HZ
R1INTERFACE_STEP_ARM = 0.4  # rad per 100 Hz tick (R1Interface interpolation step)
R1INTERFACE_STEP_TORSO = 0.1


def _joint_limits(names: tuple[str, ...], key: str) -> np.ndarray:
    joints = {j["name"]: j for j in r1.kinematics()["joints"]}
    return np.array([joints[n]["limit"][key] for n in names], np.float32)


UPPER_JOINTS = (*r1.TORSO_JOINTS, *r1.LEFT_ARM_JOINTS, *r1.RIGHT_ARM_JOINTS)  # 16, action order
UPPER_LOW = np.array(layout.TORSO_LOW + layout.ARM_LOW + layout.ARM_LOW, np.float32)
UPPER_HIGH = np.array(layout.TORSO_HIGH + layout.ARM_HIGH + layout.ARM_HIGH, np.float32)


def upper_step(max_velocity: tuple[float, ...]) -> np.ndarray:
    """Largest set-point move per tick (16,): R1Interface's interpolation step, the URDF velocity limit and
    the tracker's speed cap (``r1.RobotConfig.max_joint_velocity``, torso 4 then arm 6 values), whichever
    is smallest."""
    r1_step = np.array([R1INTERFACE_STEP_TORSO] * 4 + [R1INTERFACE_STEP_ARM] * 12, np.float32)
    cap = np.array(tuple(max_velocity[:4]) + tuple(max_velocity[4:]) * 2, np.float32) * TICK
    return np.minimum(np.minimum(r1_step, _joint_limits(UPPER_JOINTS, "velocity") * TICK), cap)


FINGER_STEP = float(_joint_limits(r1.GRIPPER_JOINTS["left"], "velocity")[0]) * TICK


@dataclasses.dataclass(frozen=True)
class Command:
    """One 10 Hz command in robot units."""

    base_velocity: jax.Array  # (3,) base frame, m/s and rad/s
    upper: jax.Array  # (16,) torso, left arm, right arm joint targets (rad)
    gripper_stroke: jax.Array  # (2,) left, right, mm


jax.tree_util.register_dataclass(
    Command, data_fields=["base_velocity", "upper", "gripper_stroke"], meta_fields=[]
)


def command_from_action(action: jax.Array, norm_stats: NormStats, close_stroke: float) -> Command:
    """Normalised 21-d action → robot command (``brs_jax.command.robot_command``, as on the robot)."""
    cmd = robot_command(
        norm_stats.unnormalize_actions(action), CommandLimits(gripper_close_stroke=close_stroke)
    )
    upper = jnp.concatenate([cmd["torso"], cmd["left_arm"], cmd["right_arm"]])
    stroke = jnp.concatenate([cmd["left_gripper"], cmd["right_gripper"]])
    return Command(cmd["mobile_base"], upper, stroke)


@dataclasses.dataclass(frozen=True)
class ControllerState:
    """Internal state of the 100 Hz controllers (set-points being ramped)."""

    base_velocity: jax.Array  # (3,) current base-frame velocity set-point
    base_pose: jax.Array  # (3,) world x, y, yaw set-point: the commanded velocity, integrated
    upper: jax.Array  # (16,) joint set-points
    fingers: jax.Array  # (4,) finger set-points (m)


jax.tree_util.register_dataclass(
    ControllerState, data_fields=["base_velocity", "base_pose", "upper", "fingers"], meta_fields=[]
)


def init_controller(base_q: jax.Array, upper_q: jax.Array, fingers_q: jax.Array) -> ControllerState:
    """Controllers at rest, holding the measured configuration."""
    f32 = jnp.float32
    return ControllerState(jnp.zeros(3, f32), base_q.astype(f32), upper_q.astype(f32), fingers_q.astype(f32))


def tick(
    state: ControllerState, command: Command, base_kp: jax.Array, base_kv: jax.Array, step: jax.Array
) -> tuple[ControllerState, jax.Array]:
    """One 100 Hz controller tick. Returns the new state and the actuator controls (``r1.ACTUATOR_ORDER``).

    The base servo is a velocity loop with position hold, like a wheel drive's PI loop: its input is
    ``kp * pose_setpoint + kv * velocity_setpoint`` (the actuator adds ``-kp q - kv q̇``), so it tracks the
    ramped velocity and does not drift under contact forces when commanded to stand still.
    """
    acc = jnp.asarray(layout.BASE_ACC_LIMIT, jnp.float32) * TICK
    vel = jnp.clip(
        command.base_velocity, -jnp.asarray(layout.BASE_VEL_LIMIT), jnp.asarray(layout.BASE_VEL_LIMIT)
    )
    v = state.base_velocity + jnp.clip(vel - state.base_velocity, -acc, acc)
    c, s = jnp.cos(state.base_pose[2]), jnp.sin(state.base_pose[2])
    v_world = jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
    pose = state.base_pose + TICK * v_world
    base_ctrl = base_kp * pose + base_kv * v_world

    target = jnp.clip(command.upper, UPPER_LOW, UPPER_HIGH)
    upper = state.upper + jnp.clip(target - state.upper, -step, step)

    finger_target = jnp.repeat(command.gripper_stroke / 2000.0, 2)  # mm stroke → m per finger
    fingers = state.fingers + jnp.clip(finger_target - state.fingers, -FINGER_STEP, FINGER_STEP)
    ctrl = jnp.concatenate([base_ctrl, upper, fingers])
    return ControllerState(v, pose, upper, fingers), ctrl


def stroke_mm(fingers_q: Any) -> Any:
    """Gripper stroke in mm from the two finger positions (..., 2) in m."""
    return 1000.0 * (fingers_q[..., 0] + fingers_q[..., 1])
