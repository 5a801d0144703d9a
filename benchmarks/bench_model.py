"""WB-VIMA model benchmark: inference latency on the server path and the training step, one JSON line.

Inference (batch 1, 4096 points, T_o 2, DDIM 16): the path that serves, ``brs_jax.policy.Engine.run``
(what the server's worker and ``Policy`` call): a validated raw observation batched on the host, cropped and
normalised, only the newest step encoded with the previous step's cached tokens, the GPT and the 3 × 16
UNet steps with the sampler constants prepared once per checkpoint, the chunk back in numpy.
``infer_unprepared_p50_ms`` is the engine's step program with the constants computed inside each call.
Also timed: the full-window ``diffusion.sample`` (both steps encoded, what a cache-less server pays), the
encoder of one step (``networks.tokenize``, ``encode_step_p50_ms``) and the sampler from tokens alone.

Training (batch 64, 4096 points): loss + gradient + optax AdamW update (the reference's weight-decay mask
and global-norm clipping), jitted, with the PointNet's sparse (argmax) backward and with plain autodiff.
``*_bf16``: the opt-in bfloat16 PointNet (``pointnet_dtype``). ``peak_rss_mb`` is taken after the default training measurement (the autodiff runs need more memory;
``peak_rss_mb_end`` is the whole run's).

Every timing is a median after warm-up. Progress goes to stderr; stdout gets exactly one JSON line.

    python benchmarks/bench_model.py                  # everything (a few minutes on 2 cores)
    python benchmarks/bench_model.py --quick          # fewer repetitions, no unchunked-autodiff/bf16 training
    python benchmarks/bench_model.py --skip-train     # inference only
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import sys
import time

import jax
import numpy as np
import optax

from brs_jax import diffusion, layout, networks
from brs_jax.checkpoint import Bundle
from brs_jax.compile_cache import enable_compilation_cache
from brs_jax.normalize import NormStats
from brs_jax.observation import PHYSICAL_RANGES, validate_observation
from brs_jax.policy import Engine, batch_observations, cloud_bucket


def log(msg: str) -> None:
    print(f"[bench_model] {msg}", file=sys.stderr, flush=True)


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def timings_ms(fn, n: int, warmup: int) -> np.ndarray:
    """Wall time of ``fn()`` (which must block until its result is ready), after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return np.asarray(out)


