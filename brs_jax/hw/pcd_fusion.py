"""The point-cloud fusion process: three ZED clouds + the HDAS joint states → one cloud in the base-COM frame,
published on ``/r1_jetson/fused_pcd`` as the reference's Jetson node does (brs-ctrl ``jetson/pcd_fusion.py``,
``hardware_spec.md`` e), without ROS, rospy or PyBullet.

Each cycle (30 Hz by default) takes the newest message of each input (no time synchronisation, as the
reference), places each camera with the forward kinematics of :mod:`brs_jax.r1_kinematics` (the R1 data the
simulator is built from, ``r1_kinematics.json``; the camera frames at the tips of its chains ``head_camera``,
``left_wrist_camera``, ``right_wrist_camera``), in the base-COM frame of recorded data (``hardware_spec.md``
d), moves every point into that frame, crops to the task's box (``layout.TaskSpec``, with
``pointcloud_ops.crop_mask``), and, when more points remain than the policy's N, downsamples: a uniformly random
N-subset (the reference's default) or farthest-point sampling (``pointcloud_ops.farthest_point_sample``). The
output is what the reference publishes: ``PointCloud2`` with fields x, y, z, rgb (float32, colour
0x00RRGGBB), height 1, width ≤ N, frame ``base_link``.

The random subset is drawn without decoding whole clouds: a uniform random set of candidate pixels of all
cameras (sized from the fraction inside the box last cycle) is decoded, moved and cropped, and N of the
candidates inside the box are kept. Candidates are a uniform subset, so those inside the box are a uniform
subset of all points inside it, and N of them are exactly the reference's random choice; when too few
candidates fall inside, the cycle decodes everything instead. A cycle over three 640 × 360 clouds then takes
12–26 ms on the 2-core development VM (``bench_hw.py``), where decoding the three clouds' base64 alone takes
60–85 ms, more than two 30 Hz periods.

The crop box and N must be the policy's: :func:`check_policy_crop` compares them with a served policy's
(``--policy-url``) and a ``--spatial-cutoff`` with the task's, and refuses to start on a difference unless
``--allow-crop-mismatch`` turns that into a warning. :meth:`FusionNode.latest` hands the cloud to
``RosR1Backend(pointcloud=node.latest)`` in the same process, without a round trip through ROS.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import sys
import threading
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import jax
import numpy as np

from brs_jax import layout, pointcloud_ops, r1_kinematics
from brs_jax.hw import ros_msgs as msgs
from brs_jax.hw.looping import PeriodicThread, ThreadOwner
from brs_jax.hw.rosbridge import RosbridgeClient

log = logging.getLogger(__name__)

# HDAS feedback topics and how many leading positions the kinematics reads (the reference's ``position[:6]``).
JOINT_GROUPS = {g: len(names) for g, names in r1_kinematics.JOINT_GROUPS.items()}
JOINT_TOPICS = {"torso": msgs.TORSO_FEEDBACK, "left_arm": msgs.ARM_FEEDBACK["left"],
                "right_arm": msgs.ARM_FEEDBACK["right"]}  # fmt: skip


class CropMismatch(ValueError):
    """The fusion's crop box or point count differs from the policy's."""


# --- forward kinematics ----------------------------------------------------------------------------------------
def joint_values(
    torso: Sequence[float], left_arm: Sequence[float], right_arm: Sequence[float]
) -> dict[str, np.ndarray]:
    """The HDAS positions (torso 4, arms 6; longer messages are cut as the reference does) by joint name, each
    a batch of one for :func:`brs_jax.r1_kinematics.frame_poses`."""
    groups = {}
    for group, values in (("torso", torso), ("left_arm", left_arm), ("right_arm", right_arm)):
        v = np.asarray(values, np.float64).reshape(-1)
        need = JOINT_GROUPS[group]
        if v.size < need or not np.isfinite(v[:need]).all():
            raise ValueError(f"{group} joint positions: need {need} finite values, got {v.tolist()}")
        groups[group] = v[None, :need]
    return r1_kinematics.joint_positions(groups)


def camera_poses(
    torso: Sequence[float], left_arm: Sequence[float], right_arm: Sequence[float]
) -> dict[str, np.ndarray]:
    """4 × 4 pose of each camera's ROS body frame (x forward, z up: the frame of the ZED driver's
    ``point_cloud/cloud_registered``) in the base-COM frame (the fused cloud's), keyed like
    ``r1_kinematics.CAMERA_FRAMES``. The base-COM frame is ``base_link`` shifted by
    ``-r1_kinematics.base_com_offset()``, axes equal."""
    q = joint_values(torso, left_arm, right_arm)
    poses = {}
    for cam, frame in r1_kinematics.CAMERA_FRAMES.items():
        pos, rot = r1_kinematics.frame_poses(frame, q)
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot[0], pos[0] - r1_kinematics.base_com_offset()
        poses[cam] = pose
    return poses


# --- the fusion ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """Crop box (base-COM frame, metres, inclusive), the output's point count and how it is reached."""

    xyz_min: tuple[float, float, float]
    xyz_max: tuple[float, float, float]
    num_points: int = layout.NUM_POINTS
    downsample: Literal["random", "fps"] = "random"
    hz: float = 30.0  # the reference's --publish_freq

    def __post_init__(self) -> None:
        if self.downsample not in ("random", "fps"):
            raise ValueError(f"FusionConfig.downsample must be 'random' or 'fps', got {self.downsample!r}")
        if not all(hi > lo for lo, hi in zip(self.xyz_min, self.xyz_max)):
            raise ValueError(f"FusionConfig: crop box max {self.xyz_max} must exceed min {self.xyz_min}")
        if self.num_points < 1 or self.hz <= 0:
            raise ValueError(f"FusionConfig: num_points {self.num_points} and hz {self.hz} must be positive")

    @classmethod
    def from_task(cls, spec: layout.TaskSpec, **overrides: Any) -> FusionConfig:
        """The task's crop box (``TaskSpec.pcd_xyz_min/max``): the box the policy crops with."""
        ranges = (spec.pcd_x_range, spec.pcd_y_range, spec.pcd_z_range)
        return cls(tuple(float(r[0]) for r in ranges), tuple(float(r[1]) for r in ranges), **overrides)  # type: ignore[arg-type]

    @property
    def spatial_cutoff(self) -> tuple[float, ...]:
        """The reference's ``--spatial_cutoff`` order: x_min, x_max, y_min, y_max, z_min, z_max."""
        return tuple(v for pair in zip(self.xyz_min, self.xyz_max) for v in pair)


@dataclasses.dataclass(frozen=True)
class FusedCloud:
    """xyz (n, 3) float32 base-COM frame and rgb (n, 3) uint8, n ≤ N; ``inside_fraction``: the share of the
    decoded points that fell inside the box (sizes the next cycle's candidates); ``decoded`` how many were."""

    xyz: np.ndarray
    rgb: np.ndarray
    inside_fraction: float
    decoded: int


def transform_points(xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(M, 3) float32 points → ``pose @ [xyz; 1]``, in float32 (rounding ~0.1 µm at a few metres)."""
    rot, t = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
    return xyz @ rot.T + t


_crop_mask = jax.jit(pointcloud_ops.crop_mask)


def _bucket(n: int) -> int:
    """Padded size of n points: powers of two from 1024, so that a few compiled shapes serve every cloud."""
    return max(1024, 1 << (n - 1).bit_length())


def _crop(xyz: np.ndarray, cfg: FusionConfig) -> np.ndarray:
    """``pointcloud_ops.crop_mask`` of (M, 3) host points (padded with NaN, which no box contains)."""
    pad = np.full((_bucket(len(xyz)), 3), np.nan, np.float32)
    pad[: len(xyz)] = xyz
    return np.asarray(_crop_mask(pad, cfg.xyz_min, cfg.xyz_max))[: len(xyz)]


def _cropped(
    clouds: Sequence[msgs.PointCloud2View], poses: Sequence[np.ndarray], cfg: FusionConfig, idx: Sequence[Any]
) -> tuple[np.ndarray, np.ndarray, int]:
    """Points ``idx`` of each cloud (None: all) in the base-COM frame, those inside the box, and how many were
    decoded. NaN and ±inf points (nothing seen, out of the depth range) fail the box test."""
    xyzs, rgbs = [], []
    for view, pose, i in zip(clouds, poses, idx):
        xyz, rgb = view.points(i)
        xyzs.append(transform_points(xyz, pose))
        rgbs.append(rgb)
    xyz, rgb = np.concatenate(xyzs), np.concatenate(rgbs)
    keep = _crop(xyz, cfg)
    return xyz[keep], rgb[keep], len(xyz)


@functools.partial(jax.jit, static_argnums=1)
def _fps(xyz: jax.Array, n: int, mask: jax.Array) -> jax.Array:
    return pointcloud_ops.farthest_point_sample(xyz, n, mask)[0]


def _downsample(
    xyz: np.ndarray, rgb: np.ndarray, cfg: FusionConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    n = cfg.num_points
    if len(xyz) <= n:  # as the reference: a cloud that fits passes unchanged, with fewer than N points
        return xyz, rgb
    if cfg.downsample == "random":
        pick = rng.choice(len(xyz), n, replace=False)
    else:
        size = _bucket(len(xyz))
        pad = np.zeros((size, 3), np.float32)
        pad[: len(xyz)] = xyz
        pick = np.asarray(_fps(pad, n, np.arange(size) < len(xyz)))
    return xyz[pick], rgb[pick]


def fuse(
    clouds: Mapping[str, msgs.PointCloud2View],
    poses: Mapping[str, np.ndarray],
    cfg: FusionConfig,
    rng: np.random.Generator,
    inside_fraction: float = 0.0,
) -> FusedCloud:
    """One fusion cycle over the cameras in ``clouds`` (poses from :func:`camera_poses`).

    ``inside_fraction`` is the previous cycle's (0: decode everything); with ``downsample="random"`` only about
    ``1.25 N / inside_fraction`` random candidates are decoded (see the module docstring)."""
    cams = list(clouds)
    missing = [c for c in cams if c not in poses]
    if missing:
        raise KeyError(f"fuse: no camera pose for {missing}; poses are known for {sorted(poses)}")
    views, cam_poses = [clouds[c] for c in cams], [poses[c] for c in cams]
    sizes = np.array([v.size for v in views])
    total, n = int(sizes.sum()), cfg.num_points
    if cfg.downsample == "random" and inside_fraction > 0:
        k = int(np.ceil(1.25 * n / inside_fraction)) + 256
        if k < total:
            cand = np.sort(rng.choice(total, k, replace=False))  # sorted: the records are read in order
            starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
            idx = [cand[(cand >= s) & (cand < s + m)] - s for s, m in zip(starts, sizes)]
            xyz, rgb, decoded = _cropped(views, cam_poses, cfg, idx)
            if len(xyz) >= n:
                pick = rng.choice(len(xyz), n, replace=False)
                return FusedCloud(xyz[pick], rgb[pick], len(xyz) / decoded, decoded)
    xyz, rgb, decoded = _cropped(views, cam_poses, cfg, [None] * len(views))
    inside = len(xyz) / decoded if decoded else 0.0
    xyz, rgb = _downsample(xyz, rgb, cfg, rng)
    return FusedCloud(xyz, rgb, inside, decoded)


# --- crop agreement ---------------------------------------------------------------------------------------
def policy_crop(metadata: Mapping[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...], int]:
    """(xyz_min, xyz_max, num_points) of a served policy, from its metadata (``brs_jax.serve``)."""
    try:
        ns, mc = metadata["norm_stats"], metadata["model_config"]
        return tuple(ns["pcd_xyz_min"]), tuple(ns["pcd_xyz_max"]), int(mc["num_points"])
    except (KeyError, TypeError) as e:
        raise ValueError(
            f"policy metadata lacks norm_stats.pcd_xyz_min/max or model_config.num_points: {e}"
        ) from e


def check_policy_crop(
    cfg: FusionConfig,
    xyz_min: Sequence[float],
    xyz_max: Sequence[float],
    num_points: int | None,
    *,
    source: str,
    allow_mismatch: bool = False,
) -> list[str]:
    """Compare the fusion's crop box and N with the policy's (or the task's): differences raise
    :class:`CropMismatch`, or with ``allow_mismatch`` are logged and warned about; returns them."""
    problems = []
    if not np.allclose(cfg.xyz_min, xyz_min, atol=1e-6) or not np.allclose(cfg.xyz_max, xyz_max, atol=1e-6):
        problems.append(
            f"crop box: fusion {list(cfg.xyz_min)} .. {list(cfg.xyz_max)}, {source} {list(xyz_min)} .. "
            f"{list(xyz_max)} (the policy crops again: a wider fusion box spends points it drops, a narrower "
            "one removes what it was trained on)"
        )
    if num_points is not None and num_points != cfg.num_points:
        problems.append(f"point count: fusion {cfg.num_points}, {source} {num_points}")
    if problems:
        text = "; ".join(problems)
        if not allow_mismatch:
            raise CropMismatch(
                f"the fused cloud would not be the policy's input: {text}. Start the fusion with the policy's "
                "task (--task) and no --spatial-cutoff, or pass --allow-crop-mismatch to run anyway"
            )
        log.warning("CROP MISMATCH (allowed): %s", text)
        warnings.warn(f"crop mismatch: {text}", stacklevel=2)
    return problems


# --- the ROS link --------------------------------------------------------------------------------------------
class FusionNode(ThreadOwner):
    """The fusion on a rosbridge link: subscribes to the three ZED clouds and the HDAS arm/torso feedback,
    publishes on ``/r1_jetson/fused_pcd`` (``publish=False``: in-process only, see :meth:`latest`).

    ``throttle_ms`` is the rosbridge ``throttle_rate`` of the camera subscriptions (the ZED driver publishes
    at 60 Hz, the fusion reads at ``cfg.hz``); ``queue_length`` 1 keeps only the newest message.
    """

    def __init__(
        self,
        client: RosbridgeClient,
        cfg: FusionConfig,
        *,
        publish: bool = True,
        seed: int = 0,
        throttle_ms: int | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.client = client
        self.cfg = cfg
        self.publish = publish
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._clouds: dict[str, msgs.PointCloud2View] = {}
        self._joints: dict[str, np.ndarray] = {}
        self._latest: dict[str, Any] | None = None
        self._inside = 0.0
        self._thread: PeriodicThread | None = None
        self.cycles = 0
        self.cycle_ms: list[float] = []
        throttle = int(1000 / cfg.hz) if throttle_ms is None else throttle_ms
        for cam in msgs.ZED_CAMERAS:
            client.subscribe(msgs.ZED_POINTCLOUD[cam], msgs.POINTCLOUD2, self._on_cloud(cam),
                             throttle_ms=throttle, queue_length=1)  # fmt: skip
        for group, topic in JOINT_TOPICS.items():
            client.subscribe(topic, msgs.JOINT_STATE, self._on_joints(group, topic))
        if publish:
            client.advertise(msgs.FUSED_POINTCLOUD, msgs.POINTCLOUD2, queue_size=1)

    def _on_cloud(self, cam: str) -> Callable[[Mapping[str, Any]], None]:
        def cb(m: Mapping[str, Any]) -> None:
            # Checked here, so that a malformed message is rejected (the client counts it) and the last good
            # one stays; its points are decoded in the fusion cycle, and only the newest of each camera.
            view = msgs.PointCloud2View(m, msgs.ZED_POINTCLOUD[cam])
            with self._lock:
                self._clouds[cam] = view

        return cb

    def _on_joints(self, group: str, topic: str) -> Callable[[Mapping[str, Any]], None]:
        def cb(m: Mapping[str, Any]) -> None:
            q = msgs.decode_joint_state(m, topic)["position"]
            if q.size < JOINT_GROUPS[group]:
                raise msgs.MessageError(
                    f"{topic}: {q.size} positions, the fusion needs {JOINT_GROUPS[group]}"
                )
            with self._lock:
                self._joints[group] = q[: JOINT_GROUPS[group]]

        return cb

    def waiting_for(self) -> list[str]:
        """The inputs that have not sent a message yet (empty: the fusion runs)."""
        with self._lock:
            return [msgs.ZED_POINTCLOUD[c] for c in msgs.ZED_CAMERAS if c not in self._clouds] + [
                JOINT_TOPICS[g] for g in JOINT_GROUPS if g not in self._joints
            ]

    def step(self) -> dict[str, Any] | None:
        """One cycle: fuse the newest inputs, publish, keep the result. None until every input has arrived."""
        with self._lock:
            if len(self._clouds) < len(msgs.ZED_CAMERAS) or len(self._joints) < len(JOINT_GROUPS):
                return None
            views, joints = {cam: self._clouds[cam] for cam in msgs.ZED_CAMERAS}, dict(self._joints)
        t0 = time.perf_counter()
        poses = camera_poses(joints["torso"], joints["left_arm"], joints["right_arm"])
        out = fuse(views, poses, self.cfg, self._rng, self._inside)
        self._inside = out.inside_fraction
        t = self._clock()
        self.cycles += 1
        if self.publish:
            self.client.publish(msgs.FUSED_POINTCLOUD, msgs.pointcloud2(out.xyz, out.rgb, t, seq=self.cycles))
        latest = {"xyz": out.xyz, "rgb": out.rgb, "stamp": t}
        with self._lock:
            self._latest = latest
        self.cycle_ms.append(1e3 * (time.perf_counter() - t0))
        del self.cycle_ms[:-1000]
        return latest

    def latest(self) -> dict[str, Any] | None:
        """The newest fused cloud ({"xyz", "rgb", "stamp"}), for ``RosR1Backend(pointcloud=node.latest)``."""
        with self._lock:
            return self._latest

    def observation(self) -> dict[str, np.ndarray]:
        """The newest cloud as raw-observation keys (``layout.POINTCLOUD_XYZ/RGB``); empty before the first."""
        latest = self.latest()
        if latest is None:
            return {}
        return {layout.POINTCLOUD_XYZ: latest["xyz"], layout.POINTCLOUD_RGB: latest["rgb"]}

    def start(self) -> FusionNode:
        """Run :meth:`step` at ``cfg.hz`` on a thread (its error, if any, in ``self.error``)."""
        self._thread = PeriodicThread("pcd-fusion", self.cfg.hz, self.step).start()
        return self


# --- command line --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.hw.pcd_fusion",
        description="Fuse the R1's three ZED point clouds into the base-COM frame and publish "
        f"{msgs.FUSED_POINTCLOUD} (as the reference's Jetson node) over rosbridge.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--rosbridge", default="ws://10.0.0.20:9090", help="rosbridge websocket on the robot")
    p.add_argument(
        "--task", required=True, choices=sorted(layout.REFERENCE_TASKS), help="crop box of this task"
    )
    p.add_argument(
        "--spatial-cutoff", type=float, nargs=6, default=None, metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
        help="crop box instead of the task's (the reference's --spatial_cutoff); must equal the task's unless "
        "--allow-crop-mismatch",
    )  # fmt: skip
    p.add_argument("--num-points", type=int, default=layout.NUM_POINTS, help="points of the fused cloud (N)")
    p.add_argument("--downsample", choices=("random", "fps"), default="random",
                   help="random subset (the reference's default) or farthest-point sampling (--use_fps)")  # fmt: skip
    p.add_argument("--hz", type=float, default=30.0, help="publish rate (the reference's --publish_freq)")
    p.add_argument("--throttle-ms", type=int, default=None,
                   help="rosbridge throttle_rate of the camera subscriptions (default: one fusion period)")  # fmt: skip
    p.add_argument("--policy-url", default=None,
                   help="a policy server (python -m brs_jax.serve) whose crop box and N must equal the fusion's")  # fmt: skip
    p.add_argument(
        "--allow-crop-mismatch", action="store_true", help="warn instead of refusing on a crop mismatch"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random downsampling")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    return p


def config_from_args(args: argparse.Namespace) -> FusionConfig:
    """The fusion's config from the command line, checked against the task's box and a served policy's."""
    spec = layout.REFERENCE_TASKS[args.task]
    task_cfg = FusionConfig.from_task(
        spec, num_points=args.num_points, downsample=args.downsample, hz=args.hz
    )
    cfg = task_cfg
    if args.spatial_cutoff is not None:
        c = args.spatial_cutoff
        cfg = dataclasses.replace(task_cfg, xyz_min=(c[0], c[2], c[4]), xyz_max=(c[1], c[3], c[5]))
        check_policy_crop(cfg, task_cfg.xyz_min, task_cfg.xyz_max, None, source=f"task {args.task}",
                          allow_mismatch=args.allow_crop_mismatch)  # fmt: skip
    if args.policy_url is not None:
        from brs_jax_client.client import PolicyClient

        with PolicyClient(args.policy_url) as client:
            lo, hi, n = policy_crop(client.metadata())
        check_policy_crop(cfg, lo, hi, n, source=f"policy at {args.policy_url}",
                          allow_mismatch=args.allow_crop_mismatch)  # fmt: skip
    return cfg


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        cfg = config_from_args(args)
    except CropMismatch as e:
        print(f"pcd_fusion: {e}", file=sys.stderr)
        return 2
    client = RosbridgeClient(args.rosbridge)
    node = FusionNode(client, cfg, seed=args.seed, throttle_ms=args.throttle_ms)
    client.start()
    if not client.wait_connected(5.0):
        client.close()
        print(f"pcd_fusion: no rosbridge at {args.rosbridge} ({client.last_error})", file=sys.stderr)
        return 1
    log.info("fusing %s into %s at %.0f Hz, crop %s, N %d (%s)", list(msgs.ZED_POINTCLOUD.values()),
             msgs.FUSED_POINTCLOUD, cfg.hz, cfg.spatial_cutoff, cfg.num_points, cfg.downsample)  # fmt: skip
    node.start()
    t0 = time.monotonic()
    try:
        while node.error is None and (args.seconds is None or time.monotonic() - t0 < args.seconds):
            time.sleep(
                2.0 if args.seconds is None else max(0.0, min(2.0, args.seconds - (time.monotonic() - t0)))
            )
            waiting = node.waiting_for()
            status = f"waiting for {waiting}" if waiting else (
                f"{node.achieved_hz:.1f} Hz, cycle {np.median(node.cycle_ms or [0]):.1f} ms")  # fmt: skip
            log.info("%s (link %s)", status, "up" if client.connected else "down")
    except KeyboardInterrupt:
        pass
    finally:
        node.stop()
        client.close()
    summary = {"cycles": node.cycles, "hz": round(node.achieved_hz, 2), "error": repr(node.error) if node.error else None,
               "callback_errors": client.callback_errors, "last_error": client.last_error}  # fmt: skip
    print(json.dumps(summary))
    return 0 if node.error is None else 1


if __name__ == "__main__":
    sys.exit(main())
