"""Scripted experts for the simulated tasks: whole-body differential IK toward task-space waypoints, in JAX.

An expert is a pair of pure, vmappable functions

    init(state) -> expert_state
    act(state, expert_state, key) -> (action21, expert_state)   # normalised action, as a policy's

so evaluation can run it in the same fused loop as a learned policy (no host callbacks). The registry's
``brs_jax.sim.make_expert(env)`` returns the task's expert; it reads only ``state.data`` and the task state,
never future information.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from brs_jax import layout
from brs_jax.mjx_env import State
from brs_jax.sim import ik
from brs_jax.sim.env_base import R1Env
from brs_jax.sim.tasks import put_box_on_shelf as box_task


@dataclasses.dataclass(frozen=True)
class Expert:
    init: Callable[[State], Any]
    act: Callable[[State, Any, jax.Array], tuple[jax.Array, Any]]


def _action(
    env: R1Env, base: jax.Array, upper: jax.Array, close_left: jax.Array, close_right: jax.Array
) -> jax.Array:
    """Robot-unit command parts → the normalised 21-d action (grippers: True = close)."""
    stroke = lambda c: jnp.where(c, 0.0, layout.GRIPPER_STROKE_RANGE[1])  # noqa: E731
    return env.norm_stats.normalize_actions(
        {
            "mobile_base": base,
            "torso": upper[0:4],
            "left_arm": upper[4:10],
            "left_gripper": stroke(close_left),
            "right_arm": upper[10:16],
            "right_gripper": stroke(close_right),
        }
    )


# --- wipe_table --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class WipeExpertConfig:
    speed: float = 0.2  # m/s of the commanded sponge along the table
    approach_gain: float = 0.5  # fraction of the remaining distance the target covers per step near the goal
    press: float = 0.02  # m the commanded sponge sits below the surface (sets the contact force)
    descend_step: float = 0.02  # m per step toward the surface
    airborne_speed_scale: float = 0.3  # lateral speed while the sponge is above the table


def _target_kinematics(env: R1Env, state: State, upper: jax.Array) -> Any:
    """Kinematics of the robot at the commanded joint targets (everything else as measured)."""
    from mujoco import mjx

    qpos = state.data.qpos.at[env.upper_qadr].set(upper)
    m = env.episode_model(state.info["task"])
    return mjx.com_pos(m, mjx.kinematics(m, state.data.replace(qpos=qpos)))


def wipe_table_expert(env: Any, cfg: WipeExpertConfig = WipeExpertConfig()) -> Expert:
    """Put the sponge on the table, then slide it straight to the goal with the gripper pointing down.

    The expert integrates its joint targets on the kinematic model (so the servos' lag does not slow it
    down) and aims past the goal by the measured tracking error (so friction does not leave it short). The
    whole-body IK moves torso joints 3-4 and the right arm, with a null-space pull toward the start
    posture. Deterministic given the start and the goal, smooth, and it only reads the current state.
    """
    c = env.config
    solve_idx = np.array([2, 3, *range(10, 16)])  # torso 3-4, right arm, in UPPER_JOINTS order
    dofs = env.upper_dadr[solve_idx]
    posture = jnp.asarray(np.array([*c.start_torso, *c.start_right_arm], np.float32))
    dt = 1.0 / layout.POLICY_HZ
    table_z = env.table_top_z
    down = jnp.array([0.0, 0.0, -1.0])

    def init(state: State) -> dict[str, jax.Array]:
        return {"upper": state.data.qpos[env.upper_qadr]}

    def act(state: State, es: dict[str, jax.Array], key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        goal = state.info["task"]["goal"]
        measured = state.data.site_xpos[env.sponge_site]
        dt_kin = _target_kinematics(env, state, es["upper"])
        commanded = dt_kin.site_xpos[env.sponge_site]
        aim = goal[:2] + (commanded[:2] - measured[:2])
        delta = aim - commanded[:2]
        dist = jnp.linalg.norm(delta)
        on_table = measured[2] < table_z + 0.008
        step = jnp.minimum(cfg.speed * dt, cfg.approach_gain * dist)
        step = step * jnp.where(on_table, 1.0, cfg.airborne_speed_scale)
        dxy = delta / (dist + 1e-6) * step
        dz = jnp.clip(table_z - cfg.press - commanded[2], -cfg.descend_step, cfg.descend_step)
        target = commanded + jnp.concatenate([dxy, dz[None]])
        dq = ik.ik_step(
            env.mjx_model, dt_kin, (ik.SiteTarget(env.sponge_site, pos=target, axis=down),), dofs,
            posture=posture, posture_gain=0.05, damping=0.03, max_step=0.15,
        )  # fmt: skip
        upper = es["upper"].at[solve_idx].add(dq)
        upper = jnp.clip(upper, env.upper_low, env.upper_high)
        upper = upper.at[0:2].set(jnp.asarray(c.locked_torso))
        upper = upper.at[4:10].set(jnp.asarray(c.start_left_arm))
        action = _action(env, jnp.zeros(3), upper, jnp.asarray(False), jnp.asarray(True))
        return action, {"upper": upper}

    return Expert(init, act)


# --- put_box_on_shelf --------------------------------------------------------------------------------
NAV_BOX, SQUAT, APPROACH, CLOSE, LIFT, NAV_SHELF, PLACE, RELEASE, RETREAT = range(9)
PHASES = ("nav_box", "squat", "approach", "close", "lift", "nav_shelf", "place", "release", "retreat")

# Left-arm joint angles → the mirrored right-arm ones (the arms are mirror images about the robot's x-z plane).
_MIRROR_ARM = np.array([-1, 1, 1, -1, -1, -1], np.float32)


@dataclasses.dataclass(frozen=True)
class BoxExpertConfig:
    """Waypoints, gains and timing of the box expert (robot frame = base_link, x ahead, y left; heights
    above the floor; a step is one 10 Hz policy step)."""

    # --- where the box and the hands go
    pick_distance: float = 0.55  # m, box centre ahead of base_link when grasping
    # How the base faces the box when grasping: "box_axis" = along the box's own x axis (square to its side
    # faces), "line_of_sight" = along the line from the robot to the box, the box lying as it lies (the
    # grippers then squeeze side faces turned by the box's yaw relative to that line; lift_box_expert).
    pick_facing: Literal["box_axis", "line_of_sight"] = "box_axis"
    place_distance: float = 0.66  # m, box centre ahead of base_link when placing
    place_depth: float = 0.19  # m, box centre behind the bookcase's front edge once placed
    carry_centre: tuple[float, float] = (0.5, 0.95)  # m, box centre (x, z) while carrying
    grip_outside: float = 0.02  # m, gripping points this far outside the box's side faces before squeezing
    grip_squeeze: float = 0.015  # m, then this much further in (the fingertips press the box)
    pregrasp_offset: tuple[float, float] = (0.08, 0.06)  # m, extra (outward, up) offset before the approach
    lift_clearance: float = 0.05  # m, box bottom above the target board before sliding in
    preplace_standoff: float = 0.1  # m, box centre this much short of place_distance before sliding in
    release_height: float = 0.012  # m, box bottom above the board when released
    release_aside: tuple[float, float] = (0.07, 0.03)  # m, (outward, up) move of each hand on letting go
    retreat_draw_back: float = 0.25  # m, the hands draw back toward the body this far while retreating
    # --- postures: torso joints 1-3 per phase group (rad); the IK starts from them and also solves 3 and 4
    torso_stand: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torso_squat: tuple[float, float, float] = (1.74, -2.7, -1.7)
    torso_carry: tuple[float, float, float] = (0.6, -1.0, -0.4)
    torso_place: tuple[tuple[float, float, float], ...] = ((1.0, -1.6, -1.3), (0.3, -0.5, -0.55))  # per level
    # Arm posture with the grippers pointing inward (rad, left arm; the right one is mirrored).
    arm_ready: tuple[float, ...] = (0.6, 2.6, -2.3, -1.58, 1.3, 0.9)
    # --- timing
    phase_steps: tuple[int, ...] = (0, 25, 10, 4, 25, 0, 20, 6, 20)  # steps per phase (0 = until arrived)
    blend_steps: float = 20.0  # steps over which a phase without a fixed duration blends to its targets
    retreat_wait: int = 8  # steps of the retreat before the hands draw back and the base backs off
    # --- rates (per step) and the base
    torso_rate: float = 0.12  # rad per step for the scheduled torso joints 1-2
    arm_ready_rate: float = 0.12  # rad per step of the arms toward the ready posture while driving to the box
    retreat_hand_rate: float = 0.02  # m per step of the gripping points while retreating
    retreat_speed: float = 0.15  # m/s the base backs off at
    nav_gain: float = 1.2  # 1/s, base velocity per unit of pose error
    nav_tolerance: tuple[float, float] = (0.02, 0.03)  # m, rad: arrived within these
    nav_stop_fraction: float = 0.5  # an axis within this fraction of nav_tolerance is commanded zero
    nav_deadband_margin: float = 1.2  # other commands at least this multiple of R1Interface's deadband
    nav_settled_speed: float = 0.03  # m/s and rad/s of measured base velocity below which it has stopped
    nav_min_steps: int = 20  # steps a navigation phase drives before arriving counts
    nav_timeout: int = 120  # steps before a navigation phase gives up waiting
    # --- whole-body IK (ik.ik_step)
    ik_posture_gain: float = 0.1
    ik_damping: float = 0.05
    ik_max_step: float = 0.12  # rad per step and joint


@struct.dataclass
class BoxExpertState:
    """The box expert's state (a pytree; robot frame = base_link yawed with the base, positions in m)."""

    phase: jax.Array  # () int32, index into PHASES
    t: jax.Array  # () int32, steps since the phase began
    upper: jax.Array  # (16,) joint targets (rad), integrated on the kinematic model
    hands_start: jax.Array  # (2, 3) gripping points (left, right) where the phase began
    hands_cmd: jax.Array  # (2, 3) gripping points commanded last step
    torso_start: jax.Array  # (3,) torso joints 1-3 targets where the phase began (rad)
    grasp_offset: jax.Array  # (2, 3) gripping points relative to the box centre at the grasp
    grasp_rot: jax.Array  # (2, 3, 3) gripper orientations at the grasp


