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


def prop_keep(exclude: tuple[str, ...], where: str) -> np.ndarray:
    """(PROP_DIM,) float32: 0 on the proprioception parts named in ``exclude``, 1 elsewhere. A model
    multiplies its normalised prop by it, so training, evaluation, the server and the robot drop those parts
    alike (e.g. the measured base velocity, which a policy otherwise copies as its next command). ``where``
    names the config field in the error."""
    unknown = [k for k in exclude if k not in PROP_SLICES]
    if unknown:
        raise ValueError(f"{where}: unknown {unknown}; expected names from {PROP_KEYS}")
    keep = np.ones(PROP_DIM, np.float32)
    for k in exclude:
        keep[PROP_SLICES[k]] = 0.0
    return keep


# Raw (un-normalised) observation keys that a robot, the simulator or a recording provides per step.
# Grippers are strokes in mm (0 closed … 100 open); point clouds are in the base-COM frame (hardware d).
POINTCLOUD_XYZ = "pointcloud/xyz"  # (N, 3) float32, metres
POINTCLOUD_RGB = "pointcloud/rgb"  # (N, 3) uint8
POINTCLOUD_MASK = "pointcloud/mask"  # (N,) bool, True = real point (optional)
GOAL = "goal"  # (3,) float32, used by state-based tasks (wipe_table) instead of the point cloud
# Camera images (opt-in, for the image baselines): the R1's three ZED cameras; one step's raw image of a camera
# is ``rgb/<camera>`` (H, W, 3) uint8, and the model input made of it is ``image/<camera>`` (float in [0, 1]).
# The order is the reference's recorder's, fusion node's and image baselines'.
CAMERAS: tuple[str, ...] = ("head", "left_wrist", "right_wrist")


def rgb_key(camera: str) -> str:
    """The raw observation key of a camera's image: ``rgb/<camera>``, (H, W, 3) uint8."""
    return f"rgb/{camera}"


def image_key(camera: str) -> str:
    """The model input key of a camera's images: ``image/<camera>``, (B, T_o, H, W, 3) float in [0, 1]."""
    return f"image/{camera}"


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
# Stroke commanded for an open gripper (closedness 0): brs-ctrl's GalaxeaR1Gripper default, which every
# teleop and rollout script of the reference kept, so recorded "open" actions are 90 mm. The simulator and
# the robot use this one value (the close stroke is per task, TaskSpec.gripper_close_stroke).
GRIPPER_OPEN_STROKE = 90.0
# Closedness the reference rollouts command with the start pose (``gripper_cmd`` 0.1: nearly open).
START_GRIPPER_CLOSEDNESS = 0.1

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
    """Per-task normalisation and deployment constants of a reference BRS task (spec a.2, e.3).

    Deployment constants are those of the reference rollout scripts (brs-algo ``main/rollout/<task>``):
    ``deploy_mobile_base_vel`` is both the range base actions are un-normalised with on the robot and the
    base command limit (``R1Interface(mobile_base_cmd_limit=MOBILE_BASE_VEL_ACTION_MAX)``);
    ``gripper_close_stroke`` the stroke of a closed gripper; ``start_*`` the ``INITIAL_QPOS`` the robot is
    moved to (after the operator confirms) before a rollout. The start pose does not take part in ``==``
    or ``hash``: specs that normalise and command alike are equal, so files written before it existed
    still resolve to their reference task.
    """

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
    start_torso: tuple[float, ...] | None = dataclasses.field(default=None, compare=False)
    start_left_arm: tuple[float, ...] | None = dataclasses.field(default=None, compare=False)
    start_right_arm: tuple[float, ...] | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self) -> None:
        widths = {"start_torso": 4, "start_left_arm": 6, "start_right_arm": 6}
        given = {k: getattr(self, k) for k in widths if getattr(self, k) is not None}
        if given and len(given) != len(widths):
            raise ValueError(
                f"TaskSpec start pose needs all of {sorted(widths)} or none, got {sorted(given)}"
            )
        for k, v in given.items():
            if len(v) != widths[k]:
                raise ValueError(f"TaskSpec.{k} needs {widths[k]} joint angles, got {len(v)}")

    @property
    def deploy_base_limit(self) -> tuple[float, float, float]:
        """|v_x|, |v_y|, |ω_z| limit of base commands on the robot (the rollout range, else the default)."""
        return self.deploy_mobile_base_vel if self.deploy_mobile_base_vel is not None else BASE_CMD_LIMIT

    @property
    def start_pose(self) -> dict[str, tuple[float, ...]] | None:
        """{"torso", "left_arm", "right_arm"} → joint angles (rad) of the rollout start, or None."""
        if self.start_torso is None:
            return None
        return {"torso": self.start_torso, "left_arm": self.start_left_arm, "right_arm": self.start_right_arm}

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
            start_torso=(0.01170956, -0.06480368, -0.06577059, -0.03678382),
            start_left_arm=(1.47320244, 2.82283323, -2.39968242, 0.04618586, -0.04400188, -0.02203692),
            start_right_arm=(-1.54000939, 2.75047247, -2.27132666, -0.0316771, 0.05366865, 0.02300375),
        ),
        "clean_the_toilet": TaskSpec(
            (0.0, 1.0),
            (-0.5, 0.5),
            (0.0, 1.0),
            deploy_mobile_base_vel=(0.17, 0.15, 0.2),
            gripper_close_stroke=1.0,
            horizon_steps=4800,
            start_torso=(0.04507549, -0.15606569, -0.37281176, 0.02517941),
            start_left_arm=(1.51612224, 2.83734251, -2.39497914, 0.06206091, -0.07555695, 0.00982895),
            start_right_arm=(-1.503665, 2.61041302, -2.01116604, 0.03022945, 0.11115978, 0.0534272),
        ),
        "lay_clothes_out": TaskSpec(
            (0.0, 2.3),
            (-0.5, 0.5),
            (-0.3, 2.0),
            deploy_mobile_base_vel=(0.25, 0.25, 0.3),
            horizon_steps=4800,
            start_torso=(-0.00018469, -0.02381224, -0.16378878, -0.00182143),
            start_left_arm=(1.54583152, 2.78541468, -2.3352779, 0.11783977, -0.13222753, -0.0264264),
            start_right_arm=(-1.56691272, 2.74406209, -2.24469822, -0.13880591, 0.03090534, 0.08950716),
        ),
        "put_items_onto_shelves": TaskSpec(
            (0.0, 2.0),
            (-0.5, 0.5),
            (-0.3, 2.0),
            deploy_mobile_base_vel=(0.1, 0.15, 0.3),
            horizon_steps=2400,
            start_torso=(0.015661, -0.073367, -0.342951, -0.027991),
            start_left_arm=(1.29920638, 2.81973617, -2.41644043, -0.00392979, -0.12388298, -0.04762766),
            start_right_arm=(-1.32845532, 2.83736596, -2.39677021, -0.00901277, 0.11162979, 0.02240851),
        ),
        "take_trash_outside": TaskSpec(
            (0.0, 4.0),
            (-1.0, 1.0),
            (-0.5, 1.6),
            deploy_mobile_base_vel=(0.35, 0.35, 0.3),
            horizon_steps=5200,
            start_torso=(0.028215, -0.07880333, -0.12412, 0.02912167),
            start_left_arm=(
                1.48734574,
                2.94314716,
                -2.58810284,
                -0.00185106383,
                -0.000812056738,
                0.0291258865,
            ),
            start_right_arm=(-1.56693262, 2.84392553, -2.37629965, 0.0035922, 0.03647163, 0.01210816),
        ),
    }
)
