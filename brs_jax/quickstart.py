"""The quick-start main job: ``python -m brs_jax.quickstart --workdir DIR``.

One command shows the whole system working on a CPU: it collects demonstrations of a simulated task with
the scripted expert (``brs_jax.sim.collect``), trains WB-VIMA on them (``brs_jax.train``), exports the
inference bundle (``brs_jax.checkpoint.export_bundle``) and evaluates the policy in closed loop beside the
no-op baseline and the expert on the same episodes (``brs_jax.evaluate``), ending with a table and
``WORKDIR/eval/summary.json`` = ``{"policy": {...}, "noop": {...}, "expert": {...}}``.

What runs comes from an experiment file (default ``configs/quickstart.py``, read by
``brs_jax.experiment.load_job``): its ``get_config()`` is the training ``ExperimentConfig`` (its
``data.paths`` is set to the collected file) and its ``get_job()`` the ``JobConfig`` (task, number of
demonstrations, evaluation episodes and seeds). Overrides are ``path=value`` as everywhere: ``job.demos=100``
for the job, ``train.num_steps=500`` (any other path) for the experiment.

Every stage leaves its output in the workdir and is skipped when a rerun finds it complete (the data file,
the final checkpoint — an interrupted training resumes — and the bundle), so an interrupted job continues
where it stopped. Layout::

    WORKDIR/data/<task>.h5     the demonstrations (BRS training file)
    WORKDIR/train/             the training workdir (config.json, metrics.csv, TensorBoard, checkpoints)
    WORKDIR/bundle/            the inference bundle
    WORKDIR/eval/              summary.json, success.png, videos/
    WORKDIR/quickstart.json    the job config, the seconds of every stage, the entire-task success rates
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from brs_jax import config as config_lib

if TYPE_CHECKING:  # imported when needed: the experiment classes pull in jax
    from brs_jax.experiment import ExperimentConfig, JobConfig

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quickstart.py"


class _StageClock:
    """Wall and CPU seconds (all threads of this process) of each stage, and the machine's load: CPU time
    says what a stage costs whatever else the machine runs."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.load_start = os.getloadavg()[0]
        self._t0, self._c0 = time.perf_counter(), time.process_time()

    @contextlib.contextmanager
    def stage(self, name: str, banner: str) -> Iterator[None]:
        print(f"\n== {banner}", file=sys.stderr, flush=True)
        t, c = time.perf_counter(), time.process_time()
        yield
        self.wall[name], self.cpu[name] = time.perf_counter() - t, time.process_time() - c

    def report(self) -> dict[str, Any]:
        wall = {**self.wall, "total": time.perf_counter() - self._t0}
        cpu = {**self.cpu, "total": time.process_time() - self._c0}
        return {
            "seconds": {k: round(v, 1) for k, v in wall.items()},
            "cpu_seconds": {k: round(v, 1) for k, v in cpu.items()},
            "load_avg_1min": {"start": round(self.load_start, 2), "end": round(os.getloadavg()[0], 2)},
        }


def _train_complete(train_dir: Path, num_steps: int) -> bool:
    from brs_jax.checkpoint import CheckpointStore

    if not (train_dir / "checkpoints").is_dir():
        return False
    store = CheckpointStore(train_dir, read_only=True)
    try:
        return store.latest_step() == num_steps
    finally:
        store.close()