def _min_jerk(tau: jax.Array) -> jax.Array:
    tau = jnp.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _aligned(r: jax.Array, axis: jax.Array) -> jax.Array:
    """The rotation closest to ``r`` whose z-axis is ``axis`` (``r`` turned by the smallest rotation)."""
    z = r[:, 2]
    v = jnp.cross(z, axis)
    c = jnp.dot(z, axis)
    vx = jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    turn = jnp.eye(3) + vx + vx @ vx / (1.0 + jnp.maximum(c, -0.999))
    return turn @ r


def _yaw_rot(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True, eq=False)
class _Box:
    """What the box expert derives once from its environment and config."""

    env: box_task.PutBoxOnShelf  # or its subclass lift_box
    cfg: BoxExpertConfig
    solve_idx: np.ndarray  # joints the IK solves: torso 3-4 and both arms, in UPPER_JOINTS order
    dofs: np.ndarray  # their DoF addresses
    left_ready: np.ndarray  # (6,) rad
    right_ready: np.ndarray  # (6,) rad
    phase_steps: jax.Array  # (9,) int32
    levels: jax.Array  # (levels,) board tops (m)
    torso_place: jax.Array  # (levels, 3) rad

    @classmethod
    def build(cls, env: box_task.PutBoxOnShelf, cfg: BoxExpertConfig) -> _Box:
        solve_idx = np.array([2, 3, *range(4, 16)])
        left_ready = np.asarray(cfg.arm_ready, np.float32)
        return cls(
            env, cfg, solve_idx, env.upper_dadr[solve_idx], left_ready, left_ready * _MIRROR_ARM,
            jnp.asarray(cfg.phase_steps, jnp.int32), jnp.asarray(box_task.SHELF_LEVELS, jnp.float32),
            jnp.asarray(cfg.torso_place, jnp.float32),
        )  # fmt: skip


