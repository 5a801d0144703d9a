"""Raw recordings → a merged training file, as the reference post-processing does (``wbvima_spec.md`` a.1/a.4,
``hardware_spec.md`` f), with the shared point-cloud ops of ``brs_jax.pointnet``.

Per recording (one ``demo_i`` each, in the order given):

* ``obs/odom/base_velocity`` = the T265 velocities rotated into the base frame with the small-value zeroing
  (``lowdim.odom_to_base_velocity``); the raw ``obs/odom/*`` streams are kept beside it;
* point clouds: cropped to the task's box (inclusive) and, for frames with more than ``num_points`` points left,
  downsampled to ``num_points`` by farthest-point sampling (or a uniform random subset); then zero-padded to the
  episode's largest remaining count with ``padding_mask``, as the recorder stores them. Coordinates stay in
  metres (normalisation happens when loading);
* gripper strokes, joint states, actions and camera streams are copied as recorded (``keep_images=False`` drops
  ``obs/rgb`` and ``obs/depth``, which WB-VIMA does not read); link poses are not computed (unused by WB-VIMA,
  they would need the robot's forward kinematics) but copied when a recording has them;
* the recording's root attributes become the demo's attributes; the file gets ``num_demos``, ``merging_time``,
  ``merged_data_files`` (basenames), ``brs_jax_task_spec`` and ``brs_jax_postprocess`` (what was done).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.data.h5io import DataError, Episode, list_episodes, read_attrs, read_episode, write_training_file
from brs_jax.data.lowdim import odom_to_base_velocity
from brs_jax.data.taskspec import task_spec_to_json
from brs_jax.data.verify import raise_on_errors, verify_files
from brs_jax.pointnet import crop_mask, farthest_point_sample, random_sample

_FRAMES_PER_CALL = 8  # frames downsampled per jitted call
_MIN_POINT_BUCKET = 1024  # smallest padded point count of a downsampling call


@jax.jit
def _crop(xyz: jax.Array, mask: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    return mask & crop_mask(xyz, lo, hi)


def _downsample_indices(
    xyz: np.ndarray, keep: np.ndarray, num_points: int, method: str, key: jax.Array
) -> np.ndarray:
    """(F, M, 3) frames with a keep mask → (F, num_points) indices of the chosen points (all valid: every
    frame given here has more than num_points kept points). Inputs are padded to _FRAMES_PER_CALL frames and a
    power-of-two number of points, so a whole dataset needs only a few compiles."""
    f, m = keep.shape
    padded = max(_MIN_POINT_BUCKET, 1 << (m - 1).bit_length())
    rows = np.minimum(np.arange(_FRAMES_PER_CALL), f - 1)  # repeat the last frame to fill the call
    xyz = np.pad(xyz[rows], ((0, 0), (0, padded - m), (0, 0)))
    keep = np.pad(keep[rows], ((0, 0), (0, padded - m)))
    if method == "fps":
        idx, _ = _fps(jnp.asarray(xyz), jnp.asarray(keep), num_points)
    else:
        idx, _ = _random(key, jnp.asarray(keep), num_points)
    return np.asarray(idx)[:f]


_fps = jax.jit(lambda xyz, keep, n: farthest_point_sample(xyz, n, keep), static_argnums=2)
_random = jax.jit(lambda key, keep, n: random_sample(key, keep, n), static_argnums=2)


def crop_and_downsample(
    xyz: np.ndarray,
    rgb: np.ndarray,
    mask: np.ndarray,
    *,
    task_spec: layout.TaskSpec,
    num_points: int = layout.NUM_POINTS,
    method: Literal["fps", "random"] = "fps",
    key: jax.Array | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, M, 3) xyz, (T, M, 3) rgb, (T, M) mask of one episode → the same, cropped and downsampled to at most
    ``num_points`` real points per frame, real points first (in recorded order for frames that needed no
    downsampling), padded to the episode's largest count with zeros / False."""
    if method not in ("fps", "random"):
        raise ValueError(f"method must be 'fps' or 'random', got {method!r}")
    key = jax.random.PRNGKey(0) if key is None else key
    lo, hi = jnp.asarray(task_spec.pcd_xyz_min), jnp.asarray(task_spec.pcd_xyz_max)
    keep = np.asarray(_crop(jnp.asarray(xyz, jnp.float32), jnp.asarray(mask, bool), lo, hi))
    counts = keep.sum(axis=1)
    out_n = int(np.minimum(counts, num_points).max(initial=0))
    # Default for every frame: its kept points, compacted to the front.
    order = np.argsort(~keep, axis=1, kind="stable")[:, :out_n]
    big = np.flatnonzero(counts > num_points)
    for s in range(0, len(big), _FRAMES_PER_CALL):
        frames = big[s : s + _FRAMES_PER_CALL]
        sub = jax.random.fold_in(key, int(frames[0]))
        order[frames] = _downsample_indices(xyz[frames], keep[frames], num_points, method, sub)
    out_mask = np.arange(out_n) < np.minimum(counts, num_points)[:, None]
    xyz_out = np.take_along_axis(np.asarray(xyz, np.float32), order[..., None], axis=1)
    rgb_out = np.take_along_axis(np.asarray(rgb), order[..., None], axis=1)
    xyz_out[~out_mask] = 0.0
    rgb_out[~out_mask] = 0
    return xyz_out, rgb_out, out_mask


