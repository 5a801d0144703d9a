"""Speed of closed-loop evaluation (``brs_jax.evaluate``): policy + simulator in one jitted ``lax.scan``.

Prints one JSON line:
  control_steps_per_s  {batch: 10 Hz control steps/s of the policy's rollouts} — B environments × the
                       steps until the batch's last episode ended (the loop steps all B until then) / wall
                       time of ``Evaluator.run`` (sampling, the environment step, bookkeeping and the host
                       copy of the trajectory for videos)
  policy_time_share    {batch: 1 − t_noop / t_policy} — the share of a policy rollout's time spent in the
                       policy (its sampler and history); the no-op controller runs the same program and the
                       same physics with an action that costs nothing
  noop_control_steps_per_s, compile_s {batch: seconds}, plus the task, the model, the machine and its load.

The policy is the quick-start model (``configs/quickstart.py``) with freshly initialised weights unless
``--bundle`` names a trained one (same architecture, same cost per step). Every number is the median of ``--repeats`` timed runs after one warm-up run;
compiles are excluded (and reported).

    python benchmarks/bench_eval.py [--batches 1,16,64] [--repeats 3] [--bundle DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# isort: off
import brs_jax.sim  # noqa: F401  first: imports mujoco.mjx with its stdout notice sent to stderr

# isort: on
import jax
import numpy as np

from brs_jax import evaluate, networks, sim
from brs_jax.checkpoint import Bundle, load_bundle
from brs_jax.compile_cache import enable_compilation_cache
from brs_jax.experiment import load_job
from brs_jax.quickstart import DEFAULT_CONFIG


def _steps_per_s(ev: evaluate.Evaluator, name: str, params, repeats: int) -> tuple[float, float]:
    """Median control steps/s of one batch of controller ``name`` and the mean episode length. The loop
    steps every environment of the batch until its last episode ends, so B × the longest episode are the
    steps simulated."""
    ev.run(name, params, ev.batch_size)  # warm-up
    rates, lengths = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        ro = ev.run(name, params, ev.batch_size)
        dt = time.perf_counter() - t
        rates.append(ev.batch_size * int(ro.episodes["length"].max()) / dt)
        lengths.append(float(ro.episodes["length"].mean()))
    return float(np.median(rates)), float(np.mean(lengths))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="1,16,64", help="comma-separated batch sizes (default 1,16,64)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (default 3)")
    p.add_argument("--bundle", help="a trained bundle (default: the quick-start model, freshly initialised)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="quick-start config for the default model")
    args = p.parse_args()
    enable_compilation_cache()

    job, experiment = load_job(args.config)
    env = sim.make(job.task)
    if args.bundle:
        bundle = load_bundle(args.bundle)
    else:
        params = networks.init(experiment.model, jax.random.key(0))
        bundle = Bundle(params, experiment.model, env.norm_stats, {"source": "bench_eval (untrained)"})

    steps, noop_steps, share, compile_s, lengths = {}, {}, {}, {}, {}
    for b in (int(x) for x in args.batches.split(",")):
        ev = evaluate.Evaluator.for_bundle(env, bundle, b, baselines=(evaluate.NOOP,))
        compile_s[b] = round(ev.compile(bundle.params), 1)
        pol, lengths[b] = _steps_per_s(ev, evaluate.POLICY, bundle.params, args.repeats)
        noop, _ = _steps_per_s(ev, evaluate.NOOP, bundle.params, args.repeats)
        steps[b], noop_steps[b] = round(pol, 1), round(noop, 1)
        share[b] = round(max(0.0, 1.0 - pol / noop), 3)  # per step: 1 − t_noop / t_policy

    m = bundle.model_config
    print(
        json.dumps(
            {
                "control_steps_per_s": steps,
                "policy_time_share": share,
                "noop_control_steps_per_s": noop_steps,
                "compile_s": compile_s,
                "task": job.task,
                "episode_steps": env.episode_steps,
                "policy_mean_episode_length": lengths,
                "model": {
                    "source": args.bundle or f"{Path(args.config).name} (untrained)",
                    "params": networks.count_params(bundle.params),
                    "obs_modality": m.obs_modality,
                    "embed_dim": m.embed_dim,
                    "unet_down_dims": list(m.unet_down_dims),
                    "num_inference_steps": m.num_inference_steps,
                },
                "repeats": args.repeats,
                "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
                "devices": [str(d) for d in jax.devices()],
                "load_avg": [round(x, 2) for x in os.getloadavg()],
            }
        )
    )


if __name__ == "__main__":
    main()
