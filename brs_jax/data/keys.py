"""HDF5 key and attribute names of the BRS file layouts, in one place.

Two layouts exist (``wbvima_spec.md`` a.1, ``hardware_spec.md`` f):

* **training** file: one merged file, root attributes ``num_demos``/``merging_time``/``merged_data_files`` and one
  group per episode (``demo_0 … demo_{K-1}``) holding the keys below; what the reference trainer reads.
* **recording**: one episode per file, written by the JoyLo recorder, keys at the root and the recorder's
  attributes on the root. It has raw T265 odometry; the reference's ``scripts/post_process.py`` adds
  ``obs/odom/base_velocity`` and ``obs/link_poses/*`` to it in place, and brs-jax's recorder writes both
  itself (so the reference's ``scripts/merge_data_files.py`` reads its files directly).

The simulator's collector, the hardware recorder and every reader use these names, so what is written is what
is read. Paths are relative to the episode group (a ``demo_i`` group or the root of a recording).
"""

from __future__ import annotations

import types

from brs_jax import layout

# --- layouts ------------------------------------------------------------------------------------------
TRAINING = "training"
RECORDING = "recording"
DEMO_PREFIX = "demo_"

# --- root / episode attributes ------------------------------------------------------------------------
ATTR_NUM_DEMOS = "num_demos"
ATTR_MERGING_TIME = "merging_time"
ATTR_MERGED_DATA_FILES = "merged_data_files"
ATTR_COLLECTED_TIME = "collected_time"
ATTR_HORIZON = "horizon"
ATTR_RECORDING_FREQ = "recording_freq"
ATTR_OBS_FREQ_PREFIX = "obs_freq/"  # e.g. "obs_freq/pcd_fused", "obs_freq/joint_state_left_arm"
# Our extensions: the simulator's TaskSpec as JSON, and how a training file was post-processed from recordings.
ATTR_TASK_SPEC = "brs_jax_task_spec"
ATTR_POSTPROCESS = "brs_jax_postprocess"

# --- observation keys ---------------------------------------------------------------------------------
ARM_PARTS = ("left_arm", "right_arm", "torso")
GRIPPER_SIDES = ("left_gripper", "right_gripper")
CAMERAS = layout.CAMERAS
JOINT_STATE_FIELDS = ("joint_position", "joint_velocity", "joint_effort", "seq", "stamp")
GRIPPER_STATE_FIELDS = ("gripper_position", "gripper_velocity", "gripper_effort", "seq", "stamp")


def joint_state(part: str, field: str = "joint_position") -> str:
    """``obs/joint_state/{left_arm,right_arm,torso}/{field}``."""
    return f"obs/joint_state/{part}/{field}"


def gripper_state(side: str, field: str = "gripper_position") -> str:
    """``obs/gripper_state/{left_gripper,right_gripper}/{field}``."""
    return f"obs/gripper_state/{side}/{field}"


def rgb_image(camera: str) -> str:
    """``obs/rgb/{camera}/img``: (T, H, W, 3) uint8 (the reference recorder's ``save_rgbd``)."""
    return f"obs/rgb/{camera}/img"


def depth_image(camera: str) -> str:
    """``obs/depth/{camera}/depth``: (T, H, W) float32 metres."""
    return f"obs/depth/{camera}/depth"


def image_stamp(kind: str, camera: str) -> str:
    """``obs/{rgb,depth}/{camera}/stamp``: (T,) float64 header stamps of the images."""
    return f"obs/{kind}/{camera}/stamp"


PCD_XYZ = "obs/point_cloud/fused/xyz"  # (T, N_max, 3) float32, metres, base-COM frame
PCD_RGB = "obs/point_cloud/fused/rgb"  # (T, N_max, 3) uint8
PCD_MASK = "obs/point_cloud/fused/padding_mask"  # (T, N_max) bool, True = real point
PCD_KEYS = (PCD_XYZ, PCD_RGB, PCD_MASK)

ODOM_BASE_VELOCITY = "obs/odom/base_velocity"  # training layout: (T, 3) (v_x, v_y, ω_z) in the base frame
# Recording layout: raw T265 odometry, in the sensor's frame (hardware_spec f).
ODOM_POSITION = "obs/odom/position"
ODOM_ORIENTATION = "obs/odom/orientation"  # (x, y, z, w)
ODOM_LINEAR_VELOCITY = "obs/odom/linear_velocity"
ODOM_ANGULAR_VELOCITY = "obs/odom/angular_velocity"
ODOM_STAMP = "obs/odom/stamp"

LINK_POSES_PREFIX = "obs/link_poses/"  # {left_eef, right_eef, head} (T, 7), unused by WB-VIMA
LINK_POSE_NAMES = ("left_eef", "right_eef", "head")  # post_process.py's keys: base-COM position + xyzw


def link_pose(name: str) -> str:
    """``obs/link_poses/{left_eef,right_eef,head}``: (T, 7) float64, the reference post-processing's FK."""
    return f"{LINK_POSES_PREFIX}{name}"


GOAL = "obs/goal"  # our extension: (T, G) float32 goal of a state-based task (wipe_table)

# --- actions ------------------------------------------------------------------------------------------
ACTION: types.MappingProxyType[str, str] = types.MappingProxyType(
    {k: f"action/{k}" for k in layout.ACTION_KEYS}
)

# --- model inputs: where each proprio key comes from in a training file -------------------------------
PROP_SOURCE: types.MappingProxyType[str, str] = types.MappingProxyType(
    {
        "odom/base_velocity": ODOM_BASE_VELOCITY,
        "qpos/torso": joint_state("torso"),
        "qpos/left_arm": joint_state("left_arm"),
        "qpos/left_gripper": gripper_state("left_gripper"),
        "qpos/right_arm": joint_state("right_arm"),
        "qpos/right_gripper": gripper_state("right_gripper"),
    }
)
assert tuple(PROP_SOURCE) == layout.PROP_KEYS
