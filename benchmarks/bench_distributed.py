"""The multi-host path, end to end: ``python -m brs_jax.train --distributed`` with two CPU processes (one
device each) over gloo on 127.0.0.1, process 1 SIGKILLed mid-run, both restarted with ``--resume``, the
params compared with a one-process run of the same config (``configs/smoke.py`` on synthetic data).

A benchmark rather than a test: a multi-process run never uses the persistent compilation cache (with it,
process 0 loaded the train step from the cache while process 1 compiled it, and the first gloo all-reduce
waited forever: ``brs_jax.train.main`` now leaves the cache off when there is more than one process), so each
of the two launches compiles cold, about a minute each on the 2-core machine. Every run here uses the tests'
``--xla_backend_optimization_level=0`` (4× faster compiles; the comparison is between runs under one flag).

Process 1 is killed while both processes hold at step 3 in an evaluation hook (the step-2 checkpoint
durable); process 0 is given ``--peer-timeout`` seconds to notice and exit on its own (the coordination
service's heartbeat), then killed too. Prints one JSON line: the largest absolute difference of the params
at the last step from the one-process run (``ok``: ≤ 1e-5, only the all-reduce's summation order differs),
whether process 0 exited by itself, the wall times and the machine; exit code 1 unless ``ok``.

    .venv/bin/python benchmarks/bench_distributed.py [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = Path(__file__).resolve().parents[1]
HOOK = "tests.test_train_run:block_at_step_3"  # holds the run at step 3 until it is killed
MARKER_ENV = "BRS_TEST_MARKER"
FAST_COMPILE = "--xla_backend_optimization_level=0"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _train_cmd(data: Path, cache: Path, workdir: Path, *overrides: str) -> list[str]:
    return [sys.executable, "-m", "brs_jax.train", "--config", str(REPO / "configs" / "smoke.py"),
            "--workdir", str(workdir), f"data.paths=('{data}',)", f"data.cache_dir={cache}", *overrides]  # fmt: skip


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo", **extra)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])  # the hook lives in tests/
    env["XLA_FLAGS"] = FAST_COMPILE
    return env


def _pair(cmd: list[str], logs: list[Path], env: dict[str, str]) -> list[subprocess.Popen]:
    port = _free_port()  # a new coordinator per launch
    procs = []
    for i, log in enumerate(logs):
        flags = [
            "--distributed",
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            "2",
            "--process-id",
            str(i),
        ]
        with log.open("a") as err:
            procs.append(
                subprocess.Popen([*cmd, *flags], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
            )
    return procs


def _params(workdir: Path, step: int) -> list:
    import jax

    from brs_jax.checkpoint import CheckpointStore

    store = CheckpointStore(workdir, read_only=True)
    try:
        return jax.tree.leaves(jax.device_get(store.restore_single_device(step, "params")))
    finally:
        store.close()


def _steps(workdir: Path) -> list[int]:
    from brs_jax.checkpoint import CheckpointStore

    store = CheckpointStore(workdir, read_only=True)
    try:
        return store.all_steps()
    finally:
        store.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default="", help="where the runs go (default: a temporary directory)")
    p.add_argument(
        "--peer-timeout", type=float, default=30.0, help="seconds process 0 gets to exit by itself"
    )
    p.add_argument("--timeout", type=float, default=900.0, help="seconds any phase may take")
    args = p.parse_args()

    import numpy as np

    from brs_jax.data.synthetic import write_synthetic_training_file

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.workdir or tmp)
        root.mkdir(parents=True, exist_ok=True)
        data, cache = root / "syn.h5", root / "cache"
        write_synthetic_training_file(data, seed=0, num_demos=6, lengths=[20] * 6)
        out: dict = {"config": "configs/smoke.py", "processes": 2, "collectives": "gloo"}

        t = time.perf_counter()
        ref = root / "one_process"
        r = subprocess.run(_train_cmd(data, cache, ref), cwd=REPO, env=_env(), capture_output=True, text=True,
                           timeout=args.timeout)  # fmt: skip
        if r.returncode:
            raise RuntimeError(f"the one-process run failed:\n{r.stderr[-3000:]}")
        out["one_process_s"] = round(time.perf_counter() - t, 1)

        t = time.perf_counter()
        run, logs, marker = root / "two_processes", [root / "p0.txt", root / "p1.txt"], root / "at_step_3"
        cmd = _train_cmd(data, cache, run, "eval.every=1", f"eval.hooks=('{HOOK}',)")
        procs = _pair(cmd, logs, _env(**{MARKER_ENV: str(marker)}))
        try:
            deadline = time.monotonic() + args.timeout
            while not (marker.exists() and (run / "checkpoints" / "2").is_dir()):
                for proc, log in zip(procs, logs):
                    if proc.poll() is not None:
                        raise RuntimeError(f"a trainer exited early:\n{log.read_text()[-3000:]}")
                if time.monotonic() > deadline:
                    raise RuntimeError("the two processes never reached a durable step-2 checkpoint")
                time.sleep(0.1)
            out["until_kill_s"] = round(time.perf_counter() - t, 1)
            procs[1].send_signal(signal.SIGKILL)
            procs[1].wait(60)
            t_kill = time.perf_counter()
            try:
                procs[0].wait(timeout=args.peer_timeout)
                out["process_0_exited_by_itself_s"] = round(time.perf_counter() - t_kill, 1)
                out["process_0_exit_code"] = procs[0].returncode
            except subprocess.TimeoutExpired:
                out["process_0_exited_by_itself_s"] = None  # still holding in the hook: killed
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
                proc.wait(60)
        out["checkpoints_after_kill"] = _steps(run)

        t = time.perf_counter()
        procs = _pair([*_train_cmd(data, cache, run), "--resume"], logs, _env())
        try:
            codes = [proc.wait(timeout=args.timeout) for proc in procs]
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
        if codes != [0, 0]:
            raise RuntimeError(f"the resumed processes exited with {codes}:\n{logs[0].read_text()[-3000:]}")
        out["resumed_s"] = round(time.perf_counter() - t, 1)
        text = logs[0].read_text()
        out["resumed_from"] = int(text.split("resuming ")[1].split("from step ")[1].split()[0])
        last = max(_steps(run))
        two, one = _params(run, last), _params(ref, last)
        out["step"] = last
        out["max_abs_diff_params"] = max(float(np.max(np.abs(a - b))) for a, b in zip(two, one))
        moved = max(float(np.max(np.abs(a - b))) for a, b in zip(one, _params(ref, out["resumed_from"])))
        out["params_moved_after_resume"] = moved
        out["ok"] = out["max_abs_diff_params"] <= 1e-5 and moved > 0 and out["resumed_from"] == 2
    out["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(),
                      "load_avg_after": [round(x, 2) for x in os.getloadavg()]}  # fmt: skip
    print(json.dumps(out))
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
