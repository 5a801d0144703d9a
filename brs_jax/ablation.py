"""The paper's simulated ablation: every model variant × several seeds, trained on the same demonstrations
and evaluated closed-loop on the same episodes; ``python -m brs_jax.ablation``.

    python -m brs_jax.ablation --config configs/ablation_wipe.py --out runs/ablation_wipe

The config file defines ``get_config()`` (the base experiment), ``VARIANTS`` (name → ``path=value``
overrides, applied on top of the base), ``LABELS``, ``TASK``, ``DEMOS``, ``SEEDS``, ``EVAL_EPISODES`` and
``EVAL_BATCH``; flags override the counts. What it does, in order:

1. **Demonstrations**, once: ``DEMOS`` expert episodes of ``TASK`` (collector seeds 0, 1, …) into
   ``OUT/demos.h5`` unless ``--data`` names existing files. Every run trains on them.
2. **Runs**, seed-major (all variants of seed 0, then seed 1, …, so an early stop leaves comparable
   variants): ``brs_jax.train.train`` in ``OUT/runs/<variant>/seed<k>`` with ``train.seed = data.seed = k``
   (so the variants of one seed see the same split and batch order), the EMA params saved as a bundle
   there, then ``EVAL_EPISODES`` rollouts with ``brs_jax.evaluate`` on episodes ``evaluate.DEFAULT_SEED …``,
   the same for every run. One evaluator per variant is compiled once and reused for its seeds (the params
   are an argument of the compiled program). Each finished run writes ``result.json`` atomically; a rerun
   skips finished runs and resumes an interrupted training from its last checkpoint.
3. **Speed**, measured in the same process: training steps/s from ``metrics.csv`` (the median over the
   logging intervals, so compilation and a resume's restart are excluded), inference latency of one action chunk at batch 1
   (median of ``INFERENCE_REPEATS`` calls of ``diffusion.sample`` after a warm-up), and the evaluator's
   simulated env-steps/s.
4. **Reference controllers** (the task's scripted expert and the no-op hold-still) on the same episodes.
5. **Outputs**: ``OUT/results.json`` (every run and the per-variant aggregate), ``OUT/table.md`` and
   ``OUT/ablation.png`` (mean ± standard deviation of the success rate over seeds, seeds as dots, like the
   paper's figure).

"Bands apart" means ``mean_a − std_a > mean_b + std_b`` with the sample standard deviation (ddof 1) over
seeds; ``results.json`` states each ordering check the paper's claim needs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

RESULT_NAME = "result.json"
SPEED_NAME = "speed.json"
INFERENCE_REPEATS = 20
# The paper's claims: (better, worse) pairs whose 1-sigma bands must be apart.
CLAIMS = (("wbvima", "no_ar"), ("wbvima", "no_attn"))


# --- the experiment definition ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AblationSpec:
    """What to run: the base experiment, the variants' overrides and the counts."""

    base: Any  # brs_jax.experiment.ExperimentConfig
    variants: Mapping[str, tuple[str, ...]]
    labels: Mapping[str, str]
    task: str
    demos: int
    seeds: tuple[int, ...]
    eval_episodes: int
    eval_batch: int

    def run_config(self, variant: str, seed: int, data_paths: Sequence[str]) -> Any:
        """The experiment config of one run: base + the variant's overrides + seed and data."""
        from brs_jax import config as config_lib

        if variant not in self.variants:
            raise KeyError(f"unknown variant {variant!r}; the config defines {list(self.variants)}")
        overrides = [*self.variants[variant], f"train.seed={seed}", f"data.seed={seed}"]
        cfg = config_lib.apply_overrides(self.base, overrides)
        return config_lib.replace_path(cfg, "data.paths", tuple(str(p) for p in data_paths))


