"""Synthetic BRS files in both layouts, deterministic in a seed: fixtures for tests and benchmarks (no downloads).

Values are plausible rather than physical: joints move smoothly inside their limits, grippers open and close
(strokes in mm), the base drives within the training velocity range, the arm/torso actions lead the measured
joints by one step, point clouds are uniform in the task's box with a varying number of real points per frame
(zero-padded to the episode's largest, as the recorder does). Everything has the dtypes the recorder writes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.data.h5io import Episode, write_recording, write_training_file
from brs_jax.data.lowdim import T265_TO_BASE_ROTATION
from brs_jax.data.taskspec import task_spec_to_json

SYNTHETIC_TASK = "clean_the_toilet"  # the reference task whose crop box and ranges synthetic clouds use
RECORDING_FREQ = float(layout.POLICY_HZ)


def goal_task_spec(goal_dim: int = 3) -> layout.TaskSpec:
    """A state-based task spec (like wipe_table): the synthetic box plus a goal range of ``goal_dim`` columns."""
    base = layout.REFERENCE_TASKS[SYNTHETIC_TASK]
    return layout.TaskSpec(
        base.pcd_x_range,
        base.pcd_y_range,
        base.pcd_z_range,
        goal_low=(-1.0,) * goal_dim,
        goal_high=(1.0,) * goal_dim,
    )


def _smooth(rng: np.random.Generator, t: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(T, n) curves inside [low, high] (away from the limits)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    freq = rng.uniform(0.02, 0.2, len(low))
    phase = rng.uniform(0, 2 * np.pi, len(low))
    return low + (high - low) * (0.5 + 0.35 * np.sin(freq * t[:, None] + phase))


def _stroke(rng: np.random.Generator, length: int) -> np.ndarray:
    """Gripper strokes: open (~90 mm), closed (~1 mm) in the middle part of the episode."""
    close_at, open_at = sorted(rng.integers(0, max(length, 1), 2))
    s = np.full(length, 90.0)
    s[close_at:open_at] = 1.0
    return s + rng.uniform(-0.5, 0.5, length).clip(-1.0, None)


def synthetic_episode(
    seed: int | np.random.Generator,
    length: int,
    *,
    layout_: str = keys.TRAINING,
    task_spec: layout.TaskSpec | None = None,
    num_points: tuple[int, int] = (48, 64),
    pointcloud: bool = True,
    goal_dim: int | None = None,
    arm_columns: int = 6,
    outside_fraction: float = 0.0,
    images: tuple[int, int] | None = None,
) -> Episode:
    """One episode as a flat ``{h5 path: array}`` dict.

    Args:
      layout_: ``"training"`` (``obs/odom/base_velocity``) or ``"recording"`` (raw T265 odometry).
      num_points: (fewest, most) real points per frame; frames are padded to the episode's largest count.
      outside_fraction: share of points placed outside the crop box (to exercise cropping).
      images: (H, W) to add the recorder's rgb/depth camera streams.
    """
    rng = np.random.default_rng(seed)
    spec = task_spec or layout.REFERENCE_TASKS[SYNTHETIC_TASK]
    t = np.arange(length, dtype=np.float64)
    ep: Episode = {}
    stamp = 1.7e9 + t / RECORDING_FREQ
    for part, low, high in (
        ("left_arm", layout.ARM_LOW, layout.ARM_HIGH),
        ("right_arm", layout.ARM_LOW, layout.ARM_HIGH),
        ("torso", layout.TORSO_LOW, layout.TORSO_HIGH),
    ):
        n = arm_columns if part != "torso" else 4
        lo = np.concatenate([low, np.full(n - len(low), -1.0)])
        hi = np.concatenate([high, np.full(n - len(high), 1.0)])
        target = _smooth(rng, np.arange(-1, length, dtype=np.float64), lo, hi)  # actions lead by one step
        ep[keys.joint_state(part)] = target[:-1]
        ep[keys.joint_state(part, "joint_velocity")] = np.gradient(target[:-1], axis=0) * RECORDING_FREQ
        ep[keys.joint_state(part, "joint_effort")] = rng.normal(0, 1, (length, n))
        ep[keys.joint_state(part, "seq")] = np.arange(length, dtype=np.int64) * 10
        ep[keys.joint_state(part, "stamp")] = stamp.copy()
        ep[keys.ACTION[part]] = target[1:, : len(low)]
    for side in keys.GRIPPER_SIDES:
        cmd = _stroke(rng, length)
        ep[keys.gripper_state(side)] = np.clip(cmd + rng.uniform(0, 2, length), 0, 100)
        ep[keys.gripper_state(side, "gripper_velocity")] = rng.normal(0, 1, length)
        ep[keys.gripper_state(side, "gripper_effort")] = rng.normal(0, 1, length)
        ep[keys.gripper_state(side, "seq")] = np.arange(length, dtype=np.int64)
        ep[keys.gripper_state(side, "stamp")] = stamp.copy()
        ep[keys.ACTION[side]] = np.round(cmd).clip(0, 100)
    vmax = np.asarray(spec.mobile_base_vel_action_max)
    base = _smooth(rng, t, -vmax, vmax)
    base[rng.random(length) < 0.2] = 0.0  # standing still now and then
    ep[keys.ACTION["mobile_base"]] = base
    if layout_ == keys.TRAINING:
        ep[keys.ODOM_BASE_VELOCITY] = base.astype(np.float32)
    elif layout_ == keys.RECORDING:
        lin = np.stack([base[:, 0], base[:, 1], rng.normal(0, 1e-3, length)], -1)
        ang = np.stack([rng.normal(0, 1e-3, length), rng.normal(0, 1e-3, length), base[:, 2]], -1)
        rot = T265_TO_BASE_ROTATION  # base = R · sensor, so sensor = Rᵀ · base
        ep[keys.ODOM_LINEAR_VELOCITY] = lin @ rot
        ep[keys.ODOM_ANGULAR_VELOCITY] = ang @ rot
        ep[keys.ODOM_POSITION] = np.cumsum(ep[keys.ODOM_LINEAR_VELOCITY], 0) / RECORDING_FREQ
        ep[keys.ODOM_ORIENTATION] = np.tile([0.0, 0.0, 0.0, 1.0], (length, 1))
        ep[keys.ODOM_STAMP] = stamp.copy()
    else:
        raise ValueError(f"layout_ must be {keys.TRAINING!r} or {keys.RECORDING!r}, got {layout_!r}")
    if pointcloud:
        lo_n, hi_n = num_points
        counts = rng.integers(lo_n, hi_n + 1, length)
        n_max = int(counts.max(initial=0))
        lo, hi = spec.pcd_xyz_min.astype(np.float64), spec.pcd_xyz_max.astype(np.float64)
        xyz = rng.uniform(lo, hi, (length, n_max, 3))
        outside = rng.random((length, n_max)) < outside_fraction
        xyz[outside, 0] = hi[0] + rng.uniform(0.05, 0.5, int(outside.sum()))
        mask = np.arange(n_max) < counts[:, None]
        xyz[~mask] = 0.0
        rgb = rng.integers(0, 256, (length, n_max, 3), dtype=np.uint8)
        rgb[~mask] = 0
        ep[keys.PCD_XYZ] = xyz.astype(np.float32)
        ep[keys.PCD_RGB] = rgb
        ep[keys.PCD_MASK] = mask
    if goal_dim is not None:
        ep[keys.GOAL] = _smooth(rng, t, np.full(goal_dim, -0.9), np.full(goal_dim, 0.9)).astype(np.float32)
    if images is not None:
        h, w = images
        for cam in keys.CAMERAS:
            ep[keys.rgb_image(cam)] = rng.integers(0, 256, (length, h, w, 3), dtype=np.uint8)
            ep[f"obs/rgb/{cam}/stamp"] = stamp.copy()
            ep[keys.depth_image(cam)] = rng.uniform(0.1, 3.0, (length, h, w)).astype(np.float32)
            ep[f"obs/depth/{cam}/stamp"] = stamp.copy()
    return ep


def recording_attrs(length: int, seed: int = 0) -> dict:
    """Root attributes of a recording as the JoyLo recorder writes them."""
    attrs = {
        keys.ATTR_COLLECTED_TIME: f"2025-01-01-00-00-{seed % 60:02d}",
        keys.ATTR_HORIZON: int(length),
        keys.ATTR_RECORDING_FREQ: RECORDING_FREQ,
    }
    for stream in (
        "pcd_fused",
        "odom",
        "joint_state_left_arm",
        "joint_state_right_arm",
        "joint_state_torso",
        "gripper_state_left_gripper",
        "gripper_state_right_gripper",
    ):
        attrs[keys.ATTR_OBS_FREQ_PREFIX + stream] = RECORDING_FREQ
    return attrs


def _lengths(lengths: Sequence[int] | None, count: int, rng: np.random.Generator) -> list[int]:
    if lengths is not None:
        return [int(n) for n in lengths]
    return [int(n) for n in rng.integers(8, 20, count)]


def write_synthetic_training_file(
    path: str | os.PathLike,
    *,
    seed: int = 0,
    num_demos: int = 3,
    lengths: Sequence[int] | None = None,
    task_spec: layout.TaskSpec | None = None,
    write_task_spec: bool | None = None,
    **episode_kwargs: object,
) -> list[Episode]:
    """A merged training file of ``num_demos`` episodes (or one per entry of ``lengths``); returns them.
    ``write_task_spec`` (default: when a goal is present or a task_spec is given) stores the spec as
    ``brs_jax_task_spec``, as our simulator does."""
    rng = np.random.default_rng(seed)
    lengths = _lengths(lengths, num_demos, rng)
    goal_dim = episode_kwargs.get("goal_dim")
    spec = task_spec or (goal_task_spec(int(goal_dim)) if goal_dim else None)
    episodes = [
        synthetic_episode(rng, n, layout_=keys.TRAINING, task_spec=spec, **episode_kwargs) for n in lengths
    ]
    if write_task_spec is None:
        write_task_spec = spec is not None
    file_attrs = {keys.ATTR_MERGED_DATA_FILES: [f"synthetic-{seed}-{i}.h5" for i in range(len(lengths))]}
    if write_task_spec:
        file_attrs[keys.ATTR_TASK_SPEC] = task_spec_to_json(spec or layout.REFERENCE_TASKS[SYNTHETIC_TASK])
    demo_attrs = [recording_attrs(n, i) for i, n in enumerate(lengths)]
    write_training_file(path, episodes, file_attrs=file_attrs, demo_attrs=demo_attrs)
    return episodes


def write_synthetic_recordings(
    directory: str | os.PathLike,
    *,
    seed: int = 0,
    num_episodes: int = 2,
    lengths: Sequence[int] | None = None,
    task_spec: layout.TaskSpec | None = None,
    **episode_kwargs: object,
) -> list[str]:
    """Recorder-layout files ``collected_data-<i>.h5`` in ``directory``; returns their paths."""
    rng = np.random.default_rng(seed)
    os.makedirs(directory, exist_ok=True)
    paths = []
    for i, n in enumerate(_lengths(lengths, num_episodes, rng)):
        ep = synthetic_episode(rng, n, layout_=keys.RECORDING, task_spec=task_spec, **episode_kwargs)
        path = os.path.join(os.fspath(directory), f"collected_data-2025-01-01-00-00-{i:02d}.h5")
        write_recording(path, ep, attrs=recording_attrs(n, i))
        paths.append(path)
    return paths
