"""The R1's vocabulary in one place: action parts, proprioception keys, joint limits and rates.

Imported by everything, importing nothing but numpy. Values are those of the released BRS code
(``wbvima_spec.md`` a.2/b.1/e.3, ``hardware_spec.md`` c), so that recordings and checkpoints made with
the original keep their meaning here.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np

# --- rates -------------------------------------------------------------------------------------------
POLICY_HZ = 10  # recorder and policy rate: one dataset timestep is 0.1 s
CONTROL_HZ = 100  # joint-command / controller rate on the robot
ACTION_REPEAT = CONTROL_HZ // POLICY_HZ  # control ticks per policy action in the synchronous loop

# --- observation / action windows (reference defaults) ------------------------------------------------
OBS_WINDOW = 2  # T_o
ACTION_HORIZON = 8  # T_a
NUM_POINTS = 4096

# --- actions -----------------------------------------------------------------------------------------
# Order of the 21-d action vector, as `action_keys` in the reference (`DiffusionModule` concatenation).
ACTION_KEYS: tuple[str, ...] = (
    "mobile_base",
    "torso",
    "left_arm",
    "left_gripper",
    "right_arm",
    "right_gripper",
)
ACTION_DIMS: types.MappingProxyType[str, int] = types.MappingProxyType(
    {"mobile_base": 3, "torso": 4, "left_arm": 6, "left_gripper": 1, "right_arm": 6, "right_gripper": 1}
)
ACTION_DIM = sum(ACTION_DIMS.values())  # 21


def _slices(keys: tuple[str, ...], dims: dict[str, int] | types.MappingProxyType) -> dict[str, slice]:
    out, start = {}, 0
    for k in keys:
        out[k] = slice(start, start + dims[k])
        start += dims[k]
    return out


ACTION_SLICES: types.MappingProxyType[str, slice] = types.MappingProxyType(_slices(ACTION_KEYS, ACTION_DIMS))

# Autoregressive decoding groups of the whole-body head: base, then torso given base, then arms given both.
DECODE_PARTS: tuple[str, ...] = ("mobile_base", "torso", "arms")
DECODE_PART_KEYS: types.MappingProxyType[str, tuple[str, ...]] = types.MappingProxyType(
    {
        "mobile_base": ("mobile_base",),
        "torso": ("torso",),
        "arms": ("left_arm", "left_gripper", "right_arm", "right_gripper"),
    }
)
DECODE_PART_DIMS: types.MappingProxyType[str, int] = types.MappingProxyType(
    {p: sum(ACTION_DIMS[k] for k in ks) for p, ks in DECODE_PART_KEYS.items()}
)
DECODE_PART_SLICES: types.MappingProxyType[str, slice] = types.MappingProxyType(
    _slices(DECODE_PARTS, DECODE_PART_DIMS)
)

# --- proprioception ----------------------------------------------------------------------------------
# Order of the 21-d proprio vector, as `prop_keys` in the reference (b.1).
PROP_KEYS: tuple[str, ...] = (
    "odom/base_velocity",
    "qpos/torso",
    "qpos/left_arm",
    "qpos/left_gripper",
    "qpos/right_arm",
    "qpos/right_gripper",
)
PROP_DIMS: types.MappingProxyType[str, int] = types.MappingProxyType(
    {
        "odom/base_velocity": 3,
        "qpos/torso": 4,
        "qpos/left_arm": 6,
        "qpos/left_gripper": 1,
        "qpos/right_arm": 6,
        "qpos/right_gripper": 1,
    }
)
PROP_DIM = sum(PROP_DIMS.values())  # 21
PROP_SLICES: types.MappingProxyType[str, slice] = types.MappingProxyType(_slices(PROP_KEYS, PROP_DIMS))

# Raw (un-normalised) observation keys that a robot, the simulator or a recording provides per step.
# Grippers are strokes in mm (0 closed … 100 open); point clouds are in the base-COM frame (hardware d).
POINTCLOUD_XYZ = "pointcloud/xyz"  # (N, 3) float32, metres
POINTCLOUD_RGB = "pointcloud/rgb"  # (N, 3) uint8
POINTCLOUD_MASK = "pointcloud/mask"  # (N,) bool, True = real point (optional)
GOAL = "goal"  # (3,) float32, used by state-based tasks (wipe_table) instead of the point cloud

# --- joint limits (rad), equal to the URDF and to the reference's normalisation constants -------------
TORSO_LOW = (-1.1345, -2.7925, -2.0944, -3.0543)
TORSO_HIGH = (1.8326, 2.5307, 1.8326, 3.0543)
ARM_LOW = (-2.8798, 0.0, -3.3161, -2.8798, -1.6581, -2.8798)
ARM_HIGH = (2.8798, 3.2289, 0.0, 2.8798, 1.6581, 2.8798)

# Neutral poses used by the JoyLo/teleop scripts (`q_reset`).
NEUTRAL_LEFT_ARM = (1.56, 2.94, -2.54, 0.0, 0.0, 0.0)
NEUTRAL_RIGHT_ARM = (-1.56, 2.94, -2.54, 0.0, 0.0, 0.0)
TORSO_STAND = (0.0, 0.0, 0.0, 0.0)
TORSO_SQUAT_J12 = (1.74, -2.70)

# --- grippers ----------------------------------------------------------------------------------------
GRIPPER_STROKE_RANGE = (0.0, 100.0)  # mm, 0 = fully closed
GRIPPER_HALF_STROKE = 50.0  # stroke <= this counts as closed (+1) in the training convention

# --- mobile base -------------------------------------------------------------------------------------
BASE_VEL_LIMIT = (1.5, 1.5, 3.0)  # hardware limits (m/s, m/s, rad/s), paper appendix
BASE_ACC_LIMIT = (2.5, 1.0, 1.0)  # (m/s², m/s², rad/s²), paper appendix
BASE_CMD_LIMIT = (0.3, 0.3, 0.4)  # R1Interface clip of commanded velocities
BASE_CMD_DEADBAND = (0.01, 0.01, 0.05)  # R1Interface zeroes smaller commands

# --- impedance gains of the R1 arm controller (paper appendix) ---------------------------------------
ARM_KP = (140.0, 200.0, 120.0, 20.0, 20.0, 20.0)
ARM_KD = (10.0, 50.0, 5.0, 1.0, 1.0, 0.4)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Per-task normalisation and deployment constants of a reference BRS task (spec a.2, e.3)."""

    pcd_x_range: tuple[float, float]
    pcd_y_range: tuple[float, float]
    pcd_z_range: tuple[float, float]
    # Training normalisation of mobile-base actions and of the odometry observation.
    mobile_base_vel_action_min: tuple[float, float, float] = (-0.3, -0.3, -0.4)
    mobile_base_vel_action_max: tuple[float, float, float] = (0.3, 0.3, 0.4)
    # Deploy-time base range of the reference rollout scripts (differs from training, spec e.3).
    deploy_mobile_base_vel: tuple[float, float, float] | None = None
    pad_pcd_if_less: bool = True
    gripper_close_stroke: float = 0.5
    horizon_steps: int = 2400
    # State-based tasks (wipe_table) observe a goal instead of a point cloud; its min-max range.
    goal_low: tuple[float, ...] | None = None
    goal_high: tuple[float, ...] | None = None

    @property
    def pcd_xyz_min(self) -> np.ndarray:
        return np.array([self.pcd_x_range[0], self.pcd_y_range[0], self.pcd_z_range[0]], np.float32)

    @property
    def pcd_xyz_max(self) -> np.ndarray:
        return np.array([self.pcd_x_range[1], self.pcd_y_range[1], self.pcd_z_range[1]], np.float32)