def load_spec(path: str | Path, overrides: Sequence[str] = ()) -> AblationSpec:
    """Read an ablation config file (module docstring); ``overrides`` apply to every variant's base."""
    from brs_jax import config as config_lib

    module = config_lib.import_config_module(path)
    required = ("get_config", "VARIANTS", "TASK", "DEMOS", "SEEDS", "EVAL_EPISODES", "EVAL_BATCH")
    missing = [name for name in required if not hasattr(module, name)]
    if missing:
        raise AttributeError(f"ablation config {str(path)!r} lacks {', '.join(missing)}")
    base = config_lib.apply_overrides(module.get_config(), overrides)
    variants = {k: tuple(v) for k, v in module.VARIANTS.items()}
    for name, ovr in variants.items():  # fail now, not after hours of other variants
        try:
            config_lib.apply_overrides(base, ovr)
        except config_lib.ConfigError as e:
            raise config_lib.ConfigError(f"{path}: variant {name!r}: {e}") from e
    labels = dict(getattr(module, "LABELS", {}))
    return AblationSpec(
        base=base,
        variants=variants,
        labels={k: labels.get(k, k) for k in variants},
        task=str(module.TASK),
        demos=int(module.DEMOS),
        seeds=tuple(int(s) for s in module.SEEDS),
        eval_episodes=int(module.EVAL_EPISODES),
        eval_batch=int(module.EVAL_BATCH),
    )


# --- measurements ---------------------------------------------------------------------------------------------
def _train_loss_rows(workdir: str | Path) -> list[dict[str, str]]:
    """The ``train/loss`` rows of a run's ``metrics.csv``, in logging order."""
    from brs_jax.metrics import CSV_NAME, read_csv

    return [r for r in read_csv(Path(workdir) / CSV_NAME) if r["name"] == "train/loss"]


def train_steps_per_second(workdir: str | Path) -> float | None:
    """Optimizer steps/s of a run: the median over the intervals between consecutive ``train/loss`` rows
    of ``metrics.csv``, so neither the compile before the first row nor the restart gap of a resumed run
    counts; None with fewer than two rows."""
    rows = _train_loss_rows(workdir)
    steps = np.array([int(r["step"]) for r in rows])
    times = np.array([float(r["wall_time"]) for r in rows])
    ok = (np.diff(times) > 0) & (np.diff(steps) > 0)
    if not ok.any():
        return None
    return float(np.median(np.diff(steps)[ok] / np.diff(times)[ok]))


def final_train_loss(workdir: str | Path) -> float | None:
    """The last logged ``train/loss``."""
    rows = _train_loss_rows(workdir)
    return float(rows[-1]["value"]) if rows else None


def inference_latency_ms(model_cfg: Any, params: Any, repeats: int = INFERENCE_REPEATS) -> float:
    """Median wall time (ms) of one action chunk at batch 1 (``diffusion.sample``), after a warm-up call."""
    import jax

    from brs_jax import diffusion, networks

    obs = jax.device_put(networks.fake_obs(model_cfg, 1))
    key = jax.random.key(0)
    jax.block_until_ready(diffusion.sample(model_cfg, params, obs, key))
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(diffusion.sample(model_cfg, params, obs, jax.random.fold_in(key, i)))
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def measure_speed(spec: AblationSpec, *, steps: int = 30, repeats: int = INFERENCE_REPEATS) -> dict[str, Any]:
    """Every variant's train step (batch ``spec.base.train.batch_size``) and batch-1 inference, back to back
    in this process: after a warm-up, the median of ``steps`` train steps and of ``repeats`` samples.
    Comparable between variants (same process, same minute), unlike the runs' own steps/s, which depend on
    what else the machine ran meanwhile."""
    import jax

    from brs_jax import networks
    from brs_jax.train import build_programs, make_mesh, step_key

    out: dict[str, Any] = {}
    mesh = make_mesh(jax.devices()[:1])
    for name in spec.variants:
        cfg = spec.run_config(name, 0, ("unused.h5",))
        programs = build_programs(cfg, mesh)
        state = programs.init(jax.random.key_data(jax.random.key(0)))
        batch = jax.device_put(networks.fake_batch(cfg.model, cfg.train.batch_size, jax.random.key(1)))
        for i in range(2):  # compile + one more warm-up step
            state, metrics = programs.step(state, batch, step_key(state.rng, i))
        jax.block_until_ready(metrics)
        times = []
        for i in range(steps):
            t0 = time.perf_counter()
            state, metrics = programs.step(state, batch, step_key(state.rng, i + 2))
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - t0)
        step_s = float(np.median(times))
        out[name] = {
            "params": networks.count_params(state.params),
            "train_step_ms": 1000.0 * step_s,
            "train_steps_per_s": 1.0 / step_s,
            "train_samples_per_s": cfg.train.batch_size / step_s,
            "inference_ms": inference_latency_ms(cfg.model, state.params, repeats),
        }
    return {"variants": out, "steps": steps, "repeats": repeats, "load_avg_1m_at_end": os.getloadavg()[0]}


