"""A picture of one episode: one frame's point cloud from above and from the side (real points, in their
recorded colours, with the task's crop box) and the episode's actions over time, as a PNG."""

from __future__ import annotations

import h5py
import numpy as np

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.data.h5io import DataError, EpisodeRef, list_episodes, open_group
from brs_jax.data.lowdim import read_lowdim


def show_episode(
    path: str, out_png: str, *, episode: int = 0, frame: int = 0, task_spec: layout.TaskSpec | None = None
) -> str:
    """Write the PNG for episode number ``episode`` (0-based, file order) of ``path`` at step ``frame``."""
    from brs_jax.figures import pyplot, save_figure

    plt = pyplot()

    refs = list_episodes(path)
    if not 0 <= episode < len(refs):
        raise DataError(f"{path}: episode {episode} does not exist (the file has {len(refs)})")
    ref: EpisodeRef = refs[episode]
    if not 0 <= frame < ref.length:
        raise DataError(f"{ref.name}: frame {frame} outside [0, {ref.length})")
    low = read_lowdim(ref)
    with h5py.File(ref.path, "r") as f:
        g = open_group(f, ref)
        cloud = None
        if keys.PCD_XYZ in g:
            mask = g[keys.PCD_MASK][frame].astype(bool)
            cloud = g[keys.PCD_XYZ][frame][mask], g[keys.PCD_RGB][frame][mask]

    fig = plt.figure(figsize=(15, 9), dpi=90)
    grid = fig.add_gridspec(3, 10)
    t = np.arange(ref.length) / layout.POLICY_HZ
    views = (("top view (x forward, y left)", 0, 1), ("side view (x forward, z up)", 0, 2))
    for col, (title, a, b) in enumerate(views):
        ax = fig.add_subplot(grid[:2, 5 * col : 5 * col + 5])
        if cloud is not None:
            xyz, rgb = cloud
            ax.scatter(xyz[:, a], xyz[:, b], c=rgb.astype(np.float32) / 255.0, s=2, linewidths=0)
            title += f": {len(xyz)} points"
        elif low.goal is not None:
            ax.plot(low.goal[:, a % low.goal.shape[1]], low.goal[:, b % low.goal.shape[1]], ".-", ms=3)
            ax.plot(*low.goal[frame, [a % low.goal.shape[1], b % low.goal.shape[1]]], "r*", ms=12)
            title = f"goal over the episode ({title.split(' (')[0]})"
        if task_spec is not None and cloud is not None:
            lo, hi = task_spec.pcd_xyz_min, task_spec.pcd_xyz_max
            ax.add_patch(
                plt.Rectangle((lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b], fill=False, ls="--", ec="k")
            )
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("xyz"[a] + " (m)")
        ax.set_ylabel("xyz"[b] + " (m)")
        ax.set_title(f"{title} — step {frame}")
    parts = (
        ("mobile_base", "m/s, rad/s"),
        ("torso", "rad"),
        ("left_arm", "rad"),
        ("right_arm", "rad"),
        ("grippers", "stroke, mm"),
    )
    for col, (part, unit) in enumerate(parts):
        ax = fig.add_subplot(grid[2, 2 * col : 2 * col + 2])
        if part == "grippers":
            for side in keys.GRIPPER_SIDES:
                ax.plot(t, low.action[side], lw=1, label=side)
        else:
            ax.plot(t, low.action[part], lw=1, label=("v_x", "v_y", "ω_z") if part == "mobile_base" else None)
        if part in ("mobile_base", "grippers"):
            ax.legend(fontsize=7, loc="upper right")
        ax.axvline(frame / layout.POLICY_HZ, color="r", lw=0.8)
        ax.set_title(f"action/{part} ({unit})", fontsize=9)
        ax.set_xlabel("time (s)")
    fig.suptitle(f"{ref.name} — {ref.length} steps ({ref.length / layout.POLICY_HZ:.1f} s)")
    fig.tight_layout()
    save_figure(fig, out_png, dpi=fig.dpi, tight=False)
    return out_png
