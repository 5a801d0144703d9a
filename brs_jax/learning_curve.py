"""The learning curve of one training run: validation loss and closed-loop success against training steps.

Every kept checkpoint of ``--workdir`` is exported to a bundle and evaluated on the same held-out episodes
with one compiled rollout program (the params are its argument, so the program compiles once for the whole
curve); the validation metrics come from the run's ``metrics.csv``. Results are written after every
checkpoint (``curve.json``), so an interrupted run resumes where it stopped, and ``curve.png`` shows both
panels. Keep the checkpoints you want on the curve: ``train.keep`` (latest N kept) and
``train.checkpoint_every`` decide which steps exist.

    python -m brs_jax.learning_curve --workdir runs/lb_train --episodes 100 --batch 50
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from brs_jax import checkpoint, metrics

VAL_METRICS = ("val/diffusion_loss", "val/l1")


def validation_curve(workdir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``{metric: [(step, value), …]}`` of the validation metrics in ``workdir``'s ``metrics.csv``."""
    path = Path(workdir) / metrics.CSV_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics.csv in the training workdir {workdir}")
    out: dict[str, list[tuple[int, float]]] = {k: [] for k in VAL_METRICS}
    for row in metrics.read_csv(path):
        if row["name"] in out:
            out[row["name"]].append((int(row["step"]), float(row["value"])))
    return {k: sorted(v) for k, v in out.items()}


def checkpoint_steps(workdir: str | Path) -> list[int]:
    store = checkpoint.CheckpointStore(workdir, read_only=True)
    try:
        return store.all_steps()
    finally:
        store.close()


def learning_curve(
    workdir: str | Path,
    out: str | Path,
    *,
    task: str | None = None,
    episodes: int = 100,
    batch_size: int = 50,
    seed: int | None = None,
    steps: Sequence[int] | None = None,
    ema: bool | None = None,
    progress: bool = False,
    evaluator: Any = None,
) -> dict[str, Any]:
    """Evaluate the checkpoints ``steps`` (default: all kept) of ``workdir``; returns and writes
    ``OUT/curve.json`` ({"success": {step: report}, "val": validation_curve}) and ``OUT/curve.png``.
    A step already in ``OUT/curve.json`` with the same episodes and seed is not evaluated again;
    ``evaluator`` reuses a compiled :class:`brs_jax.evaluate.Evaluator` with a policy of this model."""
    from brs_jax import evaluate, sim
    from brs_jax.atomic import write_text_atomic

    workdir, out = Path(workdir), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seed = evaluate.DEFAULT_SEED if seed is None else seed
    kept = checkpoint_steps(workdir)
    steps = list(kept if steps is None else steps)
    missing = sorted(set(steps) - set(kept))
    if missing:
        raise checkpoint.CheckpointError(
            f"checkpoints {missing} are not in {workdir}/checkpoints (kept: {kept})"
        )
    curve_path = out / "curve.json"
    done: dict[str, Any] = json.loads(curve_path.read_text()) if curve_path.is_file() else {}
    runs = {
        s: r
        for s, r in done.get("success", {}).items()
        if r.get("episodes") == episodes and r.get("first_seed") == seed
    }
    val = validation_curve(workdir)  # the run's metrics.csv: read once, it does not change here

    def save() -> dict[str, Any]:
        result = {"success": dict(sorted(runs.items(), key=lambda kv: int(kv[0]))), "val": val}
        write_text_atomic(curve_path, json.dumps(result, indent=1))
        return result

    for step in steps:
        if str(step) in runs:
            continue
        bundle = checkpoint.export_bundle(
            workdir, out / "bundles" / f"step_{step}", ema=ema, step=step, overwrite=True
        )
        if evaluator is None:
            data_paths = bundle.meta["experiment_config"]["data"]["paths"]
            env = sim.make(task) if task is not None else evaluate.make_env_for_data(data_paths)
            evaluator = evaluate.Evaluator.for_bundle(env, bundle, batch_size, baselines=())
        rep = evaluator.run(evaluate.POLICY, bundle.params, episodes, seed, progress=progress).summary()
        # Through JSON, so a fresh report equals the one a rerun reads back (tuples become lists).
        runs[str(step)] = json.loads(json.dumps(rep | {"first_seed": seed, "ema": bundle.meta["ema"]}))
        save()
        print(
            f"step {step}: {rep['entire_task_success']:.1%} entire-task success over {episodes} episodes",
            flush=True,
        )
    result = save()
    plot_curve(
        result, out / "curve.png", title=f"{workdir.name}: {episodes} held-out episodes per checkpoint"
    )
    return result