def interleaved_ms(fns: dict, rounds: int = 5, warmup: int = 3) -> dict[str, np.ndarray]:
    """``{name: (fn, calls)}`` → wall times (ms) of each, the calls split over ``rounds`` rounds that visit
    every function in turn, so all of them see the same phases of this shared machine's speed."""
    out: dict[str, list] = {name: [] for name in fns}
    for fn, _ in fns.values():
        for _ in range(warmup):
            fn()
    for r in range(rounds):
        for name, (fn, calls) in fns.items():
            out[name].extend(timings_ms(fn, calls // rounds + (r < calls % rounds), warmup=0))
    return {name: np.asarray(v) for name, v in out.items()}


def raw_observation(rng: np.random.Generator, task: layout.TaskSpec, points: int) -> dict[str, np.ndarray]:
    """A raw observation inside the robot's ranges with a cloud of ``points`` in the crop box (as a robot
    that crops and downsamples sends it)."""
    obs = {k: rng.uniform(r.low, r.high).astype(np.float32).reshape(() if len(r.low) == 1 else -1)
           for k, r in PHYSICAL_RANGES.items()}  # fmt: skip
    obs["pointcloud/xyz"] = rng.uniform(task.pcd_xyz_min, task.pcd_xyz_max, (points, 3)).astype(np.float32)
    obs["pointcloud/rgb"] = rng.integers(0, 256, (points, 3), dtype=np.uint8)
    return obs


def bench_inference(cfg: networks.ModelConfig, raw_params: dict, n: int) -> dict:
    task = layout.REFERENCE_TASKS["put_items_onto_shelves"]
    engine = Engine(Bundle(raw_params, cfg, NormStats.reference(task)), max_points=cfg.num_points)
    rng = np.random.default_rng(0)
    frame0, frame1 = (
        validate_observation(raw_observation(rng, task, cfg.num_points), engine.spec) for _ in "01"
    )
    m = cloud_bucket(frame1, engine.point_buckets)
    # Keys drawn before timing, as a session's generator gives them.
    keys = iter(np.random.default_rng(2).integers(0, 2**32, (10 * n + 100, 1, 2), dtype=np.uint32))
    t = time.perf_counter()
    first = engine.run("observe", [frame0], engine.fresh_states(1), next(keys), m)
    log(f"engine compiled in {time.perf_counter() - t:.1f} s")
    history = first.state  # the PolicyState (tokens, count) after the first read

    def server_step() -> None:
        engine.run("infer", [frame1], history, next(keys), m)

    server_step()
    # The same step program with the constants computed inside each call (the plain params).
    raw = batch_observations([frame1], engine.spec.modality, m, 1)
    norm_keys = next(keys)
    normalized = jax.block_until_ready(jax.jit(engine.core.normalize)(raw, norm_keys))
    state = history
    unprepared = jax.jit(engine.core.act_normalized)

    def unprepared_step() -> None:
        jax.block_until_ready(unprepared(raw_params, state, normalized, next(keys)))

    unprepared_step()
    obs = networks.fake_obs(cfg, 1, jax.random.PRNGKey(1))
    tokens = jax.block_until_ready(networks.tokenize(cfg, raw_params, obs))
    step1 = {k: v[:, 1] for k, v in obs.items()}
    encode = jax.jit(networks.tokenize, static_argnums=0)
    jkeys = iter(list(jax.random.split(jax.random.PRNGKey(2), 10 * n + 100)))  # split before timing
    c = engine.constants
    times = interleaved_ms(
        {
            "infer": (server_step, n),
            "unprepared": (unprepared_step, max(n // 2, 10)),
            "full": (
                lambda: jax.block_until_ready(diffusion.sample(cfg, raw_params, obs, next(jkeys))),
                n // 2,
            ),
            "enc": (lambda: jax.block_until_ready(encode(cfg, raw_params, step1)), n // 2),
            "dec": (
                lambda: jax.block_until_ready(
                    diffusion.sample_from_tokens(cfg, raw_params, tokens, next(jkeys), c)
                ),
                n // 2,
            ),
        }
    )
    infer, unprep, full, enc, dec = (times[k] for k in ("infer", "unprepared", "full", "enc", "dec"))
    return {
        "infer_p50_ms": float(np.median(infer)),
        "infer_p90_ms": float(np.percentile(infer, 90)),
        "infer_calls": int(n),
        "infer_unprepared_p50_ms": float(np.median(unprep)),
        "infer_full_window_p50_ms": float(np.median(full)),
        "encode_step_p50_ms": float(np.median(enc)),
        "sample_from_tokens_p50_ms": float(np.median(dec)),
    }


def make_train_step(cfg: networks.ModelConfig, params: dict):
    # The reference's optimiser (spec d): AdamW(7e-4, wd 0.1 on the GPT matrices only), clip 1.0.
    opt = optax.chain(
        optax.clip_by_global_norm(1.0),
        optax.adamw(
            7e-4, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.1, mask=networks.weight_decay_mask(params)
        ),
    )

    @jax.jit
    def step(params: dict, opt_state: optax.OptState, batch: dict, key: jax.Array) -> tuple:
        (value, _), grads = jax.value_and_grad(lambda p: diffusion.loss(cfg, p, batch, key), has_aux=True)(
            params
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    return step, opt.init(params)


def time_train_steps(step, params: dict, opt_state: optax.OptState, batch: dict, n: int) -> np.ndarray:
    """Milliseconds per step for ``n`` steps after one warm-up step (the state carries over, as in training)."""
    state = {"p": params, "s": opt_state, "i": 1}

    def one() -> None:
        state["p"], state["s"], v = step(state["p"], state["s"], batch, jax.random.PRNGKey(state["i"]))
        state["i"] += 1
        jax.block_until_ready(v)

    return timings_ms(one, n, warmup=1)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_train(cfg: networks.ModelConfig, params: dict, batch_size: int, n: int, quick: bool) -> dict:
    """Default (sparse PointNet backward, chunked), then plain autodiff chunked and, unless ``quick``, plain
    autodiff in one batched PointNet pass (its better form: through the chunked loop autodiff stores every
    iteration's activations)."""
    batch = networks.fake_batch(cfg, batch_size, jax.random.PRNGKey(3))
    modes = [("", {}), ("_autodiff", {"pointnet_backward": "autodiff"})]
    if not quick:
        modes.append(
            ("_autodiff_unchunked", {"pointnet_backward": "autodiff", "pointnet_chunk": 2 * batch_size})
        )
        modes.append(("_bf16", {"pointnet_dtype": "bfloat16"}))
    out = {}
    for suffix, changes in modes:
        step, opt_state = make_train_step(dataclasses.replace(cfg, **changes), params)
        t = time.perf_counter()
        p, opt_state, value = step(params, opt_state, batch, jax.random.PRNGKey(0))
        jax.block_until_ready(value)
        log(f"train step{suffix or ' (default)'} compiled + first step in {time.perf_counter() - t:.1f} s")
        ms = time_train_steps(step, p, opt_state, batch, n)
        out[f"train_step_ms_b{batch_size}{suffix}"] = float(np.median(ms))
        out[f"train_samples_per_s_b{batch_size}{suffix}"] = float(batch_size / np.median(ms) * 1e3)
        if not suffix:  # ru_maxrss only grows: take it before the autodiff runs
            out["peak_rss_mb"] = peak_rss_mb()
        log(f"train step{suffix or ' (default)'} median {np.median(ms):.0f} ms over {n}")
        del step, opt_state, p
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="fewer repetitions (50 inference calls, 2 train steps)"
    )
    parser.add_argument("--skip-train", action="store_true", help="only the inference measurements")
    parser.add_argument("--train-batch", type=int, default=64, help="training batch size (default 64)")
    parser.add_argument(
        "--infer-calls", type=int, default=None, help="timed inference calls (default 100, quick 50)"
    )
    parser.add_argument(
        "--train-steps", type=int, default=None, help="timed train steps (default 4, quick 2)"
    )
    args = parser.parse_args(argv)
    enable_compilation_cache()
    cfg = networks.ModelConfig()
    params = networks.init(cfg, jax.random.PRNGKey(0))
    result = {
        "bench": "model",
        "device": f"{jax.devices()[0].platform}: {cpu_name()} ({os.cpu_count()} cores)",
        "jax": jax.__version__,
        "n_params": networks.count_params(params),
        "num_points": cfg.num_points,
        "ddim_steps": cfg.num_inference_steps,
        "load_avg_start": os.getloadavg()[0],
    }
    n_infer = args.infer_calls or (50 if args.quick else 100)
    log(f"inference: batch 1, {cfg.num_points} points, {n_infer} timed calls")
    result.update(bench_inference(cfg, params, n_infer))
    log("inference with the bfloat16 PointNet (opt-in, not the reference's numerics)")
    bf16 = bench_inference(dataclasses.replace(cfg, pointnet_dtype="bfloat16"), params, n_infer)
    keep = ("infer_p50_ms", "infer_p90_ms", "encode_step_p50_ms")
    result.update({f"{k}_bf16": v for k, v in bf16.items() if k in keep})
    if not args.skip_train:
        n_train = args.train_steps or (2 if args.quick else 4)
        log(f"training: batch {args.train_batch}, {n_train} timed steps per PointNet backward mode")
        result.update(bench_train(cfg, params, args.train_batch, n_train, args.quick))
    result.setdefault("peak_rss_mb", peak_rss_mb())
    result["peak_rss_mb_end"] = peak_rss_mb()
    result["load_avg_end"] = os.getloadavg()[0]
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
