"""``put_box_on_shelf``: a household whole-body task with point-cloud observations.

A box lies on the floor between the R1 and a shelving unit (the "bookcase"). The robot drives to the box, squats, grips it
between both hands, stands up, drives to the bookcase and puts the box on the target shelf level (the
low or the middle one), then lets go. Everything the task needs is whole-body: navigation, the torso from
a floor-level squat to shelf height, and both arms together.

Randomised per episode: robot start pose, box pose and size (the instance), bookcase pose, target level,
and three distractors (a crate and a bin on the floor beside the path, a small item on the other level).
Observation: proprioception and the fused head + wrist point cloud (base-COM frame, ``pointcloud.py``).

The grasp is a pair of weld constraints (box ↔ each hand), switched on in MJX data (``eq_active``) when
both grippers are commanded closed with the hands at opposite sides of the box, and off when either opens;
the welds' relative poses are set at that moment. Success: the box rests upright on the target level,
inside the bookcase, released.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from brs_jax import layout
from brs_jax.mjx_env import State
from brs_jax.sim import controllers, r1, scene
from brs_jax.sim.env_base import R1Env, SafetyConfig
from brs_jax.sim.pointcloud import PointCloudConfig, PointCloudSensor

# Bookcase (shelf frame: origin on the floor at the middle of its front edge, x into the bookcase).
SHELF_WIDTH = 1.2
SHELF_DEPTH = 0.38
SHELF_HEIGHT = 1.40
SHELF_BOARD = 0.02  # board thickness
SHELF_LEVELS = (0.45, 0.90)  # tops of the two target boards (m above the floor)
BOX_MASS = 1.0  # kg


@dataclasses.dataclass(frozen=True)
class PutBoxOnShelfConfig:
    physics: scene.PhysicsConfig = dataclasses.field(default_factory=scene.PhysicsConfig)
    robot: r1.RobotConfig = dataclasses.field(default_factory=r1.RobotConfig)
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    pointcloud: PointCloudConfig = dataclasses.field(default_factory=PointCloudConfig)
    episode_steps: int = 300  # 30 s at 10 Hz
    # Randomisation ranges (world frame; the robot starts near the origin facing +x).
    robot_xy: float = 0.25  # uniform ± (m)
    robot_yaw: float = 0.35  # uniform ± (rad)
    box_x: tuple[float, float] = (1.05, 1.3)
    box_y: tuple[float, float] = (-0.25, 0.25)
    box_yaw: float = 0.35
    box_half_depth: tuple[float, float] = (0.09, 0.12)  # along the box x (between robot and bookcase)
    box_half_width: tuple[float, float] = (0.13, 0.16)  # along the box y (between the hands)
    box_half_height: tuple[float, float] = (0.08, 0.10)
    shelf_x: tuple[float, float] = (2.1, 2.3)  # front edge
    shelf_y: tuple[float, float] = (-0.2, 0.2)
    shelf_yaw: float = 0.12
    # Grasp detection: each gripping point within this band outside its side face (m).
    grasp_band: tuple[float, float] = (-0.02, 0.05)
    place_tolerance: float = 0.03  # box bottom within this of the target board's top (m)


def _box(
    name: str, size: tuple[float, ...], pos: tuple[float, ...], rgba: str, contype: int, **extra: str
) -> ET.Element:
    attrs = {"name": name, "type": "box", "size": " ".join(map(str, size)), "pos": " ".join(map(str, pos)),
             "rgba": rgba, "contype": str(contype), "conaffinity": "0", **extra}  # fmt: skip
    return ET.Element("geom", attrs)


class PutBoxOnShelf(R1Env):
    name = "put_box_on_shelf"
    config_class = PutBoxOnShelfConfig
    render_camera = ((3.4, -75.0, -22.0), (0.8, 0.0, 0.6))

    config: PutBoxOnShelfConfig

    def __init__(self, config: PutBoxOnShelfConfig | None = None) -> None:
        super().__init__(config or self.config_class())
        m = self.mj_model
        self.box_body = m.body("box").id
        self.box_geom = m.geom("box").id
        self.box_qadr = int(m.jnt_qposadr[m.body_jntadr[self.box_body]])
        self.box_dadr = int(m.jnt_dofadr[m.body_jntadr[self.box_body]])
        self.shelf_mocap = int(m.body("bookcase").mocapid[0])
        self.distractor_mocap = [int(m.body(f"distractor{i}").mocapid[0]) for i in range(3)]
        self.weld_ids = np.array([m.equality("grasp_left").id, m.equality("grasp_right").id])
        self.hand_bodies = np.array([m.body("left_arm_link6").id, m.body("right_arm_link6").id])
        self.grip_sites = np.array(
            [self.site[r1.GRIPPING_POINTS["left"]], self.site[r1.GRIPPING_POINTS["right"]]]
        )
        self.board_geoms = np.array([m.geom(f"board{i}").id for i in range(len(SHELF_LEVELS))])
        self.sensor = PointCloudSensor(
            m, self.config.pointcloud, self.task_spec.pcd_xyz_min, self.task_spec.pcd_xyz_max
        )

    # --- scene ------------------------------------------------------------------------------------------
    def _task_spec(self) -> layout.TaskSpec:
        return layout.TaskSpec(
            pcd_x_range=(0.0, 2.2), pcd_y_range=(-0.8, 0.8), pcd_z_range=(-0.3, 1.8),
            horizon_steps=self.config.episode_steps,
        )  # fmt: skip

    def _task_scene(self) -> scene.Scene:
        furniture = r1.BIT_FURNITURE
        wood = "0.62 0.45 0.3 1"
        metal = "0.3 0.3 0.33 1"
        shelf = ET.Element("body", {"name": "bookcase", "mocap": "true", "pos": "2.2 0 0"})
        hw, d, t = SHELF_WIDTH / 2, SHELF_DEPTH / 2, SHELF_BOARD / 2
        # An open shelving unit: four corner posts and the boards (seen from every side, by cameras too).
        for i, (x, y) in enumerate(
            ((0.015, hw), (0.015, -hw), (SHELF_DEPTH - 0.015, hw), (SHELF_DEPTH - 0.015, -hw))
        ):
            shelf.append(
                _box(f"post{i}", (0.015, 0.015, SHELF_HEIGHT / 2), (x, y, SHELF_HEIGHT / 2), metal, furniture)
            )
        shelf.append(_box("plinth", (d, hw, 0.03), (d, 0, 0.03), wood, furniture))
        for i, z in enumerate(SHELF_LEVELS):
            shelf.append(_box(f"board{i}", (d, hw, t), (d, 0, z - t), wood, furniture))
        shelf.append(_box("board_top", (d, hw, t), (d, 0, SHELF_HEIGHT - t), wood, furniture))

        box = ET.Element("body", {"name": "box", "pos": "1.2 0 0.09"})
        ET.SubElement(box, "freejoint", {"name": "box"})
        ET.SubElement(
            box, "inertial", {"pos": "0 0 0", "mass": str(BOX_MASS), "diaginertia": "0.01 0.01 0.01"}
        )
        ET.SubElement(
            box,
            "geom",
            {"name": "box", "type": "box", "size": "0.1 0.15 0.09", "rgba": "0.85 0.55 0.2 1", "friction": "0.8 0.005 0.0001",
             "contype": str(r1.BIT_OBJECT), "conaffinity": str(r1.BIT_FLOOR | r1.BIT_FURNITURE)},
        )  # fmt: skip
        crate = ET.Element("body", {"name": "distractor0", "mocap": "true", "pos": "1.2 1.0 0.15"})
        crate.append(_box("crate", (0.2, 0.15, 0.15), (0, 0, 0), "0.35 0.55 0.3 1", furniture))
        bin_ = ET.Element("body", {"name": "distractor1", "mocap": "true", "pos": "1.2 -1.0 0.2"})
        ET.SubElement(
            bin_, "geom",
            {"name": "bin", "type": "capsule", "size": "0.15 0.08", "rgba": "0.2 0.35 0.75 1",
             "contype": str(furniture), "conaffinity": "0"},
        )  # fmt: skip
        item = ET.Element("body", {"name": "distractor2", "mocap": "true", "pos": "2.4 0 0.5"})
        item.append(_box("item", (0.05, 0.05, 0.07), (0, 0, 0), "0.8 0.15 0.2 1", furniture))
        equality = [
            ET.Element(
                "weld",
                {
                    "name": f"grasp_{side}",
                    "body1": "box",
                    "body2": f"{side}_arm_link6",
                    "active": "false",
                    "solref": "0.02 1",
                },
            )
            for side in ("left", "right")
        ]
        return scene.Scene(worldbody=[shelf, box, crate, bin_, item], equality=equality)

    def _colliding_links(self) -> dict[str, int]:
        hand = r1.BIT_FURNITURE | r1.BIT_OBJECT
        out = {"base_link": r1.BIT_FURNITURE | r1.BIT_OBJECT, "torso_link4": r1.BIT_FURNITURE}
        for side in ("left", "right"):
            for i in (4, 5, 6):
                out[f"{side}_arm_link{i}"] = hand
            for i in (1, 2):
                out[f"{side}_gripper_link{i}"] = hand | r1.BIT_FLOOR
        return out

    # --- per-episode model fields -----------------------------------------------------------------------
    def episode_model(self, task: dict[str, Any]) -> mjx.Model:
        m = self.mjx_model
        half = task["box_half"]
        inertia = (
            BOX_MASS
            / 3.0
            * jnp.array(
                [half[1] ** 2 + half[2] ** 2, half[0] ** 2 + half[2] ** 2, half[0] ** 2 + half[1] ** 2]
            )
        )
        return m.tree_replace(
            {
                "geom_size": jnp.asarray(m.geom_size).at[self.box_geom].set(half),
                "geom_rbound": jnp.asarray(m.geom_rbound).at[self.box_geom].set(jnp.linalg.norm(half)),
                "body_inertia": jnp.asarray(m.body_inertia).at[self.box_body].set(inertia),
                "eq_data": jnp.asarray(m.eq_data).at[self.weld_ids].set(task["weld_data"]),
            }
        )

    # --- episode ----------------------------------------------------------------------------------------
    @property
    def sub_tasks(self) -> tuple[str, ...]:
        return ("reached", "grasped", "lifted", "at_shelf", "placed")

    def _task_reset(self, rng: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        c = self.config
        keys = jax.random.split(rng, 12)
        u = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa: E731
        q = jnp.asarray(self.q_home())
        base = jnp.array(
            [
                u(keys[0], -c.robot_xy, c.robot_xy),
                u(keys[1], -c.robot_xy, c.robot_xy),
                u(keys[2], -c.robot_yaw, c.robot_yaw),
            ]
        )
        q = q.at[self.base_qadr].set(base)
        upper = jnp.asarray(
            layout.TORSO_STAND + layout.NEUTRAL_LEFT_ARM + layout.NEUTRAL_RIGHT_ARM, jnp.float32
        )
        q = q.at[self.upper_qadr].set(upper)
        q = q.at[self.finger_qadr].set(r1.FINGER_TRAVEL)  # grippers open

        half = jnp.array(
            [u(keys[3], *c.box_half_depth), u(keys[4], *c.box_half_width), u(keys[5], *c.box_half_height)]
        )
        box_yaw = u(keys[6], -c.box_yaw, c.box_yaw)
        box_pos = jnp.array([u(keys[7], *c.box_x), u(keys[8], *c.box_y), half[2]])
        q = q.at[self.box_qadr : self.box_qadr + 3].set(box_pos)
        q = q.at[self.box_qadr + 3 : self.box_qadr + 7].set(_yaw_quat(box_yaw))

        sk = jax.random.split(keys[9], 6)
        shelf = jnp.array([u(sk[0], *c.shelf_x), u(sk[1], *c.shelf_y), u(sk[2], -c.shelf_yaw, c.shelf_yaw)])
        level = jax.random.bernoulli(sk[3]).astype(jnp.int32)
        dk = jax.random.split(keys[10], 6)
        crate = jnp.array([u(dk[0], 0.5, 1.8), u(dk[1], 0.8, 1.2), 0.15])
        bin_ = jnp.array([u(dk[2], 0.5, 1.8), u(dk[3], -1.2, -0.8), 0.23])
        other = jnp.asarray(SHELF_LEVELS)[1 - level]
        item = shelf_to_world(shelf, jnp.array([u(dk[4], 0.1, 0.25), u(dk[5], -0.35, 0.35), other + 0.07]))
        task = {
            "box_half": half.astype(jnp.float32),
            "shelf": shelf.astype(jnp.float32),
            "level": level,
            "distractors": jnp.stack([crate, bin_, item]).astype(jnp.float32),
            "grasped": jnp.zeros((), bool),
            "weld_data": jnp.asarray(self.mj_model.eq_data[self.weld_ids], jnp.float32),
        }
        return q, task

    def _task_init_data(self, data: mjx.Data, task: dict[str, Any]) -> mjx.Data:
        shelf = task["shelf"]
        mocap_pos = data.mocap_pos.at[self.shelf_mocap].set(jnp.array([shelf[0], shelf[1], 0.0]))
        mocap_quat = data.mocap_quat.at[self.shelf_mocap].set(_yaw_quat(shelf[2]))
        for i, idx in enumerate(self.distractor_mocap):
            mocap_pos = mocap_pos.at[idx].set(task["distractors"][i])
        mocap_quat = mocap_quat.at[self.distractor_mocap[2]].set(_yaw_quat(shelf[2]))
        return data.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat)

    def box_pose(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        return data.xpos[self.box_body], data.xmat[self.box_body].reshape(3, 3)

    def hand_offsets(self, data: mjx.Data, task: dict[str, Any]) -> jax.Array:
        """Gripping points of (left, right) in the box frame, (2, 3)."""
        p, rot = self.box_pose(data)
        return (data.site_xpos[self.grip_sites] - p) @ rot

    def _grasp_possible(self, data: mjx.Data, task: dict[str, Any]) -> jax.Array:
        """Both gripping points just outside opposite side faces (±y of the box), within its other extents."""
        local = self.hand_offsets(data, task)
        half = task["box_half"]
        lo, hi = self.config.grasp_band
        outside = jnp.abs(local[:, 1]) - half[1]
        near = (
            (outside > lo)
            & (outside < hi)
            & (jnp.abs(local[:, 0]) < half[0])
            & (jnp.abs(local[:, 2]) < half[2] + 0.02)
        )
        return jnp.all(near) & (local[0, 1] * local[1, 1] < 0)

    def _task_pre_physics(
        self, state: State, data: mjx.Data, command: controllers.Command
    ) -> tuple[mjx.Data, dict[str, Any]]:
        task = state.info["task"]
        closed = jnp.all(command.gripper_stroke <= layout.GRIPPER_HALF_STROKE)
        grab = closed & ~task["grasped"] & self._grasp_possible(data, task)
        grasped = closed & (task["grasped"] | grab)
        # Weld relative poses: each hand's link6 origin and orientation in the box frame, as they are now.
        p_box, r_box = self.box_pose(data)
        q_box = data.xquat[self.box_body]
        hand_pos = (data.xpos[self.hand_bodies] - p_box) @ r_box
        rel_quat = jax.vmap(lambda qh: _quat_mul(_quat_conj(q_box), qh))(data.xquat[self.hand_bodies])
        new = jnp.concatenate([jnp.zeros((2, 3)), hand_pos, rel_quat, jnp.ones((2, 1))], axis=1)
        weld_data = task["weld_data"].at[:, :11].set(jnp.where(grab, new, task["weld_data"][:, :11]))
        eq_active = data.eq_active.at[self.weld_ids].set(grasped)
        return data.replace(eq_active=eq_active), {**task, "grasped": grasped, "weld_data": weld_data}

    def _task_obs(self, data: mjx.Data, task: dict[str, Any], rng: jax.Array) -> dict[str, jax.Array]:
        return self.sensor(self.episode_model(task), data, rng)

    def _allowed_contact(self, geom1: jax.Array, geom2: jax.Array) -> jax.Array:
        # Hands on the box are part of the task; anything else the robot touches is a collision.
        return (geom1 == self.box_geom) | (geom2 == self.box_geom)

    def box_on_level(self, data: mjx.Data, task: dict[str, Any]) -> jax.Array:
        """The box rests upright on the target board, inside the bookcase."""
        c = self.config
        p, rot = self.box_pose(data)
        local = world_to_shelf(task["shelf"], p)
        half = task["box_half"]
        level = jnp.asarray(SHELF_LEVELS)[task["level"]]
        # The box's footprint on the board: at most 2 cm over its front edge, within its depth and width.
        inside = (
            (local[0] - half[0] > -0.02)
            & (local[0] + half[0] < SHELF_DEPTH + 0.01)
            & (jnp.abs(local[1]) + half[1] < SHELF_WIDTH / 2)
        )
        height_ok = jnp.abs(local[2] - half[2] - level) < c.place_tolerance
        upright = rot[2, 2] > 0.95
        speed = jnp.linalg.norm(data.qvel[self.box_dadr : self.box_dadr + 3])
        return inside & height_ok & upright & (speed < 0.05)

    def pick_flags(
        self, data: mjx.Data, task: dict[str, Any], lift_height: float = 0.1
    ) -> dict[str, jax.Array]:
        """The pick's sub-tasks (``reached``, ``grasped``, ``lifted``: held with the box bottom
        ``lift_height`` above the floor) and ``hand_distance``, the gripping points' mean distance to the box."""
        p, _ = self.box_pose(data)
        grasped = task["grasped"]
        hands = data.site_xpos[self.grip_sites]
        return {
            "reached": self._grasp_possible(data, task),
            "grasped": grasped,
            "lifted": grasped & (p[2] - task["box_half"][2] > lift_height),
            "hand_distance": jnp.mean(jnp.linalg.norm(hands - p, axis=-1)),
        }

    def _task_evaluate(
        self, state: State, data: mjx.Data, task: dict[str, Any], in_contact: jax.Array
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array], dict[str, Any]]:
        pick = self.pick_flags(data, task)
        reached, grasped, lifted = pick["reached"], pick["grasped"], pick["lifted"]
        base = data.qpos[self.base_qadr[:2]]
        front = shelf_to_world(task["shelf"], jnp.zeros(3))[:2]
        at_shelf = grasped & (jnp.linalg.norm(base - front) < 0.9)
        on_level = self.box_on_level(data, task)
        placed = on_level & ~grasped
        reward = (
            -0.1 * pick["hand_distance"]
            + 0.2 * grasped + 0.3 * lifted + 0.2 * at_shelf + 1.0 * placed
        )  # fmt: skip
        flags = {
            "reached": reached,
            "grasped": grasped,
            "lifted": lifted,
            "at_shelf": at_shelf,
            "placed": placed,
        }
        return reward, placed, flags, task


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    """Unit quaternion (w, x, y, z) of a rotation about world z."""
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def _quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])  # fmt: skip


def shelf_to_world(shelf: jax.Array, local: jax.Array) -> jax.Array:
    """A point in the bookcase frame (``shelf`` = its world x, y, yaw; z is height) → world."""
    c, s = jnp.cos(shelf[2]), jnp.sin(shelf[2])
    return jnp.array(
        [shelf[0] + c * local[0] - s * local[1], shelf[1] + s * local[0] + c * local[1], local[2]]
    )


def world_to_shelf(shelf: jax.Array, p: jax.Array) -> jax.Array:
    """Inverse of :func:`shelf_to_world`."""
    c, s = jnp.cos(shelf[2]), jnp.sin(shelf[2])
    dx, dy = p[0] - shelf[0], p[1] - shelf[1]
    return jnp.array([c * dx + s * dy, -s * dx + c * dy, p[2]])