# --- aggregation, table, plot ---------------------------------------------------------------------------
def aggregate(
    spec: AblationSpec,
    runs: Mapping[str, Mapping[int, Mapping[str, Any]]],
    speed: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Per variant: success mean ± std (ddof 1) over its finished seeds, sub-task means, parameters and
    speeds (the runs' means, and :func:`measure_speed`'s back-to-back numbers where ``speed`` is given);
    plus the ordering checks of :data:`CLAIMS` (None where a variant has fewer than two seeds)."""
    variants: dict[str, Any] = {}
    for name in spec.variants:
        done = runs.get(name, {})
        if not done:
            continue
        rs = [done[s] for s in sorted(done)]
        succ = np.array([r["success"] for r in rs], np.float64)

        def mean_of(key: str, rows: list = rs) -> float | None:
            vals = [r[key] for r in rows if r.get(key) is not None]
            return float(np.mean(vals)) if vals else None

        sub_names = list(rs[0]["sub_task_success"])
        variants[name] = {
            "label": spec.labels[name],
            "seeds": sorted(done),
            "success_per_seed": succ.tolist(),
            "success_mean": float(succ.mean()),
            "success_std": float(succ.std(ddof=1)) if len(succ) > 1 else None,
            "sub_task_success_mean": {
                k: float(np.mean([r["sub_task_success"][k] for r in rs])) for k in sub_names
            },
            "params": rs[0]["params"],
            "train_steps_per_s": mean_of("train_steps_per_s"),
            "train_samples_per_s": mean_of("train_samples_per_s"),
            "inference_ms": mean_of("inference_ms"),
            "eval_env_steps_per_s": mean_of("eval_env_steps_per_s"),
            "final_train_loss": mean_of("final_train_loss"),
            "speed": (speed or {}).get("variants", {}).get(name),
        }
    claims = []
    for better, worse in CLAIMS:
        a, b = variants.get(better), variants.get(worse)
        apart = None
        if a and b and a["success_std"] is not None and b["success_std"] is not None:
            apart = a["success_mean"] - a["success_std"] > b["success_mean"] + b["success_std"]
        claims.append({
            "better": better,
            "worse": worse,
            "mean_better": a["success_mean"] if a else None,
            "mean_worse": b["success_mean"] if b else None,
            "mean_ordered": (a["success_mean"] > b["success_mean"]) if a and b else None,
            "one_sigma_apart": apart,
        })  # fmt: skip
    return {"variants": variants, "claims": claims}


def _fmt(x: float | None, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def markdown_table(agg: Mapping[str, Any], references: Mapping[str, Any] | None = None) -> str:
    """The results as a markdown table (success in %, mean ± std over seeds). Speeds: the runs' own mean
    steps/s and inference latency, and where :func:`measure_speed` ran, its back-to-back numbers."""
    back = any(v.get("speed") for v in agg["variants"].values())
    extra = " train steps/s back-to-back | inference ms back-to-back |" if back else ""
    rows = [
        "| variant | seeds | success % (mean ± std) | per seed | touched % | reached % | params | "
        f"train steps/s in runs | inference ms/chunk in runs |{extra} final loss |",
        "|---|" * 1 + "---|" * (9 + 2 * back),
    ]
    for v in agg["variants"].values():
        std = "" if v["success_std"] is None else f" ± {100 * v['success_std']:.1f}"
        per_seed = ", ".join(f"{100 * s:.0f}" for s in v["success_per_seed"])
        sub = v["sub_task_success_mean"]
        fast = v.get("speed") or {}
        cells = f" {_fmt(fast.get('train_steps_per_s'), '.2f')} | {_fmt(fast.get('inference_ms'), '.1f')} |"
        rows.append(
            f"| {v['label']} | {len(v['seeds'])} | {100 * v['success_mean']:.1f}{std} | {per_seed} | "
            f"{_fmt(100 * sub.get('touched', float('nan')), '.0f')} | "
            f"{_fmt(100 * sub.get('reached', float('nan')), '.0f')} | {v['params']:,} | "
            f"{_fmt(v['train_steps_per_s'], '.2f')} | {_fmt(v['inference_ms'], '.1f')} |"
            f"{cells if back else ''} {_fmt(v['final_train_loss'], '.3g')} |"
        )
    for name, ref in (references or {}).items():
        sub = ref["sub_task_success"]
        rows.append(
            f"| {name} (reference) | – | {100 * ref['success']:.1f} | – | "
            f"{100 * sub.get('touched', float('nan')):.0f} | {100 * sub.get('reached', float('nan')):.0f} | "
            + " | ".join(["–"] * (4 + 2 * back))
            + " |"
        )
    lines = ["\n".join(rows), ""]
    for c in agg["claims"]:
        lines.append(
            f"* {c['better']} > {c['worse']}: means {_fmt(c['mean_better'], '.3f')} vs "
            f"{_fmt(c['mean_worse'], '.3f')}, ordered: {c['mean_ordered']}, 1-σ bands apart: "
            f"{c['one_sigma_apart']}"
        )
    return "\n".join(lines) + "\n"


def plot(agg: Mapping[str, Any], path: str | Path, title: str = "") -> Path:
    """Bars of the mean success rate with ±1 std error bars, one dot per seed (the paper's figure)."""
    from brs_jax.figures import pyplot, save_figure

    plt = pyplot()

    vs = list(agg["variants"].values())
    x = np.arange(len(vs))
    means = np.array([100 * v["success_mean"] for v in vs])
    stds = np.array([100 * (v["success_std"] or 0.0) for v in vs])
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(vs), 3.8))
    colors = plt.get_cmap("tab10")(np.arange(len(vs)))
    ax.bar(x, means, 0.6, yerr=stds, capsize=5, color=colors, alpha=0.8, edgecolor="black", linewidth=0.6)
    for i, v in enumerate(vs):
        pts = 100 * np.asarray(v["success_per_seed"])
        jitter = np.linspace(-0.12, 0.12, len(pts)) if len(pts) > 1 else np.zeros(1)
        ax.scatter(i + jitter, pts, s=12, color="black", zorder=3)
        ax.text(i + 0.32, means[i], f"{means[i]:.1f}", va="center", fontsize=9)
    ax.set_xticks(
        x, [v["label"].replace(" w/o ", "\nw/o ") + f"\n(n = {len(v['seeds'])})" for v in vs], fontsize=8
    )
    top = max(float(np.max(means + stds)), max(100 * max(v["success_per_seed"]) for v in vs))
    ax.set_ylim(0, min(108.0, 1.2 * top + 5))
    ax.set_ylabel("success rate % (mean ± std over seeds)")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path, dpi=110)


