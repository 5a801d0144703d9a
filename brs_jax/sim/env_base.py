"""The functional R1 environment every task builds on: ``reset(rng) -> State``, ``step(state, action) -> State``.

One :meth:`R1Env.step` is one 10 Hz policy step: the normalised 21-d action is un-normalised with the
task's :class:`NormStats`, becomes a robot command (``controllers.py``), and the 100 Hz controllers run for
``layout.ACTION_REPEAT`` ticks of ``PhysicsConfig.substeps`` MJX steps each. A task subclass provides the
scene, the randomisation, its observation extras (goal or point cloud), and its success and reward; this
class does the physics loop, proprioception and the safety counters.

``State`` is ``brs_jax.mjx_env.State``: ``obs`` is the raw observation dict of ``docs/architecture.md`` §1
(robot units); ``metrics`` holds the episode's sub-task flags (ever achieved), ``success`` and the safety
counters (counts of policy steps with a violation); ``info`` holds the RNG (``rng``), the policy-step counter
(``step``), the controller state, the last robot ``command`` (robot units, what a recorder stores as the
action) and the task state (``task``). Everything here works on one environment; batching is ``vmap`` in
``brs_jax.mjx_env``'s wrappers.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from brs_jax import layout
from brs_jax.mjx_env import MjxEnv, State
from brs_jax.normalize import NormStats
from brs_jax.sim import controllers, r1, scene


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the safety counters."""

    # Total normal force of robot–scene contacts above which a step counts as excessive (N).
    force_limit: float = 150.0
    # A joint within this distance of a range bound counts as a joint-limit hit (rad).
    joint_limit_margin: float = 0.005


SAFETY_METRICS = ("collisions", "joint_limit_hits", "excessive_force")


