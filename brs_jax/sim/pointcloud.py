"""The R1's fused, colored egocentric point cloud, simulated with MJX ray casting.

Each camera (ZED 2 head, ZED Mini wrists; ``hardware_spec.md`` e) casts a regular grid of rays from its ROS
body frame (``*_left_camera_frame``: x forward, z up) over its field of view. A ray that hits a geom within
the camera's depth range gives a point with the geom's color; the points of all cameras are put in the
base-COM frame, cropped to the task's box with the shared ``pointcloud_ops.crop_mask`` and, when more rays than
``num_points`` were cast, downsampled with the shared samplers. Rays see the first surface, so occlusion
is exact for the primitive geometry; depth is the ZED's (along the optical axis), clipped at the real
ranges; colors are flat (no texture or lighting); optional Gaussian depth noise.

The result follows the recorded layout: (N, 3) float32 metres, (N, 3) uint8, (N,) bool mask, with the
slots of missed or cropped rays zeroed and masked out (the Jetson node's output has at most N points).

Camera images (opt-in, ``PointCloudConfig.rgb_cameras``): a camera's ray grid is a pinhole image, one ray
through each pixel centre (the intrinsics of ``cameras.Intrinsics.of``), so its W × H image is the same cast
read as pixels: the first surface's flat colour, black where a ray hits nothing. Images cost no extra
rays; ``rgb/<camera>`` (H, W, 3) uint8 joins the observation, and the cloud stays bit-identical.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from brs_jax import layout, pointcloud_ops
from brs_jax.sim import r1

# Geom groups rays can hit: the scene (0) and the robot's links (1); not drawn-only details (2) or markers (3+).
RAY_GROUPS = (True, True, False, False, False, False)


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A depth camera as a ray grid. Fields of view in degrees; depth range in metres."""

    site: str
    width: int
    height: int
    hfov: float
    vfov: float
    near: float
    far: float
    # Bodies whose geoms the camera does not see (its own housing, which the ray starts inside).
    exclude_body: str = ""


def default_cameras(
    head: tuple[int, int] = (64, 40), wrist: tuple[int, int] = (32, 24)
) -> tuple[CameraSpec, ...]:
    """Head ZED 2 (110° × 70°, 0.2–3.0 m) and the two ZED Minis (90° × 60°, 0.1–1.0 m)."""
    return (
        CameraSpec(r1.HEAD_CAMERA, *head, 110.0, 70.0, 0.2, 3.0, "torso_link4"),
        CameraSpec(r1.WRIST_CAMERAS["left"], *wrist, 90.0, 60.0, 0.1, 1.0, "left_arm_link6"),
        CameraSpec(r1.WRIST_CAMERAS["right"], *wrist, 90.0, 60.0, 0.1, 1.0, "right_arm_link6"),
    )


@dataclasses.dataclass(frozen=True)
class PointCloudConfig:
    head_rays: tuple[int, int] = (64, 40)  # (width, height) of the head camera's ray grid
    wrist_rays: tuple[int, int] = (32, 24)
    num_points: int = 4096  # N of the observation (the reference's 4096)
    downsample: Literal["random", "fps"] = "random"  # only used when more rays than num_points
    depth_noise: float = 0.0  # std of Gaussian noise on each ray's distance (m)
    # Cameras (of layout.CAMERAS) whose image of the ray grid is observed as rgb/<camera>; () = none.
    rgb_cameras: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = [c for c in self.rgb_cameras if c not in layout.CAMERAS]
        if unknown or len(set(self.rgb_cameras)) != len(self.rgb_cameras):
            raise ValueError(
                f"PointCloudConfig.rgb_cameras={self.rgb_cameras}: expected distinct names of {layout.CAMERAS}"
            )

    @property
    def cameras(self) -> tuple[CameraSpec, ...]:
        """The cameras in the order of ``layout.CAMERAS``."""
        return default_cameras(self.head_rays, self.wrist_rays)

    @property
    def num_rays(self) -> int:
        return sum(c.width * c.height for c in self.cameras)