# --- the runner ---------------------------------------------------------------------------------------------
def read_results(out: str | Path, spec: AblationSpec) -> dict[str, dict[int, dict[str, Any]]]:
    """The finished runs under ``OUT/runs``: variant → seed → result."""
    runs: dict[str, dict[int, dict[str, Any]]] = {}
    for name in spec.variants:
        for seed in spec.seeds:
            path = Path(out) / "runs" / name / f"seed{seed}" / RESULT_NAME
            if path.is_file():
                runs.setdefault(name, {})[seed] = json.loads(path.read_text())
    return runs


class Runner:
    """Trains and evaluates runs of one ablation, keeping one compiled evaluator per variant."""

    def __init__(self, spec: AblationSpec, out: str | Path, data_paths: Sequence[str]) -> None:
        from brs_jax import evaluate

        self.spec = spec
        self.out = Path(out)
        self.data_paths = tuple(str(p) for p in data_paths)
        self.env = evaluate.make_env_for_data(self.data_paths)
        self._evaluators: dict[str, Any] = {}

    def workdir(self, variant: str, seed: int) -> Path:
        return self.out / "runs" / variant / f"seed{seed}"

    def _evaluator(self, variant: str, bundle: Any) -> Any:
        from brs_jax import evaluate

        if variant not in self._evaluators:
            self._evaluators[variant] = evaluate.Evaluator.for_bundle(
                self.env, bundle, self.spec.eval_batch, baselines=()
            )
        return self._evaluators[variant]

    def run(self, variant: str, seed: int) -> dict[str, Any]:
        """Train (or resume) and evaluate one run; writes and returns its ``result.json``."""
        from brs_jax import evaluate, networks
        from brs_jax.atomic import write_text_atomic
        from brs_jax.checkpoint import Bundle, CheckpointStore, checkpoint_dir, save_bundle
        from brs_jax.train import train

        cfg = self.spec.run_config(variant, seed, self.data_paths)
        workdir = self.workdir(variant, seed)
        workdir.mkdir(parents=True, exist_ok=True)
        resume = False
        if checkpoint_dir(workdir).is_dir():
            store = CheckpointStore(workdir, read_only=True)
            try:
                resume = store.latest_step() is not None
            finally:
                store.close()
        t0 = time.perf_counter()
        result = train(cfg, workdir, resume=resume)
        if result.interrupted:
            raise KeyboardInterrupt(f"training of {variant} seed {seed} was interrupted; rerun to resume")
        train_seconds = time.perf_counter() - t0
        state = result.state
        params = state.ema_params if cfg.train.ema else state.params
        bundle = Bundle(params, cfg.model, result.norm_stats, {"step": result.step, "ema": cfg.train.ema})
        save_bundle(workdir / "bundle", bundle, overwrite=True)

        evaluator = self._evaluator(variant, bundle)
        compile_seconds = evaluator.compile(params)
        ro = evaluator.run(evaluate.POLICY, params, self.spec.eval_episodes, evaluate.DEFAULT_SEED)
        rep = ro.summary()
        steps_s = train_steps_per_second(workdir)
        record = {
            "variant": variant,
            "seed": seed,
            "success": rep["entire_task_success"],
            "sub_task_success": rep["sub_task_success"],
            "safety": {k: v["mean_steps"] for k, v in rep["safety"].items()},
            "episode_length": rep["episode_length"]["mean"],
            "episodes": rep["episodes"],
            "eval_seeds": rep["seeds"],
            "per_episode_success": rep["per_episode"]["success"],
            "params": networks.count_params(params),
            "train_steps": result.step,
            "train_seconds": round(train_seconds, 1),
            "train_steps_per_s": steps_s,
            "train_samples_per_s": None if steps_s is None else steps_s * cfg.train.batch_size,
            "final_train_loss": final_train_loss(workdir),
            "inference_ms": inference_latency_ms(cfg.model, params),
            "eval_seconds": round(ro.seconds, 2),
            "eval_compile_seconds": round(compile_seconds, 1),
            "eval_env_steps_per_s": float(np.sum(ro.episodes["length"]) / ro.seconds),
            "resumed": resume,
            "load_avg_1m": os.getloadavg()[0],  # other work on the machine slows every speed above
        }
        write_text_atomic(workdir / RESULT_NAME, json.dumps(record, indent=1))
        return record

    def references(self) -> dict[str, Any]:
        """The expert and the no-op controller on the same episodes (``OUT/references.json``, cached)."""
        from brs_jax import evaluate
        from brs_jax.atomic import write_text_atomic

        path = self.out / "references.json"
        if path.is_file():
            return json.loads(path.read_text())
        ev = evaluate.Evaluator.for_bundle(self.env, None, self.spec.eval_batch)
        refs = {}
        for name in (evaluate.EXPERT, evaluate.NOOP):
            rep = ev.run(name, None, self.spec.eval_episodes, evaluate.DEFAULT_SEED).summary()
            refs[name] = {"success": rep["entire_task_success"], "sub_task_success": rep["sub_task_success"]}
        write_text_atomic(path, json.dumps(refs, indent=1))
        return refs


