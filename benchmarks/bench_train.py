"""Training throughput: the real train step (``brs_jax.train.build_programs``) of an experiment file (default
``configs/wbvima.py``, the reference model) fed by the real loader over synthetic BRS files, on this
machine's devices; beside it, in the same process, the same step on a batch already on the device, and
what each part of the model costs.

Per batch size (medians over the timed steps, after one warm-up step):

* ``samples_per_s_b<B>``: the training loop as ``brs_jax.train`` runs it — ``TrainLoader.iterate`` (a
  prefetch thread), ``put_batch``, the step, the host read of its metrics;
* ``bare_samples_per_s_b<B>``: the step alone on one device-resident batch; loop and bare steps are timed
  in alternating rounds, so a change in the machine's speed hits both. ``loader_efficiency_b<B>`` = loop /
  bare (the goal: >= 0.9);
* ``host_batch_ms_b<B>``: the loader's ``batch()`` + ``put_batch`` on the main thread (what the prefetch
  thread does in parallel to the step);
* ``profile_b<B>``: shares of the bare step: ``pointnet`` (the observation encoders' forward + backward:
  the prop MLP is ≤ 1 % of it), ``transformer`` (the GPT or the fusion MLP), ``unets`` (the diffusion
  heads, the loss) and ``optimizer`` (clipping, AdamW, EMA), from gradient programs that stop after each
  stage, timed interleaved like the rest;
* the compile time, the peak resident memory and, for the reference model at 64/256, the ratio to the
  reference PyTorch code on this machine (``wbvima_spec.md``, "Measured CPU performance").

    flock /tmp/brs_cpu.lock .venv/bin/python benchmarks/bench_train.py [--steps 3] [--batch-sizes 64 256]
    .venv/bin/python benchmarks/bench_train.py --config configs/lift_box_pointcloud_cpu.py --batch-sizes 32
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


def _stage_programs(cfg):
    """Gradient programs that stop after the encoders, after the transformer and after the loss."""
    import jax
    import jax.numpy as jnp

    from brs_jax import diffusion, networks

    m = cfg.model

    def tokens(p, batch, key):
        return jnp.sum(networks.tokenize(m, p, batch["obs"]))

    def encoded(p, batch, key):
        return jnp.sum(networks.encode(m, p, batch["obs"], key=key))

    def loss(p, batch, key):
        return diffusion.loss(m, p, batch, key)[0]

    return {
        name: jax.jit(jax.grad(fn)) for name, fn in (("tokens", tokens), ("encoded", encoded), ("loss", loss))
    }


def _cpu() -> dict:
    flags, name = "", ""
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name") and not name:
                name = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line
    return {"cpu": name, "avx512": "avx512f" in flags}


def _time(fn, *args) -> float:
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=None, help="experiment file (default: configs/wbvima.py)")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256], help="global batch sizes to time")
    p.add_argument(
        "--steps", type=int, default=3, help="timed rounds per batch size (after one warm-up step)"
    )
    p.add_argument("--points", type=int, default=None, help="points per cloud (default: the config's)")
    p.add_argument("--no-profile", action="store_true", help="skip the per-stage shares")
    p.add_argument("overrides", nargs="*", metavar="path=value", help="experiment config overrides")
    args = p.parse_args()

    import jax

    from brs_jax import config as config_lib
    from brs_jax import experiment, networks, train
    from brs_jax.compile_cache import enable_compilation_cache
    from brs_jax.data import TrainLoader
    from brs_jax.data.synthetic import SYNTHETIC_TASK, write_synthetic_training_file

    enable_compilation_cache()
    repo = Path(__file__).resolve().parents[1]
    config_path = Path(args.config) if args.config else repo / "configs" / "wbvima.py"
    points = args.points or config_lib.load_config_file(config_path).model.num_points
    out: dict = {
        "benchmark": "train",
        "config": str(config_path.name),
        "points": points,
        "timed_rounds": args.steps,
    }
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        data = Path(tmp) / "syn.h5"
        # 8 episodes × 48 steps: 376 windows, more than one batch of 256; every frame has `points` real points.
        write_synthetic_training_file(data, seed=0, num_demos=8, lengths=[48] * 8, num_points=(points,) * 2)
        base = experiment.load_experiment(
            config_path,
            [
                f"data.paths=('{data}',)",
                f"data.cache_dir={tmp}/cache",
                f"data.task={SYNTHETIC_TASK}",
                f"data.num_points={points}",
                f"model.num_points={points}",
                "data.progress=false",
                "data.val_fraction=0.0",
                *args.overrides,
            ],
        )
        mesh = train.make_mesh()
        sharding = train.batch_sharding(mesh)
        for bs in args.batch_sizes:
            cfg = config_lib.apply_overrides(base, [f"train.batch_size={bs}"])
            loader = TrainLoader(cfg.data, bs)
            programs = train.build_programs(cfg, mesh)
            state = programs.init(jax.random.key_data(jax.random.key(0)))
            bare_batch = train.put_batch(loader.batch(0), sharding, bs)
            t0 = time.perf_counter()
            state, m = programs.step(state, bare_batch, train.step_key(state.rng, 0))
            jax.device_get(m)
            out[f"first_step_s_b{bs}"] = round(
                time.perf_counter() - t0, 2
            )  # compile (or cache load) + one step

            batches = loader.iterate(1)
            stages = None if args.no_profile else _stage_programs(cfg)
            key = jax.random.key(1)
            if stages:
                for fn in stages.values():  # compile outside the timed rounds
                    jax.block_until_ready(fn(state.params, bare_batch, key))
            loop, bare, host, stage_s = [], [], [], {k: [] for k in stages or ()}
            for r in range(args.steps):
                step, host_batch = next(batches)  # the loop as train() runs it
                t0 = time.perf_counter()
                batch = train.put_batch(host_batch, sharding, bs)
                state, m = programs.step(state, batch, train.step_key(state.rng, step))
                jax.device_get(m)
                loop.append(time.perf_counter() - t0)
                t0 = time.perf_counter()  # the state's buffers are donated: every call carries it on
                state, m = programs.step(state, bare_batch, train.step_key(state.rng, step))
                jax.device_get(m)
                bare.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                jax.block_until_ready(train.put_batch(loader.batch(10_000 + r), sharding, bs))
                host.append(time.perf_counter() - t0)
                for name, fn in (stages or {}).items():
                    stage_s[name].append(_time(fn, state.params, bare_batch, key))
            batches.close()
            loader.close()
            med = {k: statistics.median(v) for k, v in (("loop", loop), ("bare", bare), ("host", host))}
            out[f"samples_per_s_b{bs}"] = round(bs / med["loop"], 2)
            out[f"bare_samples_per_s_b{bs}"] = round(bs / med["bare"], 2)
            out[f"loader_efficiency_b{bs}"] = round(med["bare"] / med["loop"], 3)
            out[f"step_s_b{bs}"] = [round(t, 3) for t in loop]
            out[f"bare_step_s_b{bs}"] = [round(t, 3) for t in bare]
            out[f"host_batch_ms_b{bs}"] = round(1e3 * med["host"], 1)
            if stages:
                s = {k: statistics.median(v) for k, v in stage_s.items()}
                total = med["bare"]
                out[f"profile_b{bs}"] = {
                    "pointnet": round(s["tokens"] / total, 3),
                    "transformer": round(max(s["encoded"] - s["tokens"], 0.0) / total, 3),
                    "unets": round(max(s["loss"] - s["encoded"], 0.0) / total, 3),
                    "optimizer": round(max(total - s["loss"], 0.0) / total, 3),
                    "input_pipeline_host_ms": out[f"host_batch_ms_b{bs}"],
                }
            out[f"params_b{bs}"] = networks.count_params(state.params)
            out[f"peak_rss_gb_after_b{bs}"] = round(_peak_rss_gb(), 2)
            if bs in REFERENCE_STEP_S and config_path.name == "wbvima.py" and points == 4096:
                lo, hi = REFERENCE_STEP_S[bs]
                out[f"reference_samples_per_s_b{bs}"] = [round(bs / hi, 2), round(bs / lo, 2)]
                out[f"speedup_vs_reference_b{bs}"] = [round(lo / med["loop"], 2), round(hi / med["loop"], 2)]
                out[f"reference_peak_rss_gb_b{bs}"] = REFERENCE_PEAK_RSS_GB[bs]
            del state, programs
    out["peak_rss_gb"] = round(_peak_rss_gb(), 2)
    out["devices"] = [str(d) for d in jax.devices()]
    out["cpu_count"] = os.cpu_count()
    out["machine"] = platform.processor() or platform.machine()
    out.update(_cpu())
    out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