# --- frames and waypoints ------------------------------------------------------------------------------
def _base_pose(b: _Box, state: State) -> tuple[jax.Array, jax.Array]:
    """The base joints (x, y, yaw) and base_link's world position."""
    return state.data.qpos[b.env.base_qadr], state.data.site_xpos[b.env.site["base_link"]]


def _to_robot(b: _Box, state: State, p_world: jax.Array) -> jax.Array:
    q, origin = _base_pose(b, state)
    return (p_world - origin) @ _yaw_rot(q[2])


def _to_world(b: _Box, state: State, p_robot: jax.Array) -> jax.Array:
    q, origin = _base_pose(b, state)
    return origin + p_robot @ _yaw_rot(q[2]).T


def _box_grip_points(b: _Box, state: State, centre_robot: jax.Array, outside: float) -> jax.Array:
    """Gripping points (2, 3), robot frame, ``outside`` the box's side faces around a box centre (robot
    frame)."""
    half = state.info["task"]["box_half"]
    _, rot = b.env.box_pose(state.data)
    q, _ = _base_pose(b, state)
    y_box = (rot.T @ _yaw_rot(q[2]))[1]  # the box's y axis in the robot frame
    y_box = y_box.at[2].set(0.0)
    y_box = y_box / (jnp.linalg.norm(y_box) + 1e-9)
    y_box = y_box * jnp.sign(y_box[1] + 1e-9)  # pointing to the robot's left
    w = half[1] + outside
    return jnp.stack([centre_robot + w * y_box, centre_robot - w * y_box])


