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
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import layout
from brs_jax.mjx_env import State
from brs_jax.sim import ik
from brs_jax.sim.env_base import R1Env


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


@dataclasses.dataclass(frozen=True)
class BoxExpertConfig:
    """Waypoints and timing of the box expert (robot frame = base_link; heights above the floor)."""

    pick_distance: float = 0.55  # box centre ahead of base_link when grasping (m)
    place_distance: float = 0.66  # box centre ahead of base_link when placing (m)
    place_depth: float = 0.19  # box centre behind the bookcase front edge (m)
    carry: tuple[float, float] = (0.5, 0.95)  # box centre (x, z) while carrying (m)
    outside: float = 0.02  # gripping points this far outside the side faces before squeezing (m)
    squeeze: float = 0.015  # then this much further in (the fingertips press the box)
    pregrasp: tuple[float, float] = (0.08, 0.06)  # extra (outward, up) offset before the approach (m)
    lift_clearance: float = 0.05  # box bottom above the target board before sliding in (m)
    drop: float = 0.012  # box bottom above the board when released (m)
    # Torso (joints 1, 2, 3) postures the IK starts from; joint 3 and 4 are also solved by the IK.
    torso_squat: tuple[float, float, float] = (1.74, -2.7, -1.7)
    torso_carry: tuple[float, float, float] = (0.6, -1.0, -0.4)
    torso_place: tuple[tuple[float, float, float], ...] = ((1.0, -1.6, -1.3), (0.3, -0.5, -0.55))
    # Arm posture with the grippers pointing inward (left arm; the right one is mirrored).
    arm_ready: tuple[float, ...] = (0.6, 2.6, -2.3, -1.58, 1.3, 0.9)
    durations: tuple[int, ...] = (0, 25, 10, 4, 25, 0, 20, 6, 20)  # steps per phase (0 = until arrived)
    nav_gain: float = 1.2  # 1/s
    nav_tolerance: tuple[float, float] = (0.02, 0.03)  # m, rad
    nav_timeout: int = 120  # steps before a navigation phase gives up waiting
    torso_rate: float = 0.12  # rad per step for the scheduled torso joints 1-2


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


