"""The robot side of deployment inside brs-jax: the R1 as a :class:`~brs_jax_client.client.RobotBackend` and
``python -m brs_jax.client``, which runs a served policy on the simulated or the real R1.

The client itself (:class:`PolicyClient`, :class:`AsyncChunkRunner`, :class:`ChunkScheduler`, …) is the
robot-side package ``brs_jax_client`` (``packages/brs-jax-client``: numpy, msgpack and websockets, no JAX),
re-exported here so that ``from brs_jax.client import PolicyClient`` keeps working. Importing this module
imports no JAX either; the simulated R1 (``--robot sim``) does, when the command line asks for it.

Anything with ``act(obs) -> {part: (T_a, d)}``, ``observe(obs)`` and ``reset()`` drives the runner: a
:class:`PolicyClient`, or ``brs_jax.policy.Policy`` in-process.
"""

from __future__ import annotations

import argparse
import collections
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from brs_jax import layout
from brs_jax_client.client import (
    DEFAULT_URL,
    POLICY_HZ,
    AsyncChunkRunner,
    ChunkInfo,
    ChunkPolicy,
    ChunkScheduler,
    Decision,
    InferResult,
    PolicyClient,
    RobotBackend,
    RunLog,
    ServerError,
    TickRecord,
)

__all__ = [
    "DEFAULT_URL",
    "POLICY_HZ",
    "AsyncChunkRunner",
    "ChunkInfo",
    "ChunkPolicy",
    "ChunkScheduler",
    "Decision",
    "InferResult",
    "PolicyClient",
    "R1Robot",
    "RobotBackend",
    "RunLog",
    "ServerError",
    "TickRecord",
    "build_parser",
    "main",
    "run_on_r1",
]


class R1Robot:
    """:class:`RobotBackend` over an ``R1Interface`` (``brs_jax.hw.robot``, simulated or real), which
    interpolates each 10 Hz target at 100 Hz within its safety limits."""

    def __init__(self, r1: Any) -> None:
        self.r1 = r1

    def get_observation(self) -> dict[str, np.ndarray]:
        return self.r1.raw_obs()

    def apply(self, action: Mapping[str, np.ndarray]) -> None:
        self.r1.control(
            arm_cmd={"left": action["left_arm"], "right": action["right_arm"]},
            gripper_cmd={s: float(np.reshape(action[f"{s}_gripper"], -1)[0]) for s in ("left", "right")},
            torso_cmd=action["torso"],
            base_cmd=action["mobile_base"],
        )


# --- command line: run a served policy on the R1 ---------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.client",
        description="Run a policy served by `python -m brs_jax.serve` on the R1 (simulated or real) with "
        "asynchronous chunk execution at 10 Hz and latency compensation; prints a JSON summary at the end.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--url", default=DEFAULT_URL, help="the policy server")
    p.add_argument("--robot", choices=("sim", "real"), default="sim", help="the simulated R1 or the real one")
    p.add_argument(
        "--task",
        default="wipe_table",
        help="the task whose deployment settings apply (start pose, base range and limit, gripper close "
        "stroke): a simulated task (brs_jax.sim.TASKS) for --robot sim, a reference task "
        "(brs_jax.layout.REFERENCE_TASKS) for --robot real",
    )
    p.add_argument("--seed", type=int, default=0, help="randomisation seed of the simulated task")
    p.add_argument(
        "--rosbridge", default="ws://10.0.0.20:9090", help="rosbridge on the Jetson, for --robot real"
    )
    p.add_argument(
        "--yes",
        action="store_true",
        help="scripted run: move to the start pose and start the policy without asking for ENTER",
    )
    p.add_argument("--seconds", type=float, default=60.0, help="how long to run the policy")
    p.add_argument(
        "--start-idx",
        type=int,
        default=None,
        help="action_execute_start_idx: fixed first action of every new chunk (default: derived from the "
        "measured latency)",
    )
    p.add_argument("--session", default=None, help="server-side session name (default: a random one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def run_on_r1(
    r1: Any,
    url: str,
    seconds: float,
    *,
    start_index: int | None = None,
    session: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the served policy on a started, homed ``R1Interface`` for ``seconds``; returns a summary."""
    ticks = int(seconds * layout.POLICY_HZ)
    with PolicyClient(url, session=session) as client:
        runner = AsyncChunkRunner(client, R1Robot(r1), action_execute_start_idx=start_index)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=ticks, unit="tick", desc="policy")
        try:
            log = runner.run(ticks, on_tick=None if bar is None else (lambda _: bar.update()))
        finally:
            if bar is not None:
                bar.close()
    started = [c for c in log.chunks if c.start_index is not None]
    latencies = [c.latency_s for c in log.chunks]
    return {
        "ticks": len(log.ticks),
        "holds": log.holds,
        "missed_ticks": log.missed_ticks,
        "achieved_hz": round(log.achieved_hz, 2),
        "chunks": len(log.chunks),
        "dropped_chunks": sum(c.dropped for c in log.chunks),
        "start_index_counts": {
            str(k): v for k, v in sorted(collections.Counter(c.start_index for c in started).items())
        },
        "latency_ms_p50": round(1e3 * float(np.median(latencies)), 1),
        "latency_ms_max": round(1e3 * max(latencies), 1),
    }


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    from brs_jax.hw.robot import R1Interface, SafetyConfig, start_for_deployment

    if args.robot == "sim":
        from brs_jax.hw.sim_backend import SimR1Backend  # imports MuJoCo and JAX: simulation only

        backend: Any = SimR1Backend(args.task, seed=args.seed)
        spec = backend.task_spec
    else:
        from brs_jax.hw.ros_backend import RosR1Backend

        if args.task not in layout.REFERENCE_TASKS:
            raise SystemExit(
                f"--task {args.task!r} is not a reference task: {sorted(layout.REFERENCE_TASKS)}"
            )
        spec = layout.REFERENCE_TASKS[args.task]
        backend = RosR1Backend.connect(args.rosbridge)
    r1 = R1Interface(backend, SafetyConfig.for_task(spec))
    try:
        start_for_deployment(r1, spec, confirm=None if args.yes else input)
        summary = run_on_r1(
            r1,
            args.url,
            args.seconds,
            start_index=args.start_idx,
            session=args.session,
            progress=not args.no_progress,
        )
    finally:
        r1.close()
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
