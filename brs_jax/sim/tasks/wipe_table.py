"""``wipe_table``: the paper's simulated ablation task (its appendix "Simulation Ablation Details").

The R1 stands at a table holding a sponge in its right gripper. The base and torso joints 1–2 are locked
(commands to them are replaced by the locked values, and joint equality constraints hold them); the hand must wipe to a goal on the table
while keeping the sponge on the surface. The goals lie beyond what the arm reaches with a fixed torso, so
the hip (torso joint 3) and waist (joint 4) have to move with the arm. Observation: the goal position
(base-COM frame) and proprioception; no point cloud.

Success: the sponge's contact patch is within ``goal_tolerance`` of the goal (in the table plane) while
touching the table, and it touched the table in at least ``contact_ratio`` of the steps since it first did.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from typing import Any

import jax
import jax.numpy as jnp
from mujoco import mjx

from brs_jax import layout
from brs_jax.mjx_env import State
from brs_jax.sim import controllers, r1, scene
from brs_jax.sim.env_base import R1Env, SafetyConfig

# A round sponge: one contact point whose normal passes through its centre, so pressing does not twist the
# compliant wrist (a flat box tips onto one corner under the paper's wrist gains).
SPONGE_RADIUS = 0.03  # m
SPONGE_CENTER_Z = 0.075  # along right link6 z, held between the fingers (gripping point at 0.06)


@dataclasses.dataclass(frozen=True)
class WipeTableConfig:
    physics: scene.PhysicsConfig = dataclasses.field(default_factory=scene.PhysicsConfig)
    robot: r1.RobotConfig = dataclasses.field(default_factory=r1.RobotConfig)
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    episode_steps: int = 50  # 5 s at 10 Hz
    table_height: float = 0.72  # top surface above the floor (m)
    table_x: tuple[float, float] = (0.42, 1.15)  # extent in the base_link frame (m)
    table_y: tuple[float, float] = (-0.85, 0.55)
    locked_torso: tuple[float, float] = (0.5, -0.8)  # torso joints 1-2 (rad), a slight crouch
    # Nominal start: torso joints 3-4, left arm, right arm (rad); the sponge hovers above the table.
    start_torso: tuple[float, float] = (-0.3, 0.0)
    start_left_arm: tuple[float, ...] = layout.NEUTRAL_LEFT_ARM
    start_right_arm: tuple[float, ...] = (-0.70, 2.57, -1.89, -0.50, -1.05, 0.92)
    start_noise_torso: tuple[float, float] = (0.08, 0.2)  # uniform ± on joints 3, 4
    start_noise_arm: float = 0.06  # uniform ± on right arm joints
    goal_x: tuple[float, float] = (0.55, 0.95)  # goal region in the base_link frame (m)
    goal_y: tuple[float, float] = (-0.65, 0.15)
    min_goal_distance: float = 0.2  # from the sponge's start, in the table plane
    goal_tolerance: float = 0.04
    contact_ratio: float = 0.9
    contact_tolerance: float = 0.002  # the sponge's lowest point within this of the table top = touching (m)


def sponge_attachment() -> list[ET.Element]:
    """The sponge (collision sphere) and its contact-patch site, in the right link6 frame."""
    z_bottom = SPONGE_CENTER_Z + SPONGE_RADIUS
    return [
        ET.Element(
            "geom",
            {
                "name": "sponge",
                "type": "sphere",
                "pos": f"0 0 {SPONGE_CENTER_Z}",
                "size": str(SPONGE_RADIUS),
                "rgba": "0.95 0.8 0.15 1",
                "contype": str(r1.BIT_ROBOT),
                "conaffinity": str(r1.BIT_FURNITURE),
                "mass": "0",
                "friction": "0.4 0.005 0.0001",
                "solref": "-800 -40",
            },
        ),
        ET.Element(
            "site", {"name": "sponge_patch", "pos": f"0 0 {z_bottom}", "size": "0.01", "rgba": "1 0 0 0"}
        ),
    ]


class WipeTable(R1Env):
    name = "wipe_table"
    config_class = WipeTableConfig
    # Video camera: (distance, azimuth relative to the robot's heading, elevation), look-at offset (robot frame).
    render_camera = ((2.4, -135.0, -32.0), (0.55, -0.15, 0.75))

    config: WipeTableConfig

    def __init__(self, config: WipeTableConfig | None = None) -> None:
        super().__init__(config or WipeTableConfig())
        m = self.mj_model
        self.sponge_geom = m.geom("sponge").id
        self.table_geom = m.geom("table_top").id
        self.sponge_site = m.site("sponge_patch").id
        self.goal_mocap = int(m.body("goal_marker").mocapid[0])
        self.table_top_z = self.config.table_height  # world z of the surface

    # --- scene ------------------------------------------------------------------------------------------
    def _task_spec(self) -> layout.TaskSpec:
        c = self.config
        off = r1.base_com_offset()
        z = c.table_height + r1.ground_z() - off[2]  # table surface in the base-COM frame
        return layout.TaskSpec(
            pcd_x_range=(0.0, 1.5),
            pcd_y_range=(-1.0, 1.0),
            pcd_z_range=(-0.5, 1.6),
            horizon_steps=c.episode_steps,
            goal_low=(c.goal_x[0] - off[0] - 0.05, c.goal_y[0] - off[1] - 0.05, z - 0.05),
            goal_high=(c.goal_x[1] - off[0] + 0.05, c.goal_y[1] - off[1] + 0.05, z + 0.05),
        )

    def _task_scene(self) -> scene.Scene:
        c = self.config
        x0, x1 = c.table_x
        y0, y1 = c.table_y
        thick = 0.04
        top = ET.Element(
            "body", {"name": "table", "pos": f"{(x0 + x1) / 2} {(y0 + y1) / 2} {c.table_height - thick / 2}"}
        )
        ET.SubElement(
            top,
            "geom",
            {"name": "table_top", "type": "box", "size": f"{(x1 - x0) / 2} {(y1 - y0) / 2} {thick / 2}",
             "rgba": "0.55 0.38 0.24 1", "contype": str(r1.BIT_FURNITURE), "conaffinity": "0",
             "friction": "0.4 0.005 0.0001"},
        )  # fmt: skip
        leg_h = (c.table_height - thick) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                ET.SubElement(
                    top,
                    "geom",
                    {"type": "box", "size": f"0.025 0.025 {leg_h}", "contype": "0", "conaffinity": "0",
                     "pos": f"{sx * ((x1 - x0) / 2 - 0.05)} {sy * ((y1 - y0) / 2 - 0.05)} {-thick / 2 - leg_h}",
                     "rgba": "0.45 0.3 0.2 1"},
                )  # fmt: skip
        marker = ET.Element(
            "body", {"name": "goal_marker", "mocap": "true", "pos": f"0.7 -0.2 {c.table_height}"}
        )
        ET.SubElement(
            marker,
            "geom",
            {"type": "cylinder", "size": f"{c.goal_tolerance} 0.001", "rgba": "0.1 0.85 0.2 1",
             "contype": "0", "conaffinity": "0", "group": "3"},
        )  # fmt: skip
        # The lock itself: joint equality constraints (not limited by the servos' effort, which the arms'
        # reaction torques would saturate), on top of the commands being replaced by the locked values.
        locked = {"base_x": 0.0, "base_y": 0.0, "base_yaw": 0.0}
        locked.update(zip(("torso_joint1", "torso_joint2"), c.locked_torso))
        equality = [
            ET.Element(
                "joint",
                {"name": f"lock_{j}", "joint1": j, "polycoef": f"{v} 0 0 0 0"},
            )
            for j, v in locked.items()
        ]
        return scene.Scene(
            worldbody=[top, marker],
            equality=equality,
            robot_attachments={"right_arm_link6": sponge_attachment()},
        )

    def _colliding_links(self) -> dict[str, int]:
        arm = [f"right_arm_link{i}" for i in (4, 5, 6)] + [f"left_arm_link{i}" for i in (5, 6)]
        fingers = [f"{s}_gripper_link{i}" for s in ("left", "right") for i in (1, 2)]
        return {link: r1.BIT_FURNITURE for link in arm + fingers}

    # --- episode ----------------------------------------------------------------------------------------
    @property
    def sub_tasks(self) -> tuple[str, ...]:
        return ("touched", "reached")

    def _task_reset(self, rng: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        c = self.config
        k_torso, k_arm, k_goal = jax.random.split(rng, 3)
        q = jnp.asarray(self.q_home())
        torso_noise = jax.random.uniform(k_torso, (2,), minval=-1.0, maxval=1.0) * jnp.asarray(
            c.start_noise_torso
        )
        arm_noise = jax.random.uniform(k_arm, (6,), minval=-1.0, maxval=1.0) * c.start_noise_arm
        upper = jnp.concatenate(
            [
                jnp.asarray(c.locked_torso),
                jnp.asarray(c.start_torso) + torso_noise,
                jnp.asarray(c.start_left_arm),
                jnp.asarray(c.start_right_arm) + arm_noise,
            ]
        )
        upper = jnp.clip(upper, self.upper_low, self.upper_high)
        q = q.at[self.upper_qadr].set(upper)
        q = q.at[self.finger_qadr[:2]].set(r1.FINGER_TRAVEL)  # left gripper open, right one holds the sponge
        start_xy = self._sponge_xy(q)
        goal_xy = self._sample_goal(k_goal, start_xy)
        goal = jnp.concatenate([goal_xy, jnp.array([self.table_top_z])])
        task = {
            "goal": goal.astype(jnp.float32),
            "contact_steps": jnp.zeros((), jnp.int32),
            "touch_steps": jnp.zeros((), jnp.int32),
            "touched": jnp.zeros((), bool),
        }
        return q, task

    def _sponge_xy(self, qpos: jax.Array) -> jax.Array:
        d = mjx.kinematics(self.mjx_model, self._data0.replace(qpos=qpos))
        return d.site_xpos[self.sponge_site, :2]

    def _sample_goal(self, rng: jax.Array, start_xy: jax.Array) -> jax.Array:
        """A uniform goal in the region, at least ``min_goal_distance`` from the start (first of 16 tries
        that is, else the farthest)."""
        c = self.config
        lo = jnp.array([c.goal_x[0], c.goal_y[0]])
        hi = jnp.array([c.goal_x[1], c.goal_y[1]])
        cand = jax.random.uniform(rng, (16, 2), minval=lo, maxval=hi)
        dist = jnp.linalg.norm(cand - start_xy, axis=-1)
        ok = dist >= c.min_goal_distance
        idx = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(dist))
        return cand[idx]

    def restrict_command(self, state: State, command: controllers.Command) -> controllers.Command:
        locked = jnp.asarray(self.config.locked_torso, jnp.float32)
        return controllers.Command(
            jnp.zeros(3, jnp.float32), command.upper.at[0:2].set(locked), command.gripper_stroke
        )

    def _task_init_data(self, data: mjx.Data, task: dict[str, Any]) -> mjx.Data:
        marker = task["goal"] + jnp.array([0.0, 0.0, 0.002])  # just above the surface, to be seen
        return data.replace(mocap_pos=data.mocap_pos.at[self.goal_mocap].set(marker))

    def _task_obs(self, data: mjx.Data, task: dict[str, Any], rng: jax.Array) -> dict[str, jax.Array]:
        return {layout.GOAL: self.to_base_com(data, task["goal"]).astype(jnp.float32)}

    def _allowed_contact(self, geom1: jax.Array, geom2: jax.Array) -> jax.Array:
        s, t = self.sponge_geom, self.table_geom
        return ((geom1 == s) & (geom2 == t)) | ((geom1 == t) & (geom2 == s))

    def sponge_contact(self, data: mjx.Data) -> jax.Array:
        """True when the sponge touches the table top: its lowest point (a sphere's, whatever the wrist's
        orientation) within ``contact_tolerance`` of the surface, above the table. A geometric test, because
        a resting sphere–box contact flickers in and out of MJX's contact list at sub-millimetre gaps."""
        c = self.config
        centre = data.geom_xpos[self.sponge_geom]
        gap = centre[2] - SPONGE_RADIUS - c.table_height
        over = (
            (centre[0] > c.table_x[0])
            & (centre[0] < c.table_x[1])
            & (centre[1] > c.table_y[0])
            & (centre[1] < c.table_y[1])
        )
        return over & (gap < c.contact_tolerance)

    def _task_evaluate(
        self, state: State, data: mjx.Data, task: dict[str, Any], in_contact: jax.Array
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array], dict[str, Any]]:
        c = self.config
        contact = self.sponge_contact(data)
        touched = task["touched"] | contact
        touch_steps = task["touch_steps"] + touched
        contact_steps = task["contact_steps"] + (touched & contact)
        dist = jnp.linalg.norm(data.site_xpos[self.sponge_site, :2] - task["goal"][:2])
        reached = contact & (dist < c.goal_tolerance)
        kept = contact_steps >= c.contact_ratio * touch_steps
        success = reached & kept
        reward = -dist + 0.1 * contact
        task = {**task, "touched": touched, "touch_steps": touch_steps, "contact_steps": contact_steps}
        return reward, success, {"touched": touched, "reached": reached}, task
