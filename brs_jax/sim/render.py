"""Offscreen rendering on the CPU: videos of simulated episodes (MP4 or GIF) and point-cloud pictures (PNG).

MuJoCo renders through EGL (Mesa's software rasteriser on a machine without a GPU; ``brs_jax.sim`` sets
``MUJOCO_GL=egl`` unless it is set, e.g. to ``osmesa``). Frames come from host copies of MJX states: the per-episode model fields
(e.g. a box's size) are applied to the native model before each frame, so the picture is what was simulated.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import mujoco
import numpy as np
from mujoco import mjx

from brs_jax import layout


def _use_headless_gl() -> None:
    """Without a display, make sure MuJoCo renders through EGL even if it was imported before MUJOCO_GL
    was set (it then picked GLFW, which needs an X server)."""
    from mujoco.rendering.classic import gl_context

    backend = getattr(gl_context, "GLContext", None)
    if os.environ.get("DISPLAY") or backend is None or not backend.__module__.startswith("mujoco.glfw"):
        return
    from mujoco import egl

    gl_context.GLContext = egl.GLContext


def _unbatch(tree: Any, index: int | None) -> Any:
    return tree if index is None else jax.tree.map(lambda x: x[index], tree)


def load_state(
    env: Any, model: mujoco.MjModel, data: mujoco.MjData, state: Any, index: int | None = None
) -> None:
    """Put ``state`` (environment ``index`` of a batched one) into a native copy of ``env``'s model and data:
    the per-episode model fields (e.g. a box's size) first, then the physics state and ``mj_forward``."""
    state = jax.device_get(_unbatch(state, index))
    m_env = env.episode_model(state.info["task"])
    for name in ("geom_size", "body_inertia", "eq_data"):
        getattr(model, name)[:] = np.asarray(getattr(m_env, name))
    mjx.get_data_into(data, model, state.data)
    mujoco.mj_forward(model, data)


class EpisodeRenderer:
    """Renders states of one environment of ``env`` with a camera that follows the robot's base.

    ``camera``: (distance, azimuth relative to the robot's heading, elevation) in metres and degrees around the
    look-at point, which is the base position plus ``lookat_offset`` (robot frame). Defaults: the task's
    ``render_camera``.
    """

    def __init__(
        self,
        env: Any,
        width: int = 480,
        height: int = 360,
        camera: tuple[float, float, float] | None = None,
        lookat_offset: tuple[float, float, float] | None = None,
    ) -> None:
        self.env = getattr(env, "unwrapped", env)
        camera = camera or self.env.render_camera[0]
        lookat_offset = lookat_offset or self.env.render_camera[1]
        self.model = copy.deepcopy(self.env.mj_model)  # per-episode fields are written into this copy
        self.model.vis.global_.offwidth = max(width, self.model.vis.global_.offwidth)
        self.model.vis.global_.offheight = max(height, self.model.vis.global_.offheight)
        self.data = mujoco.MjData(self.model)
        _use_headless_gl()
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.cam = mujoco.MjvCamera()
        self.cam.distance, self.azimuth, self.cam.elevation = camera
        self.lookat_offset = np.asarray(lookat_offset)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = [1, 1, 1, 1, 0, 0]  # scene, robot, robot details, markers

    def frame(self, state: Any, index: int | None = None) -> np.ndarray:
        """(H, W, 3) uint8 picture of ``state`` (environment ``index`` of a batched state)."""
        load_state(self.env, self.model, self.data, state, index)
        base = self.data.site("base_link").xpos
        yaw = float(self.data.qpos[self.env.base_qadr[2]])
        c, s = np.cos(yaw), np.sin(yaw)
        off = self.lookat_offset
        self.cam.lookat[:] = base + np.array(
            [c * off[0] - s * off[1], s * off[0] + c * off[1], off[2] - base[2]]
        )
        self.cam.azimuth = np.degrees(yaw) + self.azimuth
        self.renderer.update_scene(self.data, camera=self.cam, scene_option=self._option)
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = layout.POLICY_HZ) -> Path:
    """Write frames as MP4 (H.264, needs ``imageio-ffmpeg``) or GIF (by the file's suffix)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
    elif path.suffix.lower() == ".mp4":
        imageio.mimsave(path, list(frames), fps=fps, codec="libx264", quality=6, macro_block_size=8)
    else:
        raise ValueError(f"{path}: video suffix must be .mp4 or .gif")
    return path


def pointcloud_png(
    obs: dict[str, Any], path: str | os.PathLike, title: str = "", index: int | None = None
) -> Path:
    """Top and side views of an observation's point cloud (base-COM frame), points in their colors."""
    from brs_jax.figures import pyplot, save_figure

    plt = pyplot()

    obs = jax.device_get(_unbatch(obs, index))
    mask = np.asarray(obs[layout.POINTCLOUD_MASK], bool)
    xyz = np.asarray(obs[layout.POINTCLOUD_XYZ])[mask]
    rgb = np.asarray(obs[layout.POINTCLOUD_RGB])[mask] / 255.0
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, (i, j), name in zip(axes, ((0, 1), (0, 2)), ("top (x, y)", "side (x, z)")):
        ax.scatter(xyz[:, i], xyz[:, j], c=rgb, s=3, linewidths=0)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("yz"[j - 1] + " [m]")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"{mask.sum()} points, base-COM frame")
    return save_figure(fig, path, dpi=90)