def write_report(spec: AblationSpec, out: str | Path, references: Mapping[str, Any] | None = None) -> dict:
    """``OUT/results.json``, ``OUT/table.md`` and ``OUT/ablation.png`` from the finished runs (and
    ``OUT/speed.json`` where ``--measure-speed`` wrote it)."""
    from brs_jax import config as config_lib
    from brs_jax.atomic import write_text_atomic

    out = Path(out)
    runs = read_results(out, spec)
    speed_path = out / SPEED_NAME
    speed = json.loads(speed_path.read_text()) if speed_path.is_file() else None
    agg = aggregate(spec, runs, speed)
    report = {
        "base_config": config_lib.to_dict(spec.base),
        "variants_overrides": {k: list(v) for k, v in spec.variants.items()},
        "seeds": list(spec.seeds),
        "eval_episodes": spec.eval_episodes,
        "references": dict(references or {}),
        "speed": speed,
        **agg,
        "runs": {v: {str(s): r for s, r in d.items()} for v, d in runs.items()},
    }
    write_text_atomic(out / "results.json", json.dumps(report, indent=1))
    write_text_atomic(out / "table.md", markdown_table(agg, references))
    if agg["variants"]:
        n = spec.eval_episodes
        plot(agg, out / "ablation.png", f"{spec.task}: n seeds × {n} rollouts each")
    return report


