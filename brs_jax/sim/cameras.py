"""The R1's three ZED cameras as rendered RGB-D images, their ZED-driver point clouds, and the sim↔real check
of the point-cloud fusion (``brs_jax.hw.pcd_fusion``).

:class:`ZedCameras` renders planar depth (metres, along the optical axis, as the ZED reports it) and RGB of the
head ZED 2 and the wrist ZED Minis with MuJoCo's offscreen renderer, from the same sites, fields of view and
depth ranges as the ray-cast point cloud (``pointcloud.CameraSpec``). The pinhole intrinsics put pixel
centres on the ray-caster's grid (:meth:`Intrinsics.of`), so that a W × H image and a W × H ray grid sample
the same directions. :func:`zed_messages` unprojects the images into what the ZED driver publishes on
``…/point_cloud/cloud_registered``: an organized ``PointCloud2`` in the camera's ROS body frame (x forward,
z up), NaN where nothing is in range, colour bytes B, G, R, A.

The check (:func:`sim_real_check`) runs those three messages and the robot's joint positions through the
fusion exactly as on the robot (forward kinematics from the joint positions, base-COM frame, crop, N points)
and compares the result with the simulator's own ray-cast cloud of the same state: Chamfer distance per
camera and fused, and colour error. ``shading="flat"`` renders unlit, untextured colours (the ray-caster's
flat geom colours), so that any colour difference is a pipeline error; ``"lit"`` keeps the scene's lights and
textures, a ZED-like picture, whose colour error measures what the ray-caster leaves out.

Rendering sees what the rays see: geom groups 0–1, without the body each camera's rays start in.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import jax
import mujoco
import numpy as np
from mujoco import mjx

from brs_jax import layout
from brs_jax.hw import pcd_fusion
from brs_jax.hw import ros_msgs as msgs
from brs_jax.sim import r1, render
from brs_jax.sim.pointcloud import RAY_GROUPS, CameraSpec

Shading = Literal["flat", "lit"]
_HIDDEN_GROUP = 5  # a geom group neither the renderer's options nor the rays show


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera in pixels (pixel centres at integer u, v; u right, v down) and its depth range (m)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float

    @classmethod
    def of(cls, cam: CameraSpec, width: int | None = None, height: int | None = None) -> Intrinsics:
        """``cam``'s field of view spanned by the outermost pixel centres, as ``pointcloud.ray_directions``."""
        w, h = width or cam.width, height or cam.height
        fx = (w - 1) / (2.0 * np.tan(np.radians(cam.hfov) / 2))
        fy = (h - 1) / (2.0 * np.tan(np.radians(cam.vfov) / 2))
        return cls(w, h, float(fx), float(fy), (w - 1) / 2.0, (h - 1) / 2.0, cam.near, cam.far)

    def unproject(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) planar depth → (H, W, 3) float32 points in the camera's ROS body frame (x forward, y left,
        z up), NaN outside [near, far] (the ZED's invalid points)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        z = np.where((depth >= self.near) & (depth <= self.far), depth, np.nan)
        return np.stack([z, -(u - self.cx) / self.fx * z, -(v - self.cy) / self.fy * z], axis=-1).astype(
            np.float32
        )


class ZedCameras:
    """Offscreen RGB-D renders of the cameras of ``env`` (an ``R1Env``; default: its point-cloud config's
    cameras, keyed ``head``, ``left_wrist``, ``right_wrist``), at each camera's own resolution or ``size``."""

    def __init__(
        self,
        env: Any,
        cameras: Sequence[CameraSpec] | None = None,
        *,
        size: Mapping[str, tuple[int, int]] | None = None,
        shading: Shading = "flat",
    ) -> None:
        self.env = getattr(env, "unwrapped", env)
        cameras = tuple(cameras or self.env.config.pointcloud.cameras)
        if len(cameras) != len(msgs.ZED_CAMERAS):
            raise ValueError(
                f"ZedCameras needs {len(msgs.ZED_CAMERAS)} cameras {msgs.ZED_CAMERAS}, got {len(cameras)}"
            )
        self.cameras = dict(zip(msgs.ZED_CAMERAS, cameras))
        size = size or {}
        self.intrinsics = {
            k: Intrinsics.of(c, *size.get(k, (c.width, c.height))) for k, c in self.cameras.items()
        }
        self.model = copy.deepcopy(self.env.mj_model)
        m = self.model
        m.vis.quality.offsamples = 0  # one sample per pixel centre, as one ray per pixel: no blended edges
        # Round geoms are drawn as polygons: 128 slices keep the chord error ≤ 0.03 % of a radius (28 slices:
        # 0.6 %, half a millimetre on the torso's capsule). The near plane sits well inside the ZED's range,
        # so that a finger 5 cm from a wrist camera hides what is behind it, as it does for the real camera.
        m.vis.quality.numslices = max(m.vis.quality.numslices, 128)
        m.vis.map.znear = 0.01 / m.stat.extent
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, *(i.width for i in self.intrinsics.values()))
        m.vis.global_.offheight = max(m.vis.global_.offheight, *(i.height for i in self.intrinsics.values()))
        if shading == "flat":  # ambient light 1 only: a pixel shows its material's colour
            m.light_active[:] = 0
            m.vis.headlight.ambient[:] = 1.0
            m.vis.headlight.diffuse[:] = 0.0
            m.vis.headlight.specular[:] = 0.0
            for name in ("mat_specular", "mat_reflectance", "mat_emission", "mat_shininess"):
                getattr(m, name)[:] = 0.0
            m.mat_texid[:] = -1
        elif shading != "lit":
            raise ValueError(f"shading must be 'flat' or 'lit', got {shading!r}")
        self.shading = shading
        self.data = mujoco.MjData(m)
        self._groups = np.array(m.geom_group)
        self._sites = {k: m.site(c.site).id for k, c in self.cameras.items()}
        self._own = {k: m.body(c.exclude_body).id if c.exclude_body else -1 for k, c in self.cameras.items()}
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = [int(v) for v in RAY_GROUPS]
        render._use_headless_gl()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        for i in self.intrinsics.values():
            if (i.height, i.width) not in self._renderers:
                self._renderers[(i.height, i.width)] = mujoco.Renderer(m, i.height, i.width)

    def _aim(self, scene: mujoco.MjvScene, cam: str) -> None:
        """Point the scene's (stereo pair of) GL cameras along the camera site with its intrinsics."""
        intr, sid = self.intrinsics[cam], self._sites[cam]
        rot = self.data.site_xmat[sid].reshape(3, 3)
        for gl in scene.camera:
            near = gl.frustum_near
            gl.pos[:] = self.data.site_xpos[sid]
            gl.forward[:] = rot[:, 0]
            gl.up[:] = rot[:, 2]
            gl.orthographic = 0
            gl.frustum_center = 0.0
            gl.frustum_width = near * (intr.width / 2) / intr.fx
            gl.frustum_top = near * (intr.height / 2) / intr.fy
            gl.frustum_bottom = -gl.frustum_top

    def _pass(self, renderer: mujoco.Renderer, cam: str) -> np.ndarray:
        renderer.update_scene(self.data, scene_option=self._option)
        if self.shading == "flat":
            for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE"):
                renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._aim(renderer.scene, cam)
        return renderer.render().copy()

    def render(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 m) of each camera for the state in :attr:`data`."""
        out = {}
        for cam, intr in self.intrinsics.items():
            r = self._renderers[(intr.height, intr.width)]
            own = self.model.geom_bodyid == self._own[cam]
            self.model.geom_group[own] = _HIDDEN_GROUP
            try:
                rgb = self._pass(r, cam)
                r.enable_depth_rendering()
                depth = self._pass(r, cam).astype(np.float32)
                r.disable_depth_rendering()
            finally:
                self.model.geom_group[:] = self._groups
            out[cam] = (rgb, depth)
        return out

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def zed_messages(
    images: Mapping[str, tuple[np.ndarray, np.ndarray]], intrinsics: Mapping[str, Intrinsics], t: float
) -> dict[str, dict[str, Any]]:
    """The ZED driver's ``point_cloud/cloud_registered`` message of each camera (organized H × W, body
    frame, NaN where invalid, BGRA colour bytes), as rosbridge delivers them."""
    return {
        cam: msgs.pointcloud2(
            intrinsics[cam].unproject(depth), rgb, t, frame_id=msgs.ZED_FRAME[cam], alpha=255
        )
        for cam, (rgb, depth) in images.items()
    }


def joint_positions(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
    """What HDAS reports of the simulated robot: torso (4,), left and right arm (6,) positions (rad)."""
    groups = {"torso": r1.TORSO_JOINTS, "left_arm": r1.LEFT_ARM_JOINTS, "right_arm": r1.RIGHT_ARM_JOINTS}
    return {g: np.array([data.qpos[model.joint(j).qposadr[0]] for j in js]) for g, js in groups.items()}


def _nearest(a: np.ndarray, b: np.ndarray, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """For each point of ``a`` (n, 3): the distance to the nearest point of ``b`` (m, 3) and its index."""
    dist, idx = np.empty(len(a)), np.empty(len(a), np.int64)
    b64 = b.astype(np.float64)
    bb = np.sum(b64**2, axis=1)
    for s in range(0, len(a), chunk):
        x = a[s : s + chunk].astype(np.float64)
        d2 = np.sum(x**2, axis=1)[:, None] - 2.0 * x @ b64.T + bb[None, :]
        idx[s : s + chunk] = np.argmin(d2, axis=1)
        dist[s : s + chunk] = np.sqrt(
            np.maximum(np.take_along_axis(d2, idx[s : s + chunk, None], 1)[:, 0], 0.0)
        )
    return dist, idx


def cloud_errors(
    xyz: np.ndarray, rgb: np.ndarray, ref_xyz: np.ndarray, ref_rgb: np.ndarray
) -> dict[str, float | int]:
    """Chamfer distance (mm: the mean of both directions' mean nearest-neighbour distances), its 95th
    percentile, the share of points farther than 5 mm from the other cloud, and the colour error (mean
    absolute difference per channel, 0–255, against the nearest reference point)."""
    if len(xyz) == 0 or len(ref_xyz) == 0:
        raise ValueError(f"cloud_errors needs two non-empty clouds, got {len(xyz)} and {len(ref_xyz)} points")
    d_ab, nearest = _nearest(xyz, ref_xyz)
    d_ba, _ = _nearest(ref_xyz, xyz)
    both = np.concatenate([d_ab, d_ba])
    colour = np.abs(rgb.astype(np.int32) - ref_rgb[nearest].astype(np.int32))
    return {
        "points": len(xyz),
        "ref_points": len(ref_xyz),
        "chamfer_mm": round(float(1e3 * 0.5 * (d_ab.mean() + d_ba.mean())), 4),
        "p95_mm": round(1e3 * float(np.percentile(both, 95)), 4),
        "far_share": round(float(np.mean(both > 5e-3)), 5),
        "colour_mae": round(float(colour.mean()), 3),
    }


@functools.partial(jax.jit, static_argnums=0)
def _ray_cast_jit(env: Any, mx: mjx.Model, dx: mjx.Data, key: jax.Array) -> tuple:
    xyz, rgb, valid = env.sensor.world_points(mx, dx, key)
    return env.to_base_com(dx, xyz), rgb, valid, env.sensor(mx, dx, key)


def _ray_cast(env: Any, m: mujoco.MjModel, data: mujoco.MjData, key: jax.Array) -> tuple[dict, tuple]:
    """The simulator's own clouds of this state: per camera (base-COM xyz, rgb of the valid rays, uncropped)
    and the observation's fused cloud (cropped, its N slots' valid points)."""
    xyz, rgb, valid, obs = jax.device_get(_ray_cast_jit(env, mjx.put_model(m), mjx.put_data(m, data), key))
    per_cam, start = {}, 0
    for cam, spec in zip(msgs.ZED_CAMERAS, env.sensor.cameras):
        sl = slice(start, start + spec.width * spec.height)
        per_cam[cam] = (xyz[sl][valid[sl]], rgb[sl][valid[sl]])
        start = sl.stop
    mask = np.asarray(obs[layout.POINTCLOUD_MASK], bool)
    return per_cam, (
        np.asarray(obs[layout.POINTCLOUD_XYZ])[mask],
        np.asarray(obs[layout.POINTCLOUD_RGB])[mask],
    )


def sim_real_check(
    env: Any,
    cameras: ZedCameras,
    *,
    seed: int = 0,
    downsample: Literal["random", "fps"] = "random",
) -> dict[str, Any]:
    """Render the state in ``cameras.data``, publish it as the ZED driver would, fuse it as on the robot and
    compare with the simulator's ray-cast clouds of the same state (see the module docstring).

    Returns ``{"cameras": {cam: errors in the base-COM frame, uncropped}, "fused": errors of the fused clouds
    (crop and N of the task)}`` with :func:`cloud_errors`' fields.
    """
    env = getattr(env, "unwrapped", env)
    m, data = cameras.model, cameras.data
    per_cam_ref, fused_ref = _ray_cast(env, m, data, jax.random.key(seed))
    images = cameras.render()
    messages = zed_messages(images, cameras.intrinsics, float(data.time))
    views = {cam: msgs.PointCloud2View(msg) for cam, msg in messages.items()}
    q = joint_positions(m, data)
    poses = pcd_fusion.camera_poses(q["torso"], q["left_arm"], q["right_arm"])
    out: dict[str, Any] = {"cameras": {}}
    for cam, view in views.items():
        xyz, rgb = view.points()
        keep = np.isfinite(xyz).all(axis=-1)
        moved = pcd_fusion.transform_points(xyz[keep], poses[cam])
        out["cameras"][cam] = cloud_errors(moved, rgb[keep], *per_cam_ref[cam])
    spec = env.task_spec
    cfg = pcd_fusion.FusionConfig.from_task(spec, num_points=env.sensor.cfg.num_points, downsample=downsample)
    fused = pcd_fusion.fuse(views, poses, cfg, np.random.default_rng(seed))
    out["fused"] = cloud_errors(fused.xyz, fused.rgb, *fused_ref)
    out["shading"] = cameras.shading
    out["resolution"] = {cam: [i.width, i.height] for cam, i in cameras.intrinsics.items()}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    import argparse
    import json
    import time

    from brs_jax.compile_cache import enable_compilation_cache
    from brs_jax.sim import collect, registry

    p = argparse.ArgumentParser(
        prog="python -m brs_jax.sim.cameras",
        description="The sim<->real check of the point-cloud fusion on states of a scripted-expert episode: "
        "one JSON line per state and shading (Chamfer distance in mm per camera and fused, colour error).",
    )
    p.add_argument("--task", default="put_box_on_shelf", help="a point-cloud task of brs_jax.sim.TASKS")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--steps", type=int, nargs="+", default=[0, 40, 80, 120], help="policy steps to check")
    p.add_argument("--shading", nargs="+", choices=("flat", "lit"), default=["flat", "lit"])
    p.add_argument("--zed-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="render every camera at this size (the ZED driver's 168 x 94) instead of the ray grid's")  # fmt: skip
    args = p.parse_args(argv)
    enable_compilation_cache()
    env = registry.make(args.task)
    runner = collect.ExpertRunner.build(env)
    _, states = runner.run(np.array([args.seed]), max_steps=max(args.steps) + 1, keep_states=True)
    size = None if args.zed_size is None else dict.fromkeys(msgs.ZED_CAMERAS, tuple(args.zed_size))
    for shading in args.shading:
        cams = ZedCameras(env, size=size, shading=shading)
        for step in args.steps:
            render.load_state(env, cams.model, cams.data, states[min(step, len(states) - 1)], 0)
            t0 = time.perf_counter()
            cams.render()
            render_ms = 1e3 * (time.perf_counter() - t0)
            out = sim_real_check(env, cams, seed=args.seed)
            print(
                json.dumps(
                    {
                        "task": args.task,
                        "seed": args.seed,
                        "step": step,
                        "render_ms": round(render_ms, 1),
                        **out,
                    }
                )
            )
        cams.close()
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