def _pick_pose(b: _Box, state: State) -> jax.Array:
    """The base pose (x, y, yaw) to grasp from: ``pick_distance`` behind the box, facing it
    (``BoxExpertConfig.pick_facing``)."""
    p, rot = b.env.box_pose(state.data)
    if b.cfg.pick_facing == "line_of_sight":
        q, _ = _base_pose(b, state)
        yaw = jnp.arctan2(p[1] - q[1], p[0] - q[0])
    else:
        yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
    d = b.cfg.pick_distance
    return jnp.array([p[0] - d * jnp.cos(yaw), p[1] - d * jnp.sin(yaw), yaw])


def _place_target(b: _Box, state: State) -> jax.Array:
    """World position of the box centre on the target board."""
    task = state.info["task"]
    z = b.levels[task["level"]] + task["box_half"][2] + b.cfg.release_height
    return box_task.shelf_to_world(task["shelf"], jnp.array([b.cfg.place_depth, 0.0, z]))


def _place_pose(b: _Box, state: State) -> jax.Array:
    """The base pose (x, y, yaw) to place from: ``place_distance`` in front of the target, facing the shelf."""
    shelf = state.info["task"]["shelf"]
    t = _place_target(b, state)
    d = b.cfg.place_distance
    return jnp.array([t[0] - d * jnp.cos(shelf[2]), t[1] - d * jnp.sin(shelf[2]), shelf[2]])