def collect_demos(spec: AblationSpec, path: Path) -> None:
    """``spec.demos`` expert demonstrations of ``spec.task`` (seeds 0, 1, …) into ``path``."""
    from brs_jax import sim
    from brs_jax.sim import collect

    res = collect.collect(sim.make(spec.task), spec.demos, path, seed=0)
    print(
        f"wrote {path}: {res.episodes} episodes, expert success {res.successes}/{res.attempted}, "
        f"{res.seconds:.0f} s",
        file=sys.stderr,
    )


def run_ablation(
    spec: AblationSpec,
    out: str | Path,
    *,
    data: Sequence[str] = (),
    variants: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    references: bool = True,
) -> dict[str, Any]:
    """Everything of the module docstring; returns the report. Finished runs are skipped. ``variants`` and
    ``seeds`` restrict what runs (e.g. two processes sharing the seeds); the report covers every finished
    run of ``spec``."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not data:
        demo_path = out / "demos.h5"
        if not demo_path.is_file():
            collect_demos(spec, demo_path)
        data = (str(demo_path),)
    names = list(variants or spec.variants)
    unknown = [v for v in names if v not in spec.variants]
    if unknown:
        raise KeyError(f"unknown variants {unknown}; the config defines {list(spec.variants)}")
    runner = Runner(spec, out, data)
    run_seeds = list(spec.seeds if seeds is None else seeds)
    jobs = [(v, s) for s in run_seeds for v in names]
    todo = [(v, s) for v, s in jobs if not (runner.workdir(v, s) / RESULT_NAME).is_file()]
    bar = tqdm(
        total=len(jobs), initial=len(jobs) - len(todo), desc="ablation runs", unit="run", file=sys.stderr
    )
    refs = runner.references() if references else None
    for v, s in todo:
        bar.set_postfix_str(f"{v} seed {s}")
        rec = runner.run(v, s)
        bar.update(1)
        bar.write(f"{v} seed {s}: success {rec['success']:.2f}, {rec['train_steps_per_s'] or 0:.2f} steps/s")
        write_report(spec, out, refs)
    bar.close()
    return write_report(spec, out, refs)


# --- command line ---------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.ablation",
        description="Train every variant of an ablation config with several seeds on the same "
        "demonstrations, evaluate each closed-loop, and write results.json, table.md and ablation.png. "
        "Rerunning the same command skips finished runs and resumes interrupted ones.",
    )
    p.add_argument("--config", required=True, help="ablation config file, e.g. configs/ablation_wipe.py")
    p.add_argument("--out", required=True, help="output directory (demos, runs, results)")
    p.add_argument("--data", nargs="*", default=(), help="training files to use instead of collecting demos")
    p.add_argument("--variants", help="comma-separated subset of the config's VARIANTS (default: all)")
    p.add_argument("--seeds", type=int, help="use the config's first N seeds")
    p.add_argument(
        "--run-seeds",
        help="comma-separated seeds (of those used) to run in this process; the report covers all finished runs",
    )
    p.add_argument("--episodes", type=int, help="rollouts per run (default: the config's EVAL_EPISODES)")
    p.add_argument("--eval-batch", type=int, help="environments per evaluation batch (default: EVAL_BATCH)")
    p.add_argument("--demos", type=int, help="demonstrations to collect (default: the config's DEMOS)")
    p.add_argument("--no-references", action="store_true", help="skip the expert/no-op reference rollouts")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from finished runs")
    p.add_argument(
        "--measure-speed",
        action="store_true",
        help="time every variant's train step and inference back to back (OUT/speed.json, one JSON line on "
        "stdout; run it on a quiet machine), then rewrite the report",
    )
    p.add_argument("overrides", nargs="*", help="path=value overrides of the base experiment (every variant)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from brs_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    spec = load_spec(args.config, args.overrides)
    changes: dict[str, Any] = {}
    if args.seeds is not None:
        if not 1 <= args.seeds <= len(spec.seeds):
            raise SystemExit(f"error: --seeds must be in 1…{len(spec.seeds)}, got {args.seeds}")
        changes["seeds"] = spec.seeds[: args.seeds]
    for flag, name in (("episodes", "eval_episodes"), ("eval_batch", "eval_batch"), ("demos", "demos")):
        if getattr(args, flag) is not None:
            if getattr(args, flag) < 1:
                raise SystemExit(f"error: --{flag.replace('_', '-')} must be >= 1")
            changes[name] = getattr(args, flag)
    spec = dataclasses.replace(spec, **changes)
    variants = args.variants.split(",") if args.variants else None
    if args.measure_speed:
        from brs_jax.atomic import write_text_atomic

        Path(args.out).mkdir(parents=True, exist_ok=True)
        speed = measure_speed(spec)
        write_text_atomic(Path(args.out) / SPEED_NAME, json.dumps(speed, indent=1))
        print(json.dumps(speed))
    if args.report_only or args.measure_speed:
        refs_path = Path(args.out) / "references.json"
        refs = json.loads(refs_path.read_text()) if refs_path.is_file() else None
        write_report(spec, args.out, refs)
    else:
        try:
            run_seeds = [int(x) for x in args.run_seeds.split(",")] if args.run_seeds else None
            bad = [x for x in run_seeds or () if x not in spec.seeds]
            if bad:
                raise SystemExit(f"error: --run-seeds {bad} are not among the seeds {list(spec.seeds)}")
            run_ablation(
                spec,
                args.out,
                data=args.data,
                variants=variants,
                seeds=run_seeds,
                references=not args.no_references,
            )
        except KeyboardInterrupt as e:
            print(f"stopped: {e}; rerun the same command to continue", file=sys.stderr)
            return 130
    if not args.measure_speed:  # its stdout is the one JSON line
        print((Path(args.out) / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