def render_expert_episode(
    task: str,
    out: str | os.PathLike,
    *,
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    stride: int = 1,
    overrides: Sequence[str] = (),
    pointcloud_png_path: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Run the task's expert for one episode and write its video (every ``stride``-th policy step)."""
    from brs_jax import config
    from brs_jax.sim import collect, registry

    cfg = config.apply_overrides(registry.default_config(task), overrides)
    env = registry.make(task, cfg)
    runner = collect.ExpertRunner.build(env)
    ro, states = runner.run(np.array([seed]), keep_states=True)
    renderer = EpisodeRenderer(env, width, height)
    frames = [renderer.frame(s, 0) for s in states[::stride]]
    renderer.close()
    write_video(frames, out, fps=max(1, layout.POLICY_HZ // stride))
    n = int(ro.lengths()[0])
    if pointcloud_png_path is not None and layout.POINTCLOUD_XYZ in ro.obs:
        t = n // 2
        obs = {k: v[t, 0] for k, v in ro.obs.items()}
        pointcloud_png(
            obs, pointcloud_png_path, title=f"{task}, seed {seed}, step {t}: fused head + wrist cloud"
        )
    return {"task": task, "seed": seed, "steps": n, "success": bool(ro.metrics["success"][n - 1, 0] > 0)}


def main(argv: Sequence[str] | None = None) -> int:
    import argparse
    import json

    p = argparse.ArgumentParser(
        prog="python -m brs_jax.sim.render",
        description="Render one scripted-expert episode of a simulated task to an MP4 or GIF video.",
    )
    from brs_jax.sim import registry

    p.add_argument("--task", required=True, choices=sorted(registry.TASKS), help="simulated task")
    p.add_argument("--out", required=True, help="video file, .mp4 or .gif")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--width", type=int, default=320, help="frame width (pixels)")
    p.add_argument("--height", type=int, default=240, help="frame height (pixels)")
    p.add_argument("--stride", type=int, default=1, help="render every n-th policy step (smaller files)")
    p.add_argument("--pointcloud-png", default=None, help="also write the mid-episode point cloud as a PNG")
    p.add_argument("overrides", nargs="*", metavar="path=value", help="task config overrides")
    args = p.parse_args(argv)
    from brs_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    info = render_expert_episode(
        args.task, args.out, seed=args.seed, width=args.width, height=args.height, stride=args.stride,
        overrides=args.overrides, pointcloud_png_path=args.pointcloud_png,
    )  # fmt: skip
    print(json.dumps({**info, "video": str(args.out)}))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