def put_box_on_shelf_expert(env: Any, cfg: BoxExpertConfig = BoxExpertConfig()) -> Expert:
    """Drive to the box, squat and squeeze it between the grippers, stand, drive to the bookcase, slide the
    box onto the target level, let go and back off.

    A phase machine in the expert state; every phase sets a base command (a P-controller to a base pose),
    a torso posture for joints 1-2 and Cartesian targets for both gripping points (min-jerk between
    waypoints, robot frame), which whole-body IK over torso joints 3-4 and both arms turns into joint
    targets on the kinematic model. Uses privileged state (box, bookcase), as experts may.
    """
    from brs_jax.sim.tasks import put_box_on_shelf as task_mod

    solve_idx = np.array([2, 3, *range(4, 16)])  # torso 3-4 and both arms, in UPPER_JOINTS order
    dofs = env.upper_dadr[solve_idx]
    left_ready = np.asarray(cfg.arm_ready, np.float32)
    right_ready = left_ready * np.array([-1, 1, 1, -1, -1, -1], np.float32)
    durations = jnp.asarray(cfg.durations, jnp.int32)
    levels = jnp.asarray(task_mod.SHELF_LEVELS, jnp.float32)
    torso_place = jnp.asarray(cfg.torso_place, jnp.float32)
    grip_sites = env.grip_sites
    base_site = env.site["base_link"]

    def base_pose(state: State) -> tuple[jax.Array, jax.Array]:
        q = state.data.qpos[env.base_qadr]
        return q, state.data.site_xpos[base_site]

    def to_robot(state: State, p_world: jax.Array) -> jax.Array:
        q, origin = base_pose(state)
        return (p_world - origin) @ _yaw_rot(q[2])

    def to_world(state: State, p_robot: jax.Array) -> jax.Array:
        q, origin = base_pose(state)
        return origin + p_robot @ _yaw_rot(q[2]).T

    def box_targets(state: State, centre_robot: jax.Array, outside: jax.Array) -> jax.Array:
        """Gripping points (2, 3), robot frame, at the box's side faces around a box centre (robot frame)."""
        half = state.info["task"]["box_half"]
        _, rot = env.box_pose(state.data)
        q, _ = base_pose(state)
        y_box = (rot.T @ _yaw_rot(q[2]))[1]  # the box's y axis in the robot frame
        y_box = y_box.at[2].set(0.0)
        y_box = y_box / (jnp.linalg.norm(y_box) + 1e-9)
        y_box = y_box * jnp.sign(y_box[1] + 1e-9)  # pointing to the robot's left
        w = half[1] + outside
        return jnp.stack([centre_robot + w * y_box, centre_robot - w * y_box])

    def nav_command(state: State, target: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Base-frame velocity toward a world pose (x, y, yaw); and whether it has arrived."""
        q, _ = base_pose(state)
        err_w = target[:2] - q[:2]
        c, s = jnp.cos(q[2]), jnp.sin(q[2])
        err = jnp.array([c * err_w[0] + s * err_w[1], -s * err_w[0] + c * err_w[1]])
        yaw_err = jnp.arctan2(jnp.sin(target[2] - q[2]), jnp.cos(target[2] - q[2]))
        lim = jnp.asarray(layout.BASE_CMD_LIMIT)
        full = jnp.concatenate([err, yaw_err[None]])
        v = jnp.clip(cfg.nav_gain * full, -lim, lim)
        # Commands below R1Interface's deadband are dropped, so finish the approach at just above it.
        floor = 1.2 * jnp.asarray(layout.BASE_CMD_DEADBAND)
        tol = jnp.array([0.5, 0.5, 0.5]) * jnp.array([*[cfg.nav_tolerance[0]] * 2, cfg.nav_tolerance[1]])
        v = jnp.where(jnp.abs(full) > tol, jnp.sign(v) * jnp.maximum(jnp.abs(v), floor), 0.0)
        speed = jnp.abs(state.obs["odom/base_velocity"])
        arrived = (jnp.linalg.norm(err) < cfg.nav_tolerance[0]) & (jnp.abs(yaw_err) < cfg.nav_tolerance[1])
        return v, arrived & jnp.all(speed < 0.03)

    def pick_pose(state: State) -> jax.Array:
        p, rot = env.box_pose(state.data)
        yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
        return jnp.array(
            [p[0] - cfg.pick_distance * jnp.cos(yaw), p[1] - cfg.pick_distance * jnp.sin(yaw), yaw]
        )

    def place_target(state: State) -> jax.Array:
        """World position of the box centre on the target board."""
        task = state.info["task"]
        z = levels[task["level"]] + task["box_half"][2] + cfg.drop
        return task_mod.shelf_to_world(task["shelf"], jnp.array([cfg.place_depth, 0.0, z]))

    def place_pose(state: State) -> jax.Array:
        shelf = state.info["task"]["shelf"]
        t = place_target(state)
        return jnp.array(
            [
                t[0] - cfg.place_distance * jnp.cos(shelf[2]),
                t[1] - cfg.place_distance * jnp.sin(shelf[2]),
                shelf[2],
            ]
        )

    def init(state: State) -> dict[str, jax.Array]:
        hands = jax.vmap(lambda p: to_robot(state, p))(state.data.site_xpos[grip_sites])
        return {
            "phase": jnp.zeros((), jnp.int32),
            "t": jnp.zeros((), jnp.int32),
            "upper": state.data.qpos[env.upper_qadr],
            "hands_start": hands,
            "hands_cmd": hands,
            "torso_start": state.data.qpos[env.upper_qadr[:3]],
            "grasp_offset": jnp.zeros((2, 3)),
            "grasp_rot": jnp.tile(jnp.eye(3), (2, 1, 1)),
        }

    def act(state: State, es: dict[str, jax.Array], key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        task = state.info["task"]
        phase, t = es["phase"], es["t"]
        half = task["box_half"]
        level = task["level"]
        tau = _min_jerk((t + 1) / jnp.maximum(durations[phase], 1))

        # Torso joints 1-2 follow the phase's posture; the rest comes from the IK on the commanded model.
        torso_goal = jnp.stack([
            jnp.zeros(3), jnp.asarray(cfg.torso_squat), jnp.asarray(cfg.torso_squat), jnp.asarray(cfg.torso_squat),
            jnp.asarray(cfg.torso_carry), torso_place[level], torso_place[level], torso_place[level], torso_place[level],
        ])[phase]  # fmt: skip
        slow_tau = _min_jerk((t + 1) / 20.0)  # phases without a fixed duration blend over 2 s
        blend = jnp.where(durations[phase] > 0, tau, slow_tau)
        torso_ref = es["torso_start"] + blend * (torso_goal - es["torso_start"])
        upper = es["upper"]
        upper = upper.at[0:2].set(
            upper[0:2] + jnp.clip(torso_ref[0:2] - upper[0:2], -cfg.torso_rate, cfg.torso_rate)
        )
        kin = _target_kinematics(env, state, upper)
        now_hands = jax.vmap(lambda p: to_robot(state, p))(kin.site_xpos[grip_sites])

        box_c = to_robot(state, env.box_pose(state.data)[0])
        pre = box_targets(
            state, box_c + jnp.array([0.0, 0.0, cfg.pregrasp[1]]), cfg.outside + cfg.pregrasp[0]
        )
        grasp = box_targets(state, box_c, cfg.outside - cfg.squeeze)
        carry_c = jnp.array([cfg.carry[0], 0.0, cfg.carry[1]])
        place_c = to_robot(state, place_target(state))
        preplace_c = jnp.array([cfg.place_distance - 0.1, 0.0, levels[level] + half[2] + cfg.lift_clearance])
        # Let go sideways and up, then draw the hands back toward the body while the base backs off.
        aside = es["hands_start"] + jnp.array([[0.0, 0.07, 0.03], [0.0, -0.07, 0.03]])
        retreat = jnp.where(t < 8, aside, aside + jnp.array([-0.25, 0.0, 0.0]))
        offset = es["grasp_offset"]
        goal_hands = jnp.stack([
            now_hands,  # nav_box: the arms move to the ready posture in joint space
            pre,  # squat
            grasp,  # approach
            grasp,  # close
            carry_c + offset,  # lift
            preplace_c + offset,  # nav_shelf
            place_c + offset,  # place
            es["hands_start"],  # release: hold
            retreat,  # retreat
        ])[phase]  # fmt: skip
        hands = es["hands_start"] + blend * (goal_hands - es["hands_start"])
        hands = jnp.where(
            phase == RETREAT, es["hands_cmd"] + jnp.clip(goal_hands - es["hands_cmd"], -0.02, 0.02), hands
        )
        hands = jnp.where(phase == NAV_BOX, now_hands, hands)

        # Base command.
        nav_target = jnp.where(phase == NAV_BOX, pick_pose(state), place_pose(state))
        v_nav, arrived = nav_command(state, nav_target)
        navigating = (phase == NAV_BOX) | (phase == NAV_SHELF)
        base = jnp.where(navigating, v_nav, 0.0)
        base = jnp.where(phase == RETREAT, jnp.where(t > 8, jnp.array([-0.15, 0.0, 0.0]), 0.0), base)

        # Joint targets: arms to the ready posture (joint space) while driving to the box, IK otherwise.
        ready = jnp.concatenate([upper[0:4], jnp.asarray(left_ready), jnp.asarray(right_ready)])
        upper_ready = upper + jnp.clip(ready - upper, -0.12, 0.12)
        q, _ = base_pose(state)
        y_in = _yaw_rot(q[2]) @ jnp.array([0.0, 1.0, 0.0])  # the robot's left, world frame
        # Before the grasp only the grippers' pointing matters (inward, toward the box); from the grasp on the
        # hands keep the orientation they gripped with (in the robot frame), so the welded box stays level.
        r_now = kin.site_xmat[grip_sites].reshape(2, 3, 3)
        point_in = jnp.stack([_aligned(r_now[0], -y_in), _aligned(r_now[1], y_in)])
        holding = jax.vmap(lambda r: _yaw_rot(q[2]) @ r)(es["grasp_rot"])
        rot = jnp.where(phase > CLOSE, holding, point_in)
        targets = (
            ik.SiteTarget(int(grip_sites[0]), pos=to_world(state, hands[0]), rot=rot[0]),
            ik.SiteTarget(int(grip_sites[1]), pos=to_world(state, hands[1]), rot=rot[1]),
        )
        posture = jnp.concatenate(
            [jnp.array([torso_ref[2], 0.0]), jnp.asarray(left_ready), jnp.asarray(right_ready)]
        )
        dq = ik.ik_step(
            env.mjx_model, kin, targets, dofs, posture=posture, posture_gain=0.1, damping=0.05, max_step=0.12
        )
        upper = jnp.where(phase == NAV_BOX, upper_ready, upper.at[solve_idx].add(dq))
        upper = jnp.clip(upper, env.upper_low, env.upper_high)
        close = (phase >= CLOSE) & (phase <= PLACE)
        action = _action(env, base, upper, close, close)

        # Phase transitions.
        timed_out = (durations[phase] > 0) & (t + 1 >= durations[phase])
        nav_done = navigating & ((arrived & (t > 20)) | (t >= cfg.nav_timeout))
        advance = (timed_out | nav_done) & (phase < RETREAT)
        new_phase = phase + advance.astype(jnp.int32)
        grasping = advance & (phase == CLOSE)
        grasp_offset = jnp.where(grasping, hands - box_c, es["grasp_offset"])
        robot_rot = jax.vmap(lambda r: _yaw_rot(q[2]).T @ r)(r_now)
        grasp_rot = jnp.where(grasping, robot_rot, es["grasp_rot"])
        es = {
            "phase": new_phase,
            "t": jnp.where(advance, 0, t + 1),
            "upper": upper,
            "hands_start": jnp.where(advance, hands, es["hands_start"]),
            "hands_cmd": hands,
            "torso_start": jnp.where(advance, jnp.concatenate([upper[0:2], upper[2:3]]), es["torso_start"]),
            "grasp_offset": grasp_offset,
            "grasp_rot": grasp_rot,
        }
        return action, es

    return Expert(init, act)
