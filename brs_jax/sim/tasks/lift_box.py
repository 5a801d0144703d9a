"""``lift_box``: the first half of ``put_box_on_shelf`` as a short whole-body task that needs vision.

The R1 starts in front of a box on the floor. It must drive to the box (base), squat (torso), squeeze the box
between both grippers (both arms) and stand up with it. The box's position (0.45 m × 0.5 m), yaw and size are
random per episode and appear only in the point cloud: proprioception carries no trace of them, so a policy
that does not look cannot know where to go. The rest of the scene (bookcase, crate, bin) is random too and
stays as clutter in the cloud.

Same scene, physics, grasp welds and expert as ``put_box_on_shelf`` (this class only changes the ranges, the
horizon, the crop box and the success test); success: the box is held and its bottom is ``lift_height``
above the floor.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from mujoco import mjx

from brs_jax import layout
from brs_jax.mjx_env import State
from brs_jax.sim.pointcloud import PointCloudConfig
from brs_jax.sim.tasks.put_box_on_shelf import PutBoxOnShelf, PutBoxOnShelfConfig


@dataclasses.dataclass(frozen=True)
class LiftBoxConfig(PutBoxOnShelfConfig):
    # The expert needs 80–110 steps (docs/sim.md "lift_box"); 150 leaves a learned policy room to hesitate.
    episode_steps: int = 150
    # The robot's start yaw is narrower than put_box_on_shelf's so that the box is inside the head camera's
    # 110° field of view at the first step wherever it lies.
    robot_xy: float = 0.15
    robot_yaw: float = 0.2
    box_x: tuple[float, float] = (0.95, 1.4)
    box_y: tuple[float, float] = (-0.25, 0.25)
    box_yaw: float = 0.35
    # Torso joint 3 leaned forward: the head camera looks 49° down and sees the floor from 0.5 m ahead of the
    # robot (standing, 20° down, it sees the floor only beyond 1.2 m, so the box leaves its view on the way).
    start_torso: tuple[float, float, float, float] = (0.0, 0.0, -0.5, 0.0)
    # 3,328 rays (head 64 × 40, wrists 24 × 16 each), a random 512 of those that hit inside the crop box: the
    # cloud the recipe's PointNet reads as it is (configs/lift_box_pointcloud_cpu.py), in training and in
    # closed loop alike, as the robot's fusion node hands the policy its final point count.
    pointcloud: PointCloudConfig = dataclasses.field(
        default_factory=lambda: PointCloudConfig(head_rays=(64, 40), wrist_rays=(24, 16), num_points=512)
    )
    lift_height: float = 0.1  # m of box bottom above the floor that counts as lifted


class LiftBox(PutBoxOnShelf):
    name = "lift_box"
    config_class = LiftBoxConfig
    render_camera = ((2.6, -60.0, -25.0), (0.7, 0.0, 0.4))

    config: LiftBoxConfig

    def _task_spec(self) -> layout.TaskSpec:
        # Base-COM frame: the box is 0.5–1.7 m ahead and up to ±0.8 m aside, and is lifted to ~1 m. The crop
        # starts 1.25 cm above the floor (z = -0.1825 here) and ahead of the robot's own base, so the 512
        # points go to the box, the arms and the clutter instead of the floor (the Jetson node's
        # hand-picked spatial cutoff does the same on the real robot).
        return layout.TaskSpec(
            pcd_x_range=(0.25, 1.9), pcd_y_range=(-0.9, 0.9), pcd_z_range=(-0.17, 1.4),
            horizon_steps=self.config.episode_steps,
        )  # fmt: skip

    def _task_reset(self, rng: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        q, task = super()._task_reset(rng)
        return q.at[self.upper_qadr[:4]].set(jnp.asarray(self.config.start_torso, jnp.float32)), task

    @property
    def sub_tasks(self) -> tuple[str, ...]:
        return ("reached", "grasped", "lifted")

    def _task_evaluate(
        self, state: State, data: mjx.Data, task: dict[str, Any], in_contact: jax.Array
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array], dict[str, Any]]:
        pick = self.pick_flags(data, task, self.config.lift_height)
        flags = {k: pick[k] for k in self.sub_tasks}
        reward = -0.1 * pick["hand_distance"] + 0.3 * pick["grasped"] + 1.0 * pick["lifted"]
        return reward, pick["lifted"], flags, task