def run(
    workdir: str | Path, job: JobConfig, experiment: ExperimentConfig, *, progress: bool = True
) -> dict[str, Any]:
    """Collect → train → export → evaluate in ``workdir``; returns the evaluation reports by controller."""
    from brs_jax import eval_stats, evaluate, sim
    from brs_jax.atomic import write_text_atomic
    from brs_jax.checkpoint import export_bundle, load_bundle
    from brs_jax.sim import collect
    from brs_jax.train import train

    if job.task not in sim.TASKS:
        raise config_lib.ConfigError(f"job.task={job.task!r}: expected one of {sorted(sim.TASKS)}")
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    data_path = workdir / "data" / f"{job.task}.h5"
    train_dir, bundle_dir, eval_dir = workdir / "train", workdir / "bundle", workdir / "eval"
    experiment = dataclasses.replace(
        experiment, data=dataclasses.replace(experiment.data, paths=(str(data_path),), progress=progress)
    )
    env = sim.make(job.task)
    clock = _StageClock()

    with clock.stage(
        "collect", f"1/4 collect {job.demos} {job.task} demonstrations with the scripted expert → {data_path}"
    ):
        if data_path.is_file():
            print(f"{data_path} exists, reusing it", file=sys.stderr)
        else:
            data_path.parent.mkdir(parents=True, exist_ok=True)
            res = collect.collect(
                env,
                job.demos,
                data_path,
                batch_size=job.collect_batch,
                seed=job.collect_seed,
                progress=progress,
            )
            print(
                f"wrote {res.episodes} episodes ({res.steps} steps); expert success {res.successes}/{res.attempted}",
                file=sys.stderr,
            )

    tc = experiment.train
    with clock.stage(
        "train", f"2/4 train WB-VIMA for {tc.num_steps} steps at batch {tc.batch_size} → {train_dir}"
    ):
        if _train_complete(train_dir, tc.num_steps):
            print(f"{train_dir} already holds the final checkpoint, reusing it", file=sys.stderr)
        else:
            result = train(experiment, train_dir, resume=(train_dir / "checkpoints").is_dir())
            if result.interrupted:
                raise KeyboardInterrupt(
                    f"training stopped at step {result.step}; rerun the same command to resume"
                )

    with clock.stage("export", f"3/4 export the inference bundle → {bundle_dir}"):
        export_bundle(train_dir, bundle_dir, overwrite=True)
        bundle = load_bundle(bundle_dir)  # what a user of the bundle gets, not the in-memory copy

    last = job.eval_seed + job.eval_episodes - 1
    with clock.stage("evaluate", f"4/4 evaluate policy, noop and expert on episodes {job.eval_seed}…{last}"):
        evaluator = evaluate.Evaluator.for_bundle(env, bundle, job.eval_batch)
        print(f"compiling the rollout program (batch {job.eval_batch}) ...", file=sys.stderr, flush=True)
        evaluator.compile(bundle.params)
        print(f"compiled in {evaluator.compile_seconds:.0f} s", file=sys.stderr)
        results = evaluate.evaluate(
            env, bundle, episodes=job.eval_episodes, seed=job.eval_seed, videos=job.videos, progress=progress,
            evaluator=evaluator, vision_check=job.vision_check,
        )  # fmt: skip
        extra = {"bundle": str(bundle_dir), "execution": {"action_execute_start_idx": 0, "action_repeat": 1}}
        reports = evaluate.write_outputs(
            env, results, eval_dir, extra=extra, title=f"{job.task}, seeds {job.eval_seed}+"
        )

    summary = {
        "job": config_lib.to_dict(job),
        "train_steps": tc.num_steps,
        **clock.report(),
        "entire_task_success": {k: r["entire_task_success"] for k, r in reports.items()},
    }
    if job.vision_check:
        summary["vision_check"] = evaluate.vision_check_summary(reports)
    write_text_atomic(workdir / "quickstart.json", json.dumps(summary, indent=1))
    print(f"\n{job.task}: {job.eval_episodes} episodes per controller, seeds {job.eval_seed}+")
    print(eval_stats.format_table(reports))
    print(
        "stage seconds (wall / CPU): "
        + ", ".join(f"{k} {w:.0f} / {c:.0f}" for (k, w), c in zip(clock.wall.items(), clock.cpu.values()))
        + f"\nwrote {eval_dir / 'summary.json'}, {eval_dir / 'success.png'}, videos in {eval_dir / 'videos'}"
    )  # fmt: skip
    return reports


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.quickstart",
        description=(
            "The quick-start main job: collect demonstrations with the scripted expert, train WB-VIMA, export "
            "the bundle and evaluate the policy beside a no-op policy and the expert on the same seeds. "
            "Rerunning the same command skips finished stages and resumes an interrupted training."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "examples:\n"
            "  python -m brs_jax.quickstart --workdir runs/quickstart\n"
            "  python -m brs_jax.quickstart --workdir runs/tiny job.demos=32 job.eval_episodes=8 "
            "train.num_steps=50\n"
        ),
    )
    p.add_argument(
        "--workdir", required=True, help="directory for the data, training run, bundle and evaluation"
    )
    p.add_argument(
        "--config",
        default=str(DEFAULT_CONFIG),
        help="experiment file with get_config() (training) and get_job() (default: configs/quickstart.py)",
    )
    p.add_argument(
        "--print-config", action="store_true", help="print the resolved job and experiment, then exit"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="path=value",
        help="job.<field>=value for the job (task, demos, eval_episodes, ...), any other path for the experiment",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from absl import logging as absl_logging

    from brs_jax.compile_cache import enable_compilation_cache
    from brs_jax.experiment import load_job

    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        job, experiment = load_job(args.config, args.overrides)
    except config_lib.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(
            json.dumps(
                {"job": config_lib.to_dict(job), "experiment": config_lib.to_dict(experiment)}, indent=1
            )
        )
        return 0
    enable_compilation_cache()
    try:
        run(args.workdir, job, experiment, progress=not args.no_progress)
    except (config_lib.ConfigError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(f"interrupted: {e}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
