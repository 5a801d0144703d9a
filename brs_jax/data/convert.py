"""Raw recordings → a merged training file, as the reference's ``scripts/post_process.py`` and
``scripts/merge_data_files.py`` do (brs-algo; ``wbvima_spec.md`` a.1/a.4, ``hardware_spec.md`` f).

Per recording (one ``demo_i`` each, in the order given):

* ``obs/odom/base_velocity`` = the T265 velocities rotated into the base frame with the small-value zeroing
  (``lowdim.odom_to_base_velocity``); the raw ``obs/odom/*`` streams are kept beside it;
* ``obs/link_poses/{left_eef,right_eef,head}``: the recording's own (brs-jax's recorder and post_process.py
  write them), else computed from the joint positions with the reference's FK
  (:func:`brs_jax.r1_kinematics.link_poses`: base-COM frame, position + quaternion xyzw, (T, 7) float64);
* point clouds, gripper strokes, joint states, actions, camera streams: copied as recorded. Like the
  reference's post-processing, clouds are neither cropped nor downsampled here: the loaders crop to the task
  box and subsample when reading (``keep_images=False`` drops ``obs/rgb`` and ``obs/depth``);
* the recording's root attributes become the demo's attributes; the file gets ``num_demos``, ``merging_time``,
  ``merged_data_files`` (basenames), ``brs_jax_task_spec`` and ``brs_jax_postprocess`` (what was done).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

from tqdm import tqdm

from brs_jax import layout, r1_kinematics
from brs_jax.data import keys
from brs_jax.data.h5io import DataError, Episode, list_episodes, read_attrs, read_episode, write_training_file
from brs_jax.data.lowdim import odom_to_base_velocity
from brs_jax.data.taskspec import task_spec_to_json
from brs_jax.data.verify import raise_on_errors, verify_files


def postprocess_recording(episode: Episode, *, keep_images: bool = True) -> Episode:
    """One recording's datasets (flat dict) → the training-layout episode (see the module docstring)."""
    out: Episode = {}
    for k, v in episode.items():
        if not keep_images and (k.startswith("obs/rgb/") or k.startswith("obs/depth/")):
            continue
        out[k] = v
    if keys.ODOM_LINEAR_VELOCITY in episode and keys.ODOM_ANGULAR_VELOCITY in episode:
        out[keys.ODOM_BASE_VELOCITY] = odom_to_base_velocity(
            episode[keys.ODOM_LINEAR_VELOCITY], episode[keys.ODOM_ANGULAR_VELOCITY]
        )
    if not all(keys.link_pose(n) in episode for n in keys.LINK_POSE_NAMES):
        poses = r1_kinematics.link_poses(
            {g: episode[keys.joint_state(g)] for g in r1_kinematics.JOINT_GROUPS}
        )
        out.update({keys.link_pose(n): poses[n] for n in keys.LINK_POSE_NAMES})
    return out


def convert_recordings(
    paths: Sequence[str],
    out_path: str,
    *,
    task_spec: layout.TaskSpec,
    keep_images: bool = True,
    progress: bool = True,
) -> int:
    """Post-process recordings (files, in this order) into one training file at ``out_path`` (atomic), for
    ``task_spec`` (stored as its attribute). Every input is verified first; returns the number of episodes."""
    raise_on_errors(verify_files(list(paths)), "recordings")
    episodes, demo_attrs = [], []
    for path in tqdm(paths, desc="convert", unit="recording", disable=not progress):
        refs = list_episodes(path)
        if refs[0].layout != keys.RECORDING:
            raise DataError(
                f"{path}: is a {refs[0].layout} file, not a recording; only recordings are converted"
            )
        episodes.append(postprocess_recording(read_episode(refs[0]), keep_images=keep_images))
        demo_attrs.append(read_attrs(path))
    postprocess = {
        "source": "brs_jax.data.convert",
        "point_cloud": "as recorded (cropped to the task box and subsampled when loaded)",
        "odom": "T265 velocities rotated into the base frame, |v_xy| <= 1e-2 and |w_z| <= 5e-3 zeroed",
        "link_poses": "as recorded, else brs_jax.r1_kinematics.link_poses (post_process.py's FK)",
        "keep_images": keep_images,
    }
    file_attrs = {
        keys.ATTR_MERGED_DATA_FILES: [os.path.basename(p) for p in paths],
        keys.ATTR_TASK_SPEC: task_spec_to_json(task_spec),
        keys.ATTR_POSTPROCESS: json.dumps(postprocess),
    }
    write_training_file(out_path, episodes, file_attrs=file_attrs, demo_attrs=demo_attrs)
    return len(episodes)