class R1Env(MjxEnv):
    """Base class of the R1 tasks. Subclasses set ``name`` and implement the ``_task_*`` hooks."""

    name: ClassVar[str] = ""
    config_class: ClassVar[type] = type(None)
    # Default video camera of brs_jax.sim.render: (distance, azimuth relative to the robot's heading,
    # elevation) in m and degrees, and the look-at point's offset from the base (robot frame).
    render_camera: ClassVar[tuple[tuple[float, float, float], tuple[float, float, float]]] = (
        (3.2, -75.0, -22.0),
        (0.8, 0.0, 0.6),
    )

    @classmethod
    def default_config(cls) -> Any:
        """The task's default config (a frozen dataclass)."""
        return cls.config_class()

    def __init__(self, config: Any) -> None:
        self.config = config
        self.physics: scene.PhysicsConfig = config.physics
        self.robot_config: r1.RobotConfig = config.robot
        self.safety: SafetyConfig = config.safety
        self.task_spec: layout.TaskSpec = self._task_spec()
        self.norm_stats = NormStats.reference(self.task_spec, source=f"brs_jax.sim:{self.name}")
        self.mj_model: mujoco.MjModel = scene.build_model(
            self._task_scene(),
            robot=self.robot_config,
            physics=self.physics,
            colliding_links=self._colliding_links(),
            model_name=self.name,
        )
        self.mjx_model = mjx.put_model(self.mj_model)
        self._index_model()
        self._data0 = mjx.make_data(self.mjx_model)

    # --- hooks for tasks --------------------------------------------------------------------------------
    def _task_spec(self) -> layout.TaskSpec:
        raise NotImplementedError

    def _task_scene(self) -> scene.Scene:
        raise NotImplementedError

    def _colliding_links(self) -> dict[str, int]:
        """Robot links that collide, each with the collision classes (``r1.BIT_*``) it collides with."""
        raise NotImplementedError

    def _task_reset(self, rng: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        """Randomised initial ``qpos`` (nq,) and the task's state (a dict pytree, kept in ``info['task']``)."""
        raise NotImplementedError

    def _task_init_data(self, data: mjx.Data, task: dict[str, Any]) -> mjx.Data:
        """Set what the randomisation decides beyond ``qpos`` (e.g. mocap poses). Default: nothing."""
        return data

    def restrict_command(self, state: State, command: controllers.Command) -> controllers.Command:
        """The task's restrictions of a command (e.g. locked joints), public because the real-time simulated R1
        (``brs_jax.hw.sim_backend``) applies them too. Default: unchanged."""
        return command

    def _task_pre_physics(
        self, state: State, data: mjx.Data, command: controllers.Command
    ) -> tuple[mjx.Data, dict[str, Any]]:
        """Switch constraints before the physics of a step (e.g. a grasp weld). Default: nothing."""
        return data, state.info["task"]

    def _task_obs(self, data: mjx.Data, task: dict[str, Any], rng: jax.Array) -> dict[str, jax.Array]:
        raise NotImplementedError

    def _task_evaluate(
        self, state: State, data: mjx.Data, task: dict[str, Any], in_contact: jax.Array
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array], dict[str, Any]]:
        """(reward, success, sub-task flags of this step, new task state)."""
        raise NotImplementedError

    def _allowed_contact(self, geom1: jax.Array, geom2: jax.Array) -> jax.Array:
        """True for robot–scene contacts the task wants (e.g. the sponge on the table). Default: none."""
        return jnp.zeros(geom1.shape, bool)

    def episode_model(self, task: dict[str, Any]) -> mjx.Model:
        """The MJX model of this environment (tasks with per-episode sizes override fields here)."""
        return self.mjx_model

    @property
    def episode_steps(self) -> int:
        """Policy steps after which an episode ends unsuccessfully."""
        return int(self.config.episode_steps)

    @property
    def sub_tasks(self) -> tuple[str, ...]:
        """Names of the task's sub-task flags in ``metrics``, in order."""
        raise NotImplementedError

    # --- model indices ----------------------------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.mj_model

        def qadr(names: tuple[str, ...]) -> np.ndarray:
            return np.array([m.joint(n).qposadr[0] for n in names], np.int32)

        def dadr(names: tuple[str, ...]) -> np.ndarray:
            return np.array([m.joint(n).dofadr[0] for n in names], np.int32)

        self.base_qadr = qadr(r1.BASE_JOINTS)
        self.base_dadr = dadr(r1.BASE_JOINTS)
        self.upper_qadr = qadr(controllers.UPPER_JOINTS)
        self.upper_dadr = dadr(controllers.UPPER_JOINTS)
        self.finger_qadr = qadr((*r1.GRIPPER_JOINTS["left"], *r1.GRIPPER_JOINTS["right"]))
        robot_q = np.concatenate([self.base_qadr, self.upper_qadr, self.finger_qadr])
        if not np.array_equal(robot_q, dadr((*r1.BASE_JOINTS, *controllers.UPPER_JOINTS,
                                             *r1.GRIPPER_JOINTS["left"], *r1.GRIPPER_JOINTS["right"]))):  # fmt: skip
            raise ValueError(f"{self.name}: the robot's joints must come first in the MJCF (qpos == dof adr)")
        order = [m.actuator(i).name for i in range(m.nu)]
        if tuple(order) != r1.ACTUATOR_ORDER:
            raise ValueError(f"{self.name}: actuators {order} are not in r1.ACTUATOR_ORDER")
        self.site = {m.site(i).name: i for i in range(m.nsite)}
        body_root = np.array(m.body_rootid)
        robot_root = m.body("base_link").id
        self.robot_geom = np.array([body_root[m.geom_bodyid[g]] == robot_root for g in range(m.ngeom)])
        self.upper_low = np.array(
            m.jnt_range[[m.joint(n).id for n in controllers.UPPER_JOINTS], 0], np.float32
        )
        self.upper_high = np.array(
            m.jnt_range[[m.joint(n).id for n in controllers.UPPER_JOINTS], 1], np.float32
        )
        rc = self.robot_config
        self.base_kp = np.array(rc.base_kp, np.float32)
        self.base_kv = np.array(rc.base_kv, np.float32)
        self.upper_step = controllers.upper_step(rc.max_joint_velocity)

    # --- API --------------------------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        """A fresh, randomised episode."""
        rng, k_task, k_obs = jax.random.split(rng, 3)
        qpos, task = self._task_reset(k_task)
        data = self._task_init_data(
            self._data0.replace(qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel)), task
        )
        m = self.episode_model(task)
        # Positions, COM and motion subspaces (what observations, Jacobians and experts read); the first
        # step runs the full forward dynamics anyway.
        data = mjx.com_pos(m, mjx.kinematics(m, data))
        cs = controllers.init_controller(qpos[self.base_qadr], qpos[self.upper_qadr], qpos[self.finger_qadr])
        stroke = controllers.stroke_mm(qpos[self.finger_qadr].reshape(2, 2))
        command = controllers.Command(
            jnp.zeros(3, jnp.float32), qpos[self.upper_qadr].astype(jnp.float32), stroke.astype(jnp.float32)
        )
        info = {
            "rng": rng,
            "step": jnp.zeros((), jnp.int32),
            "controller": cs,
            "command": command,
            "task": task,
        }
        zeros = jnp.zeros((), jnp.float32)
        metrics = {
            "success": zeros,
            **{k: zeros for k in self.sub_tasks},
            **{k: zeros for k in SAFETY_METRICS},
        }
        obs = self._observe(data, task, k_obs)
        return State(data, obs, zeros, jnp.zeros((), bool), metrics, info)

    def command(self, state: State, action: jax.Array) -> controllers.Command:
        """The robot command the normalised 21-d ``action`` becomes in ``state``: what :meth:`step` applies
        (and what a recorder of expert data labels a step with)."""
        command = controllers.command_from_action(
            jnp.asarray(action, jnp.float32), self.norm_stats, self.task_spec.gripper_close_stroke
        )
        return self.restrict_command(state, command)

    def step(self, state: State, action: jax.Array) -> State:
        """One 10 Hz policy step with the normalised 21-d ``action`` (grippers > 0 = close)."""
        info = state.info
        rng, k_obs = jax.random.split(info["rng"])
        command = self.command(state, action)
        data, task = self._task_pre_physics(state, state.data, command)
        m = self.episode_model(task)
        data, cs = self._physics(m, data, info["controller"], command)

        in_contact, robot_force = self._robot_contacts(data)
        reward, success, flags, task = self._task_evaluate(state, data, task, in_contact)
        upper_q = data.qpos[self.upper_qadr]
        margin = self.safety.joint_limit_margin
        at_limit = jnp.any((upper_q <= self.upper_low + margin) | (upper_q >= self.upper_high - margin))
        bad_contact = jnp.any(in_contact & ~self._allowed_contact(*self._contact_geoms(data)))
        metrics = dict(state.metrics)
        metrics["collisions"] = metrics["collisions"] + bad_contact
        metrics["joint_limit_hits"] = metrics["joint_limit_hits"] + at_limit
        metrics["excessive_force"] = metrics["excessive_force"] + (robot_force > self.safety.force_limit)
        for k in self.sub_tasks:
            metrics[k] = jnp.maximum(metrics[k], flags[k].astype(jnp.float32))
        metrics["success"] = jnp.maximum(metrics["success"], success.astype(jnp.float32))

        step = info["step"] + 1
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        done = success | (step >= self.episode_steps) | ~finite
        obs = self._observe(data, task, k_obs)
        info = {**info, "rng": rng, "step": step, "controller": cs, "command": command, "task": task}
        return State(data, obs, reward.astype(jnp.float32), done, metrics, info)

    # --- internals --------------------------------------------------------------------------------------
    def _physics(
        self, m: mjx.Model, data: mjx.Data, cs: controllers.ControllerState, command: controllers.Command
    ) -> tuple[mjx.Data, controllers.ControllerState]:
        substeps = self.physics.substeps

        def physics_step(d: mjx.Data, _: None) -> tuple[mjx.Data, None]:
            return mjx.step(m, d), None

        def control_tick(carry: tuple, _: None) -> tuple[tuple, None]:
            d, c = carry
            c, ctrl = controllers.tick(c, command, self.base_kp, self.base_kv, self.upper_step)
            d = d.replace(ctrl=ctrl)
            d, _ = jax.lax.scan(physics_step, d, None, length=substeps)
            return (d, c), None

        (data, cs), _ = jax.lax.scan(control_tick, (data, cs), None, length=layout.ACTION_REPEAT)
        return data, cs

    def _contact_geoms(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        c = data._impl.contact
        return c.geom1, c.geom2

    def _robot_contacts(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """Per contact slot: True for a penetrating robot–scene contact; and their total normal force (N)."""
        c = data._impl.contact
        if c.geom1.shape[0] == 0:
            return jnp.zeros((0,), bool), jnp.zeros((), jnp.float32)
        robot = jnp.asarray(self.robot_geom)
        involves_robot = robot[c.geom1] | robot[c.geom2]
        active = (c.dist < 0) & (c.efc_address >= 0)
        in_contact = involves_robot & active
        # Pyramidal cone, condim 3: four facet forces per contact; their sum is the normal force.
        rows = c.efc_address[:, None] + jnp.arange(4)[None, :]
        efc_force = data._impl.efc_force
        normal = jnp.sum(efc_force[jnp.clip(rows, 0, efc_force.shape[0] - 1)], axis=-1)
        force = jnp.sum(jnp.where(in_contact, normal, 0.0))
        return in_contact, force

    def proprio(self, data: mjx.Data) -> dict[str, jax.Array]:
        """Proprioception in robot units, as the real robot reports it."""
        yaw = data.qpos[self.base_qadr[2]]
        vw = data.qvel[self.base_dadr]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        v = jnp.stack([c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1], vw[2]])
        # The post-processing of real recordings zeroes odometry noise below these (wbvima_spec a.1).
        v = jnp.where(jnp.abs(v) <= jnp.array([1e-2, 1e-2, 5e-3]), 0.0, v)
        q = data.qpos[self.upper_qadr]
        stroke = controllers.stroke_mm(data.qpos[self.finger_qadr].reshape(2, 2))
        return {
            "odom/base_velocity": v.astype(jnp.float32),
            "qpos/torso": q[0:4].astype(jnp.float32),
            "qpos/left_arm": q[4:10].astype(jnp.float32),
            "qpos/left_gripper": stroke[0].astype(jnp.float32),
            "qpos/right_arm": q[10:16].astype(jnp.float32),
            "qpos/right_gripper": stroke[1].astype(jnp.float32),
        }

    def _observe(self, data: mjx.Data, task: dict[str, Any], rng: jax.Array) -> dict[str, jax.Array]:
        return {**self.proprio(data), **self._task_obs(data, task, rng)}

    def base_pose(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """World position and rotation (3, 3) of ``base_link``."""
        return data.site_xpos[self.site["base_link"]], data.site_xmat[self.site["base_link"]].reshape(3, 3)

    def to_base_com(self, data: mjx.Data, xyz_world: jax.Array) -> jax.Array:
        """World points (..., 3) → the base-COM frame of recorded data."""
        p, rot = self.base_pose(data)
        return r1.to_base_com((xyz_world - p) @ rot)

    def q_home(self) -> np.ndarray:
        """``qpos0`` of the compiled model (all joints 0, free objects where the MJCF put them)."""
        return np.array(self.mj_model.qpos0, np.float32)
