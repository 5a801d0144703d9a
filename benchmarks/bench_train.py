"""Training throughput: the real WB-VIMA train step (``brs_jax.train.build_programs``, the reference model
of ``configs/wbvima.py``) fed by the real loader over synthetic BRS files with 4096-point clouds, at batch 64
and 256, on this machine's devices.

Prints one JSON line: ``samples_per_s_b64``, ``samples_per_s_b256`` (median over the timed steps, data
loading included: the loader prefetches in a thread, as in training), the per-step times, the compile time of
each batch size, the peak resident memory after each batch size, and the ratio to the reference PyTorch
code measured on this machine (``wbvima_spec.md``, "Measured CPU performance").

    flock /tmp/brs_cpu.lock .venv/bin/python benchmarks/bench_train.py [--steps 3] [--batch-sizes 64 256]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

# The reference (brs-algo, torch 2.13 CPU, 2 threads) on this machine: seconds per training step.
REFERENCE_STEP_S = {64: (4.48, 5.17), 256: (19.7, 25.9)}
REFERENCE_PEAK_RSS_GB = {64: 3.7, 256: 13.3}


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # ru_maxrss is in KiB on Linux


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256], help="global batch sizes to time")
    p.add_argument("--steps", type=int, default=3, help="timed steps per batch size (after one warm-up step)")
    p.add_argument("--points", type=int, default=4096, help="points per cloud")
    p.add_argument("overrides", nargs="*", metavar="path=value", help="experiment config overrides")
    args = p.parse_args()

    import jax

    from brs_jax import config as config_lib
    from brs_jax import train
    from brs_jax.compile_cache import enable_compilation_cache
    from brs_jax.data import TrainLoader
    from brs_jax.data.synthetic import SYNTHETIC_TASK, write_synthetic_training_file

    enable_compilation_cache()
    repo = Path(__file__).resolve().parents[1]
    out: dict = {"benchmark": "train", "points": args.points, "timed_steps": args.steps}
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        data = Path(tmp) / "syn.h5"
        # 8 episodes × 48 steps: 376 windows, more than one batch of 256; every frame has 4096 real points.
        write_synthetic_training_file(
            data, seed=0, num_demos=8, lengths=[48] * 8, num_points=(args.points,) * 2
        )
        base = train.load_experiment(
            repo / "configs" / "wbvima.py",
            [
                f"data.paths=('{data}',)",
                f"data.cache_dir={tmp}/cache",
                f"data.task={SYNTHETIC_TASK}",
                f"data.num_points={args.points}",
                f"model.num_points={args.points}",
                "data.progress=false",
                *args.overrides,
            ],
        )
        mesh = train.make_mesh()
        for bs in args.batch_sizes:
            cfg = config_lib.apply_overrides(base, [f"train.batch_size={bs}"])
            loader = TrainLoader(cfg.data, bs)
            programs = train.build_programs(cfg, mesh)
            state = programs.init(jax.random.key_data(jax.random.key(0)))
            sharding = train.batch_sharding(mesh)
            times = []
            t0 = time.perf_counter()
            for step, host_batch in loader.iterate(0, args.steps + 1):
                batch = train.put_batch(host_batch, sharding, bs)
                state, metrics = programs.step(state, batch, train.step_key(state.rng, step))
                jax.block_until_ready(metrics)
                t1 = time.perf_counter()
                times.append(t1 - t0)
                t0 = t1
            loader.close()
            median = statistics.median(times[1:])
            out[f"samples_per_s_b{bs}"] = round(bs / median, 2)
            out[f"step_s_b{bs}"] = [round(t, 3) for t in times[1:]]
            out[f"first_step_s_b{bs}"] = round(times[0], 2)  # compile (or cache load) + one step
            out[f"peak_rss_gb_after_b{bs}"] = round(_peak_rss_gb(), 2)
            if bs in REFERENCE_STEP_S:
                lo, hi = REFERENCE_STEP_S[bs]
                out[f"reference_samples_per_s_b{bs}"] = [round(bs / hi, 2), round(bs / lo, 2)]
                out[f"speedup_vs_reference_b{bs}"] = [round(lo / median, 2), round(hi / median, 2)]
                out[f"reference_peak_rss_gb_b{bs}"] = REFERENCE_PEAK_RSS_GB[bs]
            del state, programs
    out["peak_rss_gb"] = round(_peak_rss_gb(), 2)
    out["devices"] = [str(d) for d in jax.devices()]
    out["cpu_count"] = os.cpu_count()
    out["machine"] = platform.processor() or platform.machine()
    out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