def ray_directions(cam: CameraSpec) -> np.ndarray:
    """(H*W, 3) unit ray directions in the camera's body frame (x forward, y left, z up), row-major from the
    top-left pixel, spaced evenly on the image plane like a pinhole camera's pixels."""
    tu = np.tan(np.radians(cam.hfov) / 2) * np.linspace(1.0, -1.0, cam.width)  # +y is left in the image
    tv = np.tan(np.radians(cam.vfov) / 2) * np.linspace(1.0, -1.0, cam.height)  # +z is up
    u, v = np.meshgrid(tu, tv)
    d = np.stack([np.ones_like(u), u, v], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


class PointCloudSensor:
    """Ray-cast point clouds of one compiled model. ``__call__`` is pure and jittable (per environment)."""

    def __init__(
        self, model: mujoco.MjModel, cfg: PointCloudConfig, xyz_min: np.ndarray, xyz_max: np.ndarray
    ):
        self.cfg = cfg
        self.xyz_min = np.asarray(xyz_min, np.float32)
        self.xyz_max = np.asarray(xyz_max, np.float32)
        self.cameras = cfg.cameras
        self.dirs = [ray_directions(c) for c in self.cameras]
        self.sites = [model.site(c.site).id for c in self.cameras]
        self.exclude = [model.body(c.exclude_body).id if c.exclude_body else -1 for c in self.cameras]
        rgba = np.array(model.geom_rgba)
        has_mat = model.geom_matid >= 0
        rgba[has_mat] = model.mat_rgba[model.geom_matid[has_mat]]
        self.geom_rgb = np.clip(np.round(rgba[:, :3] * 255), 0, 255).astype(np.uint8)
        self.base_site = model.site("base_link").id

    def _cast(self, m: mjx.Model, d: mjx.Data) -> list[tuple[jax.Array, jax.Array, jax.Array, jax.Array]]:
        """Per camera: the ray origin (3,), world ray directions (H*W, 3), hit distances and geoms (H*W,)."""
        out = []
        for dirs, site, excl in zip(self.dirs, self.sites, self.exclude):
            origin = d.site_xpos[site]
            rot = d.site_xmat[site].reshape(3, 3)
            world_dirs = jnp.asarray(dirs) @ rot.T
            dist, geom = jax.vmap(lambda v, o=origin, e=excl: mjx.ray(m, d, o, v, RAY_GROUPS, True, e))(
                world_dirs
            )
            out.append((origin, world_dirs, dist, geom))
        return out

    def world_points(
        self, m: mjx.Model, d: mjx.Data, rng: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """All cameras' hits in the world frame: xyz (M, 3), rgb (M, 3) uint8, valid (M,) bool."""
        return self._points(self._cast(m, d), rng)

    def _points(
        self, cast: list[tuple[jax.Array, ...]], rng: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        xyzs, rgbs, valids = [], [], []
        keys = jax.random.split(rng, len(self.cameras))
        for cam, dirs, (origin, world_dirs, dist, geom), key in zip(self.cameras, self.dirs, cast, keys):
            if self.cfg.depth_noise > 0:
                dist = dist + self.cfg.depth_noise * jax.random.normal(key, dist.shape)
            depth = dist * jnp.asarray(dirs[:, 0])  # along the optical axis, as the ZED reports it
            valid = (geom >= 0) & (depth >= cam.near) & (depth <= cam.far)
            xyzs.append(origin + dist[:, None] * world_dirs)
            rgbs.append(jnp.asarray(self.geom_rgb)[jnp.maximum(geom, 0)])
            valids.append(valid)
        return jnp.concatenate(xyzs), jnp.concatenate(rgbs), jnp.concatenate(valids)

    def _images(self, cast: list[tuple[jax.Array, ...]]) -> dict[str, jax.Array]:
        """``rgb/<camera>`` (H, W, 3) uint8 of the configured cameras: each pixel the colour of the first
        surface its ray hits (at any distance, as a camera sees), black where it hits nothing."""
        out = {}
        for name, cam, (_, _, _, geom) in zip(layout.CAMERAS, self.cameras, cast):
            if name in self.cfg.rgb_cameras:
                rgb = jnp.where((geom >= 0)[:, None], jnp.asarray(self.geom_rgb)[jnp.maximum(geom, 0)], 0)
                out[layout.rgb_key(name)] = rgb.astype(jnp.uint8).reshape(cam.height, cam.width, 3)
        return out

    def __call__(self, m: mjx.Model, d: mjx.Data, rng: jax.Array) -> dict[str, jax.Array]:
        """The observation's point cloud: base-COM frame, cropped, N points with mask, pads zeroed; and the
        images of ``cfg.rgb_cameras``."""
        k_ray, k_sample = jax.random.split(rng)
        cast = self._cast(m, d)
        xyz, rgb, valid = self._points(cast, k_ray)
        p, rot = d.site_xpos[self.base_site], d.site_xmat[self.base_site].reshape(3, 3)
        xyz = r1.to_base_com((xyz - p) @ rot)
        keep = valid & pointcloud_ops.crop_mask(xyz, self.xyz_min, self.xyz_max)
        n = self.cfg.num_points
        if xyz.shape[0] > n:
            if self.cfg.downsample == "fps":
                idx, ok = pointcloud_ops.farthest_point_sample(xyz, n, keep)
            else:
                idx, ok = pointcloud_ops.random_sample(k_sample, keep, n)
            xyz, rgb, keep = xyz[idx], rgb[idx], ok
        elif xyz.shape[0] < n:
            pad = n - xyz.shape[0]
            xyz = jnp.pad(xyz, ((0, pad), (0, 0)))
            rgb = jnp.pad(rgb, ((0, pad), (0, 0)))
            keep = jnp.pad(keep, (0, pad))
        xyz = jnp.where(keep[:, None], xyz, 0.0).astype(jnp.float32)
        rgb = jnp.where(keep[:, None], rgb, 0).astype(jnp.uint8)
        cloud = {layout.POINTCLOUD_XYZ: xyz, layout.POINTCLOUD_RGB: rgb, layout.POINTCLOUD_MASK: keep}
        return {**cloud, **self._images(cast)}
