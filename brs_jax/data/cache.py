"""The point-cloud cache of a dataset: every frame's cloud, normalised and stored once as one uncompressed float16
array, so that a training batch is two fancy-indexed gathers from a memory map.

Layout of ``pcd-<key>.npy``: (2, S, W, 3) float16 with [0] = xyz normalised by the task's box to [-1, 1] and
[1] = rgb / 255; S = frames of all episodes in order (the episode index is the offsets of the loader),
W = max(num_points, most real points in any frame). Each row holds the frame's real points inside the task's
box first, in recorded order, then zeros: exactly the reference's zero padding in normalised space.
``pcd-<key>-counts.npy`` holds that point count per frame (the loader random-subsets frames with more than
num_points, as the reference). Points outside the box are dropped here with the policy's own crop
(``pointcloud_ops.crop_mask``), so training sees what inference sees whatever crop the recording was made with
(recordings keep their clouds as recorded; the reference's Jetson node crops with its own cutoff).

The key hashes the source files' paths, sizes and mtimes, num_points and the box, so a changed file or task
makes a new cache; ``pcd-<key>.json`` is written last and marks a complete cache. Every file is written to a
temp name and renamed, so a crash never leaves a cache that looks complete.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence

import h5py
import numpy as np
from tqdm import tqdm

from brs_jax.atomic import atomic_open, atomic_path
from brs_jax.data import keys
from brs_jax.data.h5io import DataError, EpisodeRef, open_group

CACHE_VERSION = 2  # 2: points outside the task's box are dropped
_CHUNK_FRAMES = 256
DEFAULT_CACHE_DIR = os.environ.get(
    "BRS_JAX_DATA_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "brs_jax", "data")
)


@dataclasses.dataclass(frozen=True)
class PointCloudCache:
    """An opened cache: ``data`` (2, S, W, 3) float16 memory map, ``counts`` (S,) real points per frame."""

    path: str
    data: np.ndarray
    counts: np.ndarray

    @property
    def width(self) -> int:
        return int(self.data.shape[2])


def _fingerprint(
    refs: Sequence[EpisodeRef], num_points: int, xyz_min: Sequence[float], xyz_max: Sequence[float]
):
    files = {}
    for r in refs:
        if r.path not in files:
            st = os.stat(r.path)
            files[r.path] = [os.path.realpath(r.path), st.st_size, st.st_mtime_ns]
    payload = {
        "version": CACHE_VERSION,
        "num_points": int(num_points),
        "xyz_min": [float(v) for v in xyz_min],
        "xyz_max": [float(v) for v in xyz_max],
        "files": list(files.values()),
        "episodes": [[os.path.realpath(r.path), r.group, r.length] for r in refs],
    }
    key = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:20]
    return key, payload


def _try_open(base: str, payload: dict) -> PointCloudCache | None:
    try:
        with open(base + ".json") as fh:
            meta = json.load(fh)
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if meta.get("payload") != payload:
        return None
    try:
        data = np.load(base + ".npy", mmap_mode="r")
        counts = np.load(base + "-counts.npy")
    except (OSError, ValueError, EOFError):
        return None
    frames = sum(e[2] for e in payload["episodes"])
    if data.shape[:2] != (2, frames) or counts.shape != (frames,) or data.dtype != np.float16:
        return None
    return PointCloudCache(base + ".npy", data, counts)


def _frame_counts(refs: Sequence[EpisodeRef]) -> np.ndarray:
    """Real points per frame as recorded (an upper bound of the count inside the box)."""
    out = []
    for r in refs:
        with h5py.File(r.path, "r") as f:
            out.append(open_group(f, r)[keys.PCD_MASK][()].sum(axis=1).astype(np.int32))
    return np.concatenate(out) if out else np.zeros(0, np.int32)


def open_or_build(
    refs: Sequence[EpisodeRef],
    *,
    cache_dir: str,
    num_points: int,
    xyz_min: Sequence[float],
    xyz_max: Sequence[float],
    progress: bool = True,
) -> PointCloudCache:
    """The cache of ``refs`` (in this order), built now if no valid one exists in ``cache_dir``."""
    # Lazy: the shared host-side normaliser lives beside the jax ops; only building the cache needs it.
    from brs_jax.pointcloud_ops import crop_mask, normalize_pointcloud_np

    cache_dir = cache_dir or DEFAULT_CACHE_DIR
    os.makedirs(cache_dir, exist_ok=True)
    key, payload = _fingerprint(refs, num_points, xyz_min, xyz_max)
    base = os.path.join(cache_dir, f"pcd-{key}")
    cached = _try_open(base, payload)
    if cached is not None:
        return cached

    counts = _frame_counts(refs)
    width = max(int(num_points), int(counts.max(initial=0)))
    # The counts, then the clouds, then the metadata that says the cache is complete: each atomically.
    with atomic_path(base + ".npy") as tmp_data:
        data = np.lib.format.open_memmap(
            tmp_data, mode="w+", dtype=np.float16, shape=(2, len(counts), width, 3)
        )
        row = 0
        bar = tqdm(total=len(counts), desc="point-cloud cache", unit="frame", disable=not progress)
        for r in refs:
            with h5py.File(r.path, "r") as f:
                g = open_group(f, r)
                dx, drgb, dmask = g[keys.PCD_XYZ], g[keys.PCD_RGB], g[keys.PCD_MASK]
                for s in range(0, r.length, _CHUNK_FRAMES):
                    e = min(s + _CHUNK_FRAMES, r.length)
                    xyz, rgb, mask = dx[s:e], drgb[s:e], dmask[s:e].astype(bool)
                    bad = ~np.isfinite(xyz).all(axis=-1) & mask
                    if bad.any():
                        t = s + int(np.argwhere(bad)[0, 0])
                        raise DataError(f"{r.name}: {keys.PCD_XYZ!r} has NaN/inf in real points at step {t}")
                    mask &= np.asarray(crop_mask(xyz, xyz_min, xyz_max))  # the policy's crop itself
                    counts[row : row + e - s] = mask.sum(axis=1)
                    xyz_n, rgb_n = normalize_pointcloud_np(xyz, rgb, mask, xyz_min, xyz_max)
                    order = np.argsort(~mask, axis=1, kind="stable")[:, :width, None]  # real points first
                    n = order.shape[1]
                    data[0, row : row + e - s, :n] = np.take_along_axis(xyz_n, order, axis=1)
                    data[1, row : row + e - s, :n] = np.take_along_axis(rgb_n, order, axis=1)
                    row += e - s
                    bar.update(e - s)
        bar.close()
        data.flush()
        del data
        with atomic_path(base + "-counts.npy") as tmp_counts, open(tmp_counts, "wb") as fh:
            np.save(fh, counts)  # a file object: np.save would append ".npy" to a name
    with atomic_open(base + ".json") as fh:
        json.dump({"payload": payload, "width": width}, fh)
    opened = _try_open(base, payload)
    if opened is None:
        raise DataError(f"{base}: the point-cloud cache just written cannot be opened again")
    return opened