def _nav_command(b: _Box, state: State, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Base-frame velocity toward a world pose (x, y, yaw); and whether the base has arrived and stopped."""
    cfg = b.cfg
    q, _ = _base_pose(b, state)
    err_w = target[:2] - q[:2]
    c, s = jnp.cos(q[2]), jnp.sin(q[2])
    err = jnp.array([c * err_w[0] + s * err_w[1], -s * err_w[0] + c * err_w[1]])
    yaw_err = jnp.arctan2(jnp.sin(target[2] - q[2]), jnp.cos(target[2] - q[2]))
    lim = jnp.asarray(layout.BASE_CMD_LIMIT)
    full = jnp.concatenate([err, yaw_err[None]])
    v = jnp.clip(cfg.nav_gain * full, -lim, lim)
    # Commands below R1Interface's deadband are dropped, so finish the approach at just above it.
    floor = cfg.nav_deadband_margin * jnp.asarray(layout.BASE_CMD_DEADBAND)
    tol = jnp.array([cfg.nav_stop_fraction] * 3) * jnp.array(
        [*[cfg.nav_tolerance[0]] * 2, cfg.nav_tolerance[1]]
    )
    v = jnp.where(jnp.abs(full) > tol, jnp.sign(v) * jnp.maximum(jnp.abs(v), floor), 0.0)
    speed = jnp.abs(state.obs["odom/base_velocity"])
    arrived = (jnp.linalg.norm(err) < cfg.nav_tolerance[0]) & (jnp.abs(yaw_err) < cfg.nav_tolerance[1])
    return v, arrived & jnp.all(speed < cfg.nav_settled_speed)


# --- the phases ------------------------------------------------------------------------------------------
class _Step(NamedTuple):
    """What the phases read in one step (robot frame)."""

    b: _Box
    state: State
    es: BoxExpertState
    now_hands: jax.Array  # (2, 3) gripping points of the commanded joint targets
    box_centre: jax.Array  # (3,)
    v_nav: jax.Array  # (3,) base velocity toward the navigation target of the phase (box or shelf)


def _no_base(s: _Step) -> jax.Array:
    return jnp.zeros(3)


def _nav_box_hands(s: _Step) -> jax.Array:
    return s.now_hands  # the arms move to the ready posture in joint space


def _squat_hands(s: _Step) -> jax.Array:
    """Beside the box, outward and above the grasp."""
    cfg = s.b.cfg
    centre = s.box_centre + jnp.array([0.0, 0.0, cfg.pregrasp_offset[1]])
    return _box_grip_points(s.b, s.state, centre, cfg.grip_outside + cfg.pregrasp_offset[0])


def _grasp_hands(s: _Step) -> jax.Array:
    """Pressed into the box's side faces (approach, close)."""
    cfg = s.b.cfg
    return _box_grip_points(s.b, s.state, s.box_centre, cfg.grip_outside - cfg.grip_squeeze)


def _lift_hands(s: _Step) -> jax.Array:
    """The box at the carry pose, held as gripped."""
    cfg = s.b.cfg
    return jnp.array([cfg.carry_centre[0], 0.0, cfg.carry_centre[1]]) + s.es.grasp_offset


def _nav_shelf_hands(s: _Step) -> jax.Array:
    """The box in front of the target board, its bottom ``lift_clearance`` above it."""
    cfg, task = s.b.cfg, s.state.info["task"]
    z = s.b.levels[task["level"]] + task["box_half"][2] + cfg.lift_clearance
    return jnp.array([cfg.place_distance - cfg.preplace_standoff, 0.0, z]) + s.es.grasp_offset


def _place_hands(s: _Step) -> jax.Array:
    """The box slid onto the target board."""
    return _to_robot(s.b, s.state, _place_target(s.b, s.state)) + s.es.grasp_offset


def _release_hands(s: _Step) -> jax.Array:
    return s.es.hands_start  # hold while the grippers open


def _retreat_hands(s: _Step) -> jax.Array:
    """Let go sideways and up, then draw the hands back toward the body while the base backs off."""
    cfg = s.b.cfg
    out, up = cfg.release_aside
    aside = s.es.hands_start + jnp.array([[0.0, out, up], [0.0, -out, up]])
    return jnp.where(s.es.t < cfg.retreat_wait, aside, aside + jnp.array([-cfg.retreat_draw_back, 0.0, 0.0]))


def _nav_base(s: _Step) -> jax.Array:
    return s.v_nav


def _retreat_base(s: _Step) -> jax.Array:
    cfg = s.b.cfg
    return jnp.where(s.es.t > cfg.retreat_wait, jnp.array([-cfg.retreat_speed, 0.0, 0.0]), 0.0)


class _Phase(NamedTuple):
    torso: str  # the BoxExpertConfig posture torso joints 1-3 blend to ("torso_place": per level)
    hands: Callable[[_Step], jax.Array]  # where the gripping points go, (2, 3) robot frame
    base: Callable[[_Step], jax.Array]  # base velocity command (3,)
    closed: bool  # grippers closed
    holding: bool  # the hands keep the orientation they gripped with (else they point inward)


# In PHASES order. The IK moves torso joints 3-4 and both arms toward the hands; torso joints 1-2 follow the
# posture. Before the grasp only the grippers' pointing matters (inward, toward the box); from the grasp on
# the hands keep their grasp orientation in the robot frame, so the welded box stays level.
_PHASES = (
    _Phase("torso_stand", _nav_box_hands, _nav_base, closed=False, holding=False),
    _Phase("torso_squat", _squat_hands, _no_base, closed=False, holding=False),
    _Phase("torso_squat", _grasp_hands, _no_base, closed=False, holding=False),
    _Phase("torso_squat", _grasp_hands, _no_base, closed=True, holding=False),
    _Phase("torso_carry", _lift_hands, _no_base, closed=True, holding=True),
    _Phase("torso_place", _nav_shelf_hands, _nav_base, closed=True, holding=True),
    _Phase("torso_place", _place_hands, _no_base, closed=True, holding=True),
    _Phase("torso_place", _release_hands, _no_base, closed=False, holding=True),
    _Phase("torso_place", _retreat_hands, _retreat_base, closed=False, holding=True),
)


def _torso_goal(b: _Box, phase: jax.Array, level: jax.Array) -> jax.Array:
    """The torso joints 1-3 posture of the phase."""
    postures = {
        name: jnp.asarray(getattr(b.cfg, name)) for name in ("torso_stand", "torso_squat", "torso_carry")
    }
    postures["torso_place"] = b.torso_place[level]
    return jnp.stack([postures[p.torso] for p in _PHASES])[phase]


def _box_init(b: _Box, state: State) -> BoxExpertState:
    env = b.env
    hands = jax.vmap(lambda p: _to_robot(b, state, p))(state.data.site_xpos[env.grip_sites])
    return BoxExpertState(
        phase=jnp.zeros((), jnp.int32),
        t=jnp.zeros((), jnp.int32),
        upper=state.data.qpos[env.upper_qadr],
        hands_start=hands,
        hands_cmd=hands,
        torso_start=state.data.qpos[env.upper_qadr[:3]],
        grasp_offset=jnp.zeros((2, 3)),
        grasp_rot=jnp.tile(jnp.eye(3), (2, 1, 1)),
    )


def _box_act(b: _Box, state: State, es: BoxExpertState, key: jax.Array) -> tuple[jax.Array, BoxExpertState]:
    env, cfg = b.env, b.cfg
    grip_sites = env.grip_sites
    phase, t = es.phase, es.t
    steps = b.phase_steps[phase]
    # Every target blends from where the phase began (min-jerk); phases without a fixed duration over
    # blend_steps.
    blend = jnp.where(
        steps > 0, _min_jerk((t + 1) / jnp.maximum(steps, 1)), _min_jerk((t + 1) / cfg.blend_steps)
    )

    # Torso joints 1-2 follow the phase's posture; the rest comes from the IK on the commanded model.
    torso_ref = es.torso_start + blend * (_torso_goal(b, phase, state.info["task"]["level"]) - es.torso_start)
    upper = es.upper
    upper = upper.at[0:2].set(
        upper[0:2] + jnp.clip(torso_ref[0:2] - upper[0:2], -cfg.torso_rate, cfg.torso_rate)
    )
    kin = _target_kinematics(env, state, upper)
    now_hands = jax.vmap(lambda p: _to_robot(b, state, p))(kin.site_xpos[grip_sites])
    box_centre = _to_robot(b, state, env.box_pose(state.data)[0])
    nav_target = jnp.where(phase == NAV_BOX, _pick_pose(b, state), _place_pose(b, state))
    v_nav, arrived = _nav_command(b, state, nav_target)
    s = _Step(b, state, es, now_hands, box_centre, v_nav)

    # Gripping points: blended toward the phase's goal; rate-limited while retreating; following the arms'
    # joint-space motion while driving to the box.
    goal_hands = jnp.stack([p.hands(s) for p in _PHASES])[phase]
    hands = es.hands_start + blend * (goal_hands - es.hands_start)
    hands = jnp.where(
        phase == RETREAT,
        es.hands_cmd + jnp.clip(goal_hands - es.hands_cmd, -cfg.retreat_hand_rate, cfg.retreat_hand_rate),
        hands,
    )
    hands = jnp.where(phase == NAV_BOX, now_hands, hands)
    base = jnp.stack([p.base(s) for p in _PHASES])[phase]

    # Joint targets: arms to the ready posture (joint space) while driving to the box, IK otherwise.
    ready = jnp.concatenate([upper[0:4], jnp.asarray(b.left_ready), jnp.asarray(b.right_ready)])
    upper_ready = upper + jnp.clip(ready - upper, -cfg.arm_ready_rate, cfg.arm_ready_rate)
    q, _ = _base_pose(b, state)
    y_in = _yaw_rot(q[2]) @ jnp.array([0.0, 1.0, 0.0])  # the robot's left, world frame
    r_now = kin.site_xmat[grip_sites].reshape(2, 3, 3)
    point_in = jnp.stack([_aligned(r_now[0], -y_in), _aligned(r_now[1], y_in)])
    holding = jax.vmap(lambda r: _yaw_rot(q[2]) @ r)(es.grasp_rot)
    rot = jnp.where(jnp.asarray([p.holding for p in _PHASES])[phase], holding, point_in)
    targets = (
        ik.SiteTarget(int(grip_sites[0]), pos=_to_world(b, state, hands[0]), rot=rot[0]),
        ik.SiteTarget(int(grip_sites[1]), pos=_to_world(b, state, hands[1]), rot=rot[1]),
    )
    posture = jnp.concatenate(
        [jnp.array([torso_ref[2], 0.0]), jnp.asarray(b.left_ready), jnp.asarray(b.right_ready)]
    )
    dq = ik.ik_step(
        env.mjx_model, kin, targets, b.dofs,
        posture=posture, posture_gain=cfg.ik_posture_gain, damping=cfg.ik_damping, max_step=cfg.ik_max_step,
    )  # fmt: skip
    upper = jnp.where(phase == NAV_BOX, upper_ready, upper.at[b.solve_idx].add(dq))
    upper = jnp.clip(upper, env.upper_low, env.upper_high)
    close = jnp.asarray([p.closed for p in _PHASES])[phase]
    action = _action(env, base, upper, close, close)
    return action, _box_advance(b, es, s, hands, upper, arrived, q, r_now)


def _box_advance(
    b: _Box,
    es: BoxExpertState,
    s: _Step,
    hands: jax.Array,
    upper: jax.Array,
    arrived: jax.Array,
    q: jax.Array,
    r_now: jax.Array,
) -> BoxExpertState:
    """The next expert state: a timed phase ends after its steps, a navigation phase once arrived (or timed
    out); the grasp (leaving ``close``) records the hands' offset from the box and their orientation."""
    cfg = b.cfg
    phase, t = es.phase, es.t
    steps = b.phase_steps[phase]
    navigating = (phase == NAV_BOX) | (phase == NAV_SHELF)
    timed_out = (steps > 0) & (t + 1 >= steps)
    nav_done = navigating & ((arrived & (t > cfg.nav_min_steps)) | (t >= cfg.nav_timeout))
    advance = (timed_out | nav_done) & (phase < RETREAT)
    grasping = advance & (phase == CLOSE)
    robot_rot = jax.vmap(lambda r: _yaw_rot(q[2]).T @ r)(r_now)
    return BoxExpertState(
        phase=phase + advance.astype(jnp.int32),
        t=jnp.where(advance, 0, t + 1),
        upper=upper,
        hands_start=jnp.where(advance, hands, es.hands_start),
        hands_cmd=hands,
        torso_start=jnp.where(advance, jnp.concatenate([upper[0:2], upper[2:3]]), es.torso_start),
        grasp_offset=jnp.where(grasping, hands - s.box_centre, es.grasp_offset),
        grasp_rot=jnp.where(grasping, robot_rot, es.grasp_rot),
    )


def put_box_on_shelf_expert(env: box_task.PutBoxOnShelf, cfg: BoxExpertConfig = BoxExpertConfig()) -> Expert:
    """Drive to the box, squat and squeeze it between the grippers, stand, drive to the bookcase, slide the
    box onto the target level, let go and back off.

    A phase machine (``PHASES``, one ``_Phase`` row each) in a :class:`BoxExpertState`; every phase sets a
    base command (a P-controller to a base pose), a torso posture for joints 1-2 and Cartesian targets for
    both gripping points (min-jerk between waypoints, robot frame), which whole-body IK over torso joints
    3-4 and both arms turns into joint targets on the kinematic model. Uses privileged state (box,
    bookcase), as experts may. ``lift_box`` runs it too; its episode ends once the box is up.
    """
    b = _Box.build(env, cfg)
    return Expert(functools.partial(_box_init, b), functools.partial(_box_act, b))


def lift_box_expert(env: box_task.PutBoxOnShelf) -> Expert:
    """The box expert approaching along the line of sight (``pick_facing="line_of_sight"``). Facing the
    box's own axis needs its yaw, which the policy's 512-point cloud does not show: a PointNet trained on
    the clouds to predict that expert's turn rate reached R² 0.1 (docs/visuomotor.md "Run 5"), while where
    the box lies it sees well."""
    return put_box_on_shelf_expert(env, BoxExpertConfig(pick_facing="line_of_sight"))