def plot_curve(result: Mapping[str, Any], path: str | Path, title: str = "") -> Path:
    """Two panels over training steps: validation loss / L1, and entire-task success with Wilson 95 %."""
    import numpy as np

    from brs_jax.figures import pyplot, save_figure

    plt = pyplot()
    fig, (ax_v, ax_s) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, points in result["val"].items():
        if points:
            s, v = np.array(points).T
            ax_v.plot(s, v, marker=".", label=name)
    ax_v.set_xlabel("training step")
    ax_v.set_ylabel("validation metric")
    ax_v.set_yscale("log")
    ax_v.grid(alpha=0.3)
    ax_v.legend(fontsize=8)
    runs = result["success"]
    if runs:
        steps = np.array([int(s) for s in runs])
        rate = np.array([r["entire_task"]["rate"] for r in runs.values()])
        lo = np.array([r["entire_task"]["ci95"][0] for r in runs.values()])
        hi = np.array([r["entire_task"]["ci95"][1] for r in runs.values()])
        ax_s.errorbar(steps, rate, yerr=[rate - lo, hi - rate], marker="o", capsize=3, label="entire task")
        for sub in next(iter(runs.values()))["sub_tasks"]:
            ax_s.plot(
                steps, [r["sub_tasks"][sub]["rate"] for r in runs.values()], ls="--", alpha=0.6, label=sub
            )
    ax_s.set_xlabel("training step")
    ax_s.set_ylabel("closed-loop success (95 % Wilson CI)")
    ax_s.set_ylim(0, 1.05)
    ax_s.grid(alpha=0.3)
    ax_s.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path, dpi=100)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.learning_curve",
        description="Validation loss and closed-loop success of every kept checkpoint of a training run "
        "(curve.json, curve.png). Rerun to continue an interrupted curve.",
    )
    p.add_argument(
        "--workdir", required=True, help="training workdir (the one given to python -m brs_jax.train)"
    )
    p.add_argument("--out", help="output directory (default: WORKDIR/learning_curve)")
    p.add_argument("--task", help="simulated task (default: the task the training data was collected on)")
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes per checkpoint (default 100)")
    p.add_argument("--batch", type=int, default=50, help="environments simulated together (default 50)")
    p.add_argument("--seed", type=int, help="first episode seed (default: the evaluator's, 100000)")
    p.add_argument("--steps", type=int, nargs="+", help="checkpoint steps to evaluate (default: all kept)")
    p.add_argument("--no-ema", action="store_true", help="evaluate the raw params even if the run kept EMA")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)  # orbax's read-only notices, once per checkpoint
    out = Path(args.out) if args.out else Path(args.workdir) / "learning_curve"
    try:
        result = learning_curve(
            args.workdir,
            out,
            task=args.task,
            episodes=args.episodes,
            batch_size=args.batch,
            seed=args.seed,
            steps=args.steps,
            ema=False if args.no_ema else None,
            progress=not args.no_progress,
        )
    except (checkpoint.CheckpointError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for step, rep in result["success"].items():
        lo, hi = rep["entire_task"]["ci95"]
        print(f"step {step:>7}: {rep['entire_task']['rate']:6.1%} [{lo:.1%}, {hi:.1%}]")
    print(f"wrote {out / 'curve.json'} and {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