REFERENCE_TASKS: types.MappingProxyType[str, TaskSpec] = types.MappingProxyType(
    {
        "clean_house_after_a_wild_party": TaskSpec(
            (0.0, 2.0),
            (-1.0, 1.0),
            (-0.5, 1.6),
            deploy_mobile_base_vel=(0.3, 0.3, 0.3),
            pad_pcd_if_less=False,
            gripper_close_stroke=1.0,
            horizon_steps=8400,
        ),
        "clean_the_toilet": TaskSpec(
            (0.0, 1.0),
            (-0.5, 0.5),
            (0.0, 1.0),
            deploy_mobile_base_vel=(0.17, 0.15, 0.2),
            gripper_close_stroke=1.0,
            horizon_steps=4800,
        ),
        "lay_clothes_out": TaskSpec(
            (0.0, 2.3),
            (-0.5, 0.5),
            (-0.3, 2.0),
            deploy_mobile_base_vel=(0.25, 0.25, 0.3),
            horizon_steps=4800,
        ),
        "put_items_onto_shelves": TaskSpec(
            (0.0, 2.0),
            (-0.5, 0.5),
            (-0.3, 2.0),
            deploy_mobile_base_vel=(0.1, 0.15, 0.3),
            horizon_steps=2400,
        ),
        "take_trash_outside": TaskSpec(
            (0.0, 4.0),
            (-1.0, 1.0),
            (-0.5, 1.6),
            deploy_mobile_base_vel=(0.35, 0.35, 0.3),
            horizon_steps=5200,
        ),
    }
)