def postprocess_recording(
    episode: Episode,
    *,
    task_spec: layout.TaskSpec,
    num_points: int = layout.NUM_POINTS,
    method: Literal["fps", "random"] = "fps",
    keep_images: bool = True,
    key: jax.Array | None = None,
) -> Episode:
    """One recording's datasets (flat dict) → the training-layout episode (see the module docstring)."""
    out: Episode = {}
    for k, v in episode.items():
        if not keep_images and (k.startswith("obs/rgb/") or k.startswith("obs/depth/")):
            continue
        if k not in keys.PCD_KEYS:
            out[k] = v
    if keys.ODOM_LINEAR_VELOCITY in episode and keys.ODOM_ANGULAR_VELOCITY in episode:
        out[keys.ODOM_BASE_VELOCITY] = odom_to_base_velocity(
            episode[keys.ODOM_LINEAR_VELOCITY], episode[keys.ODOM_ANGULAR_VELOCITY]
        )
    if keys.PCD_XYZ in episode:
        xyz, rgb, mask = crop_and_downsample(
            episode[keys.PCD_XYZ],
            episode[keys.PCD_RGB],
            episode[keys.PCD_MASK],
            task_spec=task_spec,
            num_points=num_points,
            method=method,
            key=key,
        )
        out[keys.PCD_XYZ], out[keys.PCD_RGB], out[keys.PCD_MASK] = xyz, rgb, mask
    return out


def convert_recordings(
    paths: Sequence[str],
    out_path: str,
    *,
    task_spec: layout.TaskSpec,
    num_points: int = layout.NUM_POINTS,
    method: Literal["fps", "random"] = "fps",
    keep_images: bool = True,
    seed: int = 0,
    progress: bool = True,
) -> int:
    """Post-process recordings (files, in this order) into one training file at ``out_path`` (atomic).
    Every input is verified first; returns the number of episodes written."""
    raise_on_errors(verify_files(list(paths)), "recordings")
    episodes, demo_attrs = [], []
    key = jax.random.PRNGKey(seed)
    for i, path in enumerate(tqdm(paths, desc="convert", unit="recording", disable=not progress)):
        refs = list_episodes(path)
        if refs[0].layout != keys.RECORDING:
            raise DataError(
                f"{path}: is a {refs[0].layout} file, not a recording; only recordings are converted"
            )
        episodes.append(
            postprocess_recording(
                read_episode(refs[0]),
                task_spec=task_spec,
                num_points=num_points,
                method=method,
                keep_images=keep_images,
                key=jax.random.fold_in(key, i),
            )
        )
        demo_attrs.append(read_attrs(path))
    postprocess = {
        "source": "brs_jax.data.convert",
        "num_points": num_points,
        "method": method,
        "seed": seed,
        "crop_min": [float(v) for v in task_spec.pcd_xyz_min],
        "crop_max": [float(v) for v in task_spec.pcd_xyz_max],
        "odom": "T265 velocities rotated into the base frame, |v_xy| <= 1e-2 and |w_z| <= 5e-3 zeroed",
        "keep_images": keep_images,
    }
    file_attrs = {
        keys.ATTR_MERGED_DATA_FILES: [os.path.basename(p) for p in paths],
        keys.ATTR_TASK_SPEC: task_spec_to_json(task_spec),
        keys.ATTR_POSTPROCESS: json.dumps(postprocess),
    }
    write_training_file(out_path, episodes, file_attrs=file_attrs, demo_attrs=demo_attrs)
    return len(episodes)
