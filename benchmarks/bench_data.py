"""Training-loader throughput: windows of 2 obs + 8 actions with 4096-point clouds, batch 64.

Prints one JSON line:
  samples_per_s_warm       TrainLoader.iterate() (background prefetch), point-cloud cache in the page cache
  samples_per_s_cold       the same right after the cache file was dropped from the page cache
  h5py_samples_per_s_warm  direct h5py reads of the same windows from the training file (warm), as a baseline
                           (h5py_pcd_only_samples_per_s_warm: the point-cloud datasets alone)
plus the details (dataset size, cache build time, how the page cache was dropped, load average).

Self-contained: writes a synthetic dataset to a temp directory (removed afterwards unless --keep).
Run under ``flock /tmp/brs_cpu.lock`` on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time

import h5py
import numpy as np

from brs_jax import layout
from brs_jax.data import DataConfig, TrainLoader, keys, list_episodes, synthetic


def drop_page_cache(path: str) -> str:
    """Evict ``path`` from the page cache: fadvise(DONTNEED) on that file (it must not be mapped any more), or
    the kernel-wide drop where fadvise is unavailable and that is permitted."""
    os.sync()
    if hasattr(os, "posix_fadvise"):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
        return "posix_fadvise_dontneed"
    with open("/proc/sys/vm/drop_caches", "w") as fh:
        fh.write("1\n")
    return "drop_caches"


def warm_page_cache(path: str) -> None:
    with open(path, "rb") as fh:
        while fh.read(64 << 20):
            pass


def timed_iterate(loader: TrainLoader, start: int, steps: int) -> float:
    """Samples/s of consuming ``steps`` prefetched batches (the consumer does nothing, as a fast train step)."""
    t0 = time.perf_counter()
    n = 0
    for _, b in loader.iterate(start, num_steps=steps):
        n += b["actions"].shape[0]
    return n / (time.perf_counter() - t0)


def h5py_windows(
    path: str, windows: np.ndarray, refs: list, t_o: int, t_a: int, pcd_only: bool = False
) -> int:
    """Read each window directly from HDF5 (dataset handles opened once): 2 frames of xyz/rgb/mask and, unless
    ``pcd_only``, the proprioception and the action chunks."""
    names = [*keys.PCD_KEYS, *([] if pcd_only else keys.PROP_SOURCE.values())]
    with h5py.File(path, "r") as f:
        obs = [[f[r.group][k] for k in names] for r in refs]
        act = [[] if pcd_only else [f[r.group][k] for k in keys.ACTION.values()] for r in refs]
        for e, c in windows:
            for d in obs[e]:
                d[c : c + t_o]
            for d in act[e]:
                d[c : c + t_o + t_a - 1]
    return len(windows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=40, help="synthetic episodes (default %(default)s)")
    p.add_argument("--length", type=int, default=150, help="steps per episode (default %(default)s)")
    p.add_argument("--batch-size", type=int, default=64, help="global batch (default %(default)s)")
    p.add_argument(
        "--steps", type=int, default=200, help="batches per warm measurement (default %(default)s)"
    )
    p.add_argument(
        "--cold-steps", type=int, default=10, help="batches per cold measurement (default %(default)s)"
    )
    p.add_argument("--repeats", type=int, default=3, help="measurements per number; the median is kept")
    p.add_argument("--workdir", default="", help="where to write the dataset (default: a new temp directory)")
    p.add_argument("--keep", action="store_true", help="keep the dataset and cache afterwards")
    args = p.parse_args()

    work = args.workdir or tempfile.mkdtemp(prefix="bench_data_")
    os.makedirs(work, exist_ok=True)
    try:
        path = os.path.join(work, "bench.hdf5")
        t0 = time.perf_counter()
        synthetic.write_synthetic_training_file(
            path, seed=0, num_demos=args.episodes, lengths=[args.length] * args.episodes,
            num_points=(layout.NUM_POINTS - 512, layout.NUM_POINTS),
        )  # fmt: skip
        gen_s = time.perf_counter() - t0
        cfg = DataConfig(
            paths=(path,), task=synthetic.SYNTHETIC_TASK, cache_dir=os.path.join(work, "cache"),
            val_fraction=0.0, progress=False,
        )  # fmt: skip
        t0 = time.perf_counter()
        loader = TrainLoader(cfg, args.batch_size)
        build_s = time.perf_counter() - t0
        cache_path = loader.pointclouds.path
        b = loader.batch(0)
        assert b["obs"]["xyz"].shape == (args.batch_size, 2, layout.NUM_POINTS, 3)
        assert b["actions"].shape == (args.batch_size, 2, 8, layout.ACTION_DIM)

        warm_page_cache(cache_path)
        timed_iterate(loader, 0, 10)  # warm-up
        warm = [timed_iterate(loader, 1000 * (r + 1), args.steps) for r in range(args.repeats)]
        per_batch = []
        for s in range(50):
            t = time.perf_counter()
            loader.batch(5000 + s)
            per_batch.append(time.perf_counter() - t)
        loader.close()

        cold, drop_method = [], ""
        for r in range(args.repeats):
            drop_method = drop_page_cache(cache_path)
            cold_loader = TrainLoader(cfg, args.batch_size)  # reopens the cache, no rebuild
            cold.append(timed_iterate(cold_loader, 20000 + 1000 * r, args.cold_steps))
            cold_loader.close()

        refs = list_episodes(path)
        warm_page_cache(path)
        loader = TrainLoader(cfg, args.batch_size)
        h5, h5_pcd = [], []
        for r in range(args.repeats):
            steps = max(args.steps // 20, 3)
            ids = np.concatenate([loader.window_ids(3000 + 100 * r + s) for s in range(steps)])
            windows = np.stack([loader.window_episode[ids], loader.window_start[ids]], 1)
            for out, pcd_only in ((h5, False), (h5_pcd, True)):
                t = time.perf_counter()
                n = h5py_windows(path, windows, refs, cfg.obs_window, cfg.action_horizon, pcd_only)
                out.append(n / (time.perf_counter() - t))
        loader.close()

        result = {
            "samples_per_s_warm": round(statistics.median(warm), 1),
            "samples_per_s_cold": round(statistics.median(cold), 1),
            "h5py_samples_per_s_warm": round(statistics.median(h5), 1),
            "h5py_pcd_only_samples_per_s_warm": round(statistics.median(h5_pcd), 1),
            "batch_ms_median_no_prefetch": round(1000 * statistics.median(per_batch), 3),
            "warm_runs": [round(x, 1) for x in warm],
            "cold_runs": [round(x, 1) for x in cold],
            "h5py_runs": [round(x, 1) for x in h5],
            "batch_size": args.batch_size,
            "num_points": layout.NUM_POINTS,
            "obs_window": cfg.obs_window,
            "action_horizon": cfg.action_horizon,
            "frames": args.episodes * args.length,
            "hdf5_mb": round(os.path.getsize(path) / 2**20, 1),
            "cache_mb": round(os.path.getsize(cache_path) / 2**20, 1),
            "generate_s": round(gen_s, 2),
            "loader_build_s": round(build_s, 2),
            "cold_drop": drop_method,
            "loadavg_1m": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
        }
        print(json.dumps(result))
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
