"""Inference-server round trips against in-process inference, for the default WB-VIMA config and 4096-point
clouds, on this machine.

Makes a bundle of a randomly initialised default model (``ModelConfig()``, the released config), starts
``python -m brs_jax.serve`` on loopback and times synchronous ``PolicyClient.infer`` round trips from one
client, interleaved request by request with ``brs_jax.policy.Policy.step`` in this process (the same
validation, batching and compiled programs the server runs, so both see the same machine load), then from
4 and 8 concurrent clients (threads of this process, each its own session, started together), then runs
the seeded fuzz campaign of ``tests/serve_fuzz.py`` at scale (malformed, out-of-range and valid-but-extreme
requests, one at a time on one connection; every reply checked: the error names the mutated field, valid
requests get finite actions).

Prints one JSON line: ``rtt_p50_ms`` / ``rtt_p99_ms`` (client count → ms), ``inproc_p50_ms``, the paired
median difference at one client, what the server reported (inference and receive→reply medians, mean batch
size), throughput (concurrent runs), ``fuzz_messages_per_s`` (messages / the sum of their round trips),
``fuzz_error_replies_per_s`` (the malformed messages alone: the valid ones cost an inference each),
``fuzz_failures`` (must be 0) and the server's error counters afterwards, start-up time and the machine.

    flock /tmp/brs_cpu.lock .venv/bin/python benchmarks/bench_serve.py [--requests 40] [--clients 4 8] \
        [--fuzz-messages 5000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tests/serve_fuzz.py

from brs_jax import layout


def _obs(rng: np.random.Generator, task: layout.TaskSpec, points: int) -> dict[str, np.ndarray]:
    """A raw observation with a cloud already cropped and downsampled to ``points`` (as the robot sends)."""
    return {
        "odom/base_velocity": rng.uniform(-0.3, 0.3, 3).astype(np.float32),
        "qpos/torso": rng.uniform(layout.TORSO_LOW, layout.TORSO_HIGH).astype(np.float32),
        "qpos/left_arm": rng.uniform(layout.ARM_LOW, layout.ARM_HIGH).astype(np.float32),
        "qpos/right_arm": rng.uniform(layout.ARM_LOW, layout.ARM_HIGH).astype(np.float32),
        "qpos/left_gripper": np.float32(rng.uniform(0, 100)),
        "qpos/right_gripper": np.float32(rng.uniform(0, 100)),
        "pointcloud/xyz": rng.uniform(task.pcd_xyz_min, task.pcd_xyz_max, (points, 3)).astype(np.float32),
        "pointcloud/rgb": rng.integers(0, 256, (points, 3), dtype=np.uint8),
    }


def _percentile(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def _start_server(bundle: Path, points: int, buckets: str) -> tuple[subprocess.Popen, str, float]:
    t = time.perf_counter()
    cmd = [sys.executable, "-m", "brs_jax.serve", "--bundle", str(bundle), "--port", "0",
           "--max-points", str(points), "--batch-buckets", buckets, "--log-level", "WARNING"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("READY "):
            return proc, line.split()[1], time.perf_counter() - t
    proc.wait()
    raise RuntimeError(f"server exited with {proc.returncode} before READY")


def _clients(url: str, n: int, requests: int, warmup: int, task: layout.TaskSpec, points: int) -> dict:
    from brs_jax.client import PolicyClient

    barrier = threading.Barrier(n)
    results: list[list] = [[] for _ in range(n)]
    errors: list[BaseException] = []

    def run(c: int) -> None:
        try:
            rng = np.random.default_rng(c)
            obs = [_obs(rng, task, points) for _ in range(4)]  # built before timing: no cost in the loop
            with PolicyClient(url, session=f"bench-{n}-{c}") as client:
                for i in range(warmup):
                    client.infer(obs[i % 4])
                barrier.wait(timeout=300)
                for i in range(requests):
                    results[c].append(client.infer(obs[i % 4]))
        except BaseException as e:
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=run, args=(c,)) for c in range(n)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t
    if errors:
        raise errors[0]
    return _summary([r for rs in results for r in rs], wall)


def _summary(replies: list, wall: float) -> dict:
    rtt = [r.rtt_ms for r in replies]
    return {
        "p50": _percentile(rtt, 50),
        "p99": _percentile(rtt, 99),
        "inference_p50": _percentile([r.timing["inference_ms"] for r in replies], 50),
        "receive_to_reply_p50": _percentile([r.timing["receive_to_reply_ms"] for r in replies], 50),
        "batch_mean": statistics.fmean(r.timing["batch_size"] for r in replies),
        "requests_per_s": len(replies) / wall if wall else None,
    }


def _fuzz(url: str, n: int, points: int) -> dict:
    """The fuzz campaign: ``n`` messages, each checked; the rate counts only the round trips."""
    from websockets.sync.client import connect

    from brs_jax import protocol
    from tests.serve_fuzz import check_reply, fuzz_messages

    failures: list[str] = []
    busy = {"error": [0, 0.0], "valid": [0, 0.0]}  # kind -> [messages, seconds of round trips]
    with connect(url, compression=None, max_size=None) as ws:
        for m in fuzz_messages(np.random.default_rng(17), n, max_points=points):
            t = time.perf_counter()
            ws.send(m.data)
            reply = protocol.unpack(ws.recv(timeout=120))
            kind = busy["valid" if m.field is None else "error"]
            kind[0] += 1
            kind[1] += time.perf_counter() - t
            problem = check_reply(m, reply)
            if problem:
                failures.append(problem)
    total = sum(s for _, s in busy.values())
    return {"messages": n, "per_s": n / total, "failures": len(failures), "first_failures": failures[:5],
            "error_per_s": busy["error"][0] / busy["error"][1], "valid": busy["valid"][0]}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--requests", type=int, default=40, help="timed requests per client (after the warm-up)")
    p.add_argument("--warmup", type=int, default=5, help="untimed requests per client first")
    p.add_argument("--clients", type=int, nargs="+", default=[4, 8],
                   help="concurrent client counts besides the single client that is always measured")  # fmt: skip
    p.add_argument("--points", type=int, default=layout.NUM_POINTS, help="points per cloud")
    p.add_argument("--batch-buckets", default="1,2,4,8", help="the server's batch buckets")
    p.add_argument("--task", default="put_items_onto_shelves", choices=sorted(layout.REFERENCE_TASKS))
    p.add_argument(
        "--fuzz-messages", type=int, default=5000, help="messages of the fuzz campaign (0: skip it)"
    )
    args = p.parse_args()

    import jax

    from brs_jax import networks
    from brs_jax.checkpoint import Bundle, save_bundle
    from brs_jax.client import PolicyClient
    from brs_jax.compile_cache import enable_compilation_cache
    from brs_jax.normalize import NormStats
    from brs_jax.policy import Policy

    enable_compilation_cache()
    task = layout.REFERENCE_TASKS[args.task]
    cfg = networks.ModelConfig(num_points=args.points)
    bundle = Bundle(networks.init(cfg, jax.random.PRNGKey(0)), cfg, NormStats.reference(task), {"step": 0})
    out: dict = {"points": args.points, "model": "ModelConfig() (released wbvima.yaml)", "task": args.task}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bundle"
        save_bundle(path, bundle)

        policy = Policy(bundle, max_points=args.points)
        rng = np.random.default_rng(0)
        obs = [_obs(rng, task, args.points) for _ in range(4)]
        proc, url, startup = _start_server(path, args.points, args.batch_buckets)
        out["server_startup_s"] = startup
        try:
            # One client, interleaved with in-process inference (the same validation, batching and compiled
            # programs as the server), so that both see the same machine load; the difference is the transport.
            with PolicyClient(url, session="bench-paired") as client:
                for i in range(args.warmup):
                    policy.step(obs[i % 4])
                    client.infer(obs[i % 4])
                inproc, paired = [], []
                for i in range(args.requests):
                    t = time.perf_counter()
                    policy.step(obs[i % 4])
                    inproc.append(1e3 * (time.perf_counter() - t))
                    paired.append(client.infer(obs[i % 4]))
            runs = {1: _summary(paired, 0.0)}
            runs |= {n: _clients(url, n, args.requests, args.warmup, task, args.points) for n in args.clients}
            if args.fuzz_messages:
                fuzz = _fuzz(url, args.fuzz_messages, args.points)
                with PolicyClient(url) as client:
                    stats = client.metadata()["stats"]
                out["fuzz_messages"] = fuzz["messages"]
                out["fuzz_messages_per_s"] = round(fuzz["per_s"], 1)
                out["fuzz_error_replies_per_s"] = round(fuzz["error_per_s"], 1)  # the malformed ones alone
                out["fuzz_valid_messages"] = fuzz[
                    "valid"
                ]  # answered with (finite) actions: one inference each
                out["fuzz_failures"] = fuzz["failures"]
                if fuzz["failures"]:
                    out["fuzz_first_failures"] = fuzz["first_failures"]
                out["server_error_counts"] = {
                    k: stats.get(k, 0) for k in ("errors", "internal_errors", "non_finite")
                }
        finally:
            proc.terminate()
            proc.wait(60)
    out["inproc_p50_ms"] = round(_percentile(inproc, 50), 3)
    out["inproc_p99_ms"] = round(_percentile(inproc, 99), 3)
    out["rtt_minus_inproc_p50_ms_1_client"] = round(
        float(np.median(np.asarray([r.rtt_ms for r in paired]) - np.asarray(inproc))), 3
    )
    for key, field in (("rtt_p50_ms", "p50"), ("rtt_p99_ms", "p99"), ("server_inference_p50_ms", "inference_p50"),
                       ("server_receive_to_reply_p50_ms", "receive_to_reply_p50"), ("batch_size_mean", "batch_mean"),
                       ("requests_per_s", "requests_per_s")):  # fmt: skip
        out[key] = {str(n): round(r[field], 3) for n, r in runs.items() if r[field] is not None}
    out["server_startup_s"] = round(out["server_startup_s"], 1)
    out["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                      "device": str(jax.devices()[0]), "load_avg_after": [round(x, 2) for x in os.getloadavg()]}  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
