"""The robot side: no JAX on import, the wire format, reconnection with backoff, the chunk scheduler (exact,
clock-free cases) and the asynchronous runner on the simulated R1 with injected latency."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from brs_jax import client as client_lib
from brs_jax import layout, protocol
from brs_jax.client import AsyncChunkRunner, ChunkScheduler, PolicyClient, R1Robot
from brs_jax.protocol import ProtocolError


def test_importing_the_client_does_not_import_jax():
    code = (
        "import sys, brs_jax.client, brs_jax.protocol\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax', 'mujoco'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_the_runners_default_rate_is_the_policy_rate():
    # The robot-side package cannot import brs_jax.layout; its constant must agree with it.
    assert client_lib.POLICY_HZ == layout.POLICY_HZ
    assert client_lib.AsyncChunkRunner(None, None).hz == layout.POLICY_HZ


# --- wire format --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "dtype", ["float32", "float64", "float16", "uint8", "int32", "uint32", "int64", "bool"]
)
def test_arrays_round_trip_without_copying(dtype, rng):
    a = (rng.random((5, 3)) * 100).astype(dtype)
    packed = protocol.pack({"a": protocol.encode_array(a)})
    b = protocol.decode_array(protocol.unpack(packed)["a"], "a")
    np.testing.assert_array_equal(a, b)
    assert b.dtype == a.dtype and b.shape == a.shape
    if dtype != "bool":
        assert isinstance(b.base, bytes) or isinstance(b.base.base, bytes)  # a view of the received bytes


def test_non_contiguous_big_endian_and_scalar_arrays_are_sent_correctly(rng):
    a = rng.random((6, 4)).astype(">f4")[::2, 1:]
    for x in (a, np.float32(3.5), np.array(True)):
        b = protocol.decode_array(protocol.unpack(protocol.pack({"x": protocol.encode_array(x)}))["x"], "x")
        np.testing.assert_array_equal(b, x)


def test_decode_errors_name_the_field():
    with pytest.raises(ProtocolError, match="needs 16 bytes") as e:
        protocol.decode_array({"dtype": "float32", "shape": [4], "data": b"123"}, "obs/qpos/torso")
    assert e.value.field == "obs/qpos/torso"
    with pytest.raises(ProtocolError, match="not a msgpack"):
        protocol.unpack(b"\xc1\x00")
    with pytest.raises(ProtocolError, match="text frame"):
        protocol.unpack("hello")


# --- reconnection --------------------------------------------------------------------------------------------
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_server_gives_up_after_backoff():
    client = PolicyClient(f"ws://127.0.0.1:{_free_port()}", retries=3, backoff_s=0.05, connect_timeout_s=1.0)
    t = time.monotonic()
    with pytest.raises(ConnectionError, match="after 4 attempts"):
        client.metadata()
    assert time.monotonic() - t >= 0.05 + 0.1 + 0.2  # exponential backoff between attempts


def test_client_reconnects_and_resends_after_a_dropped_connection():
    """A stand-in server drops the first connection on its first message; the client reconnects with the
    same request (same id and seq), which the second connection answers."""
    from websockets.sync.server import serve

    seen = []

    def handler(ws):
        for data in ws:
            msg = protocol.unpack(data)
            seen.append(msg)
            if len(seen) == 1:
                ws.socket.close()  # the server "crashes" mid-request
                return
            ws.send(protocol.pack({"type": "reset", "id": msg["id"], "step": 0, "timing": {}}))

    with serve(handler, "127.0.0.1", 0, compression=None) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        port = server.socket.getsockname()[1]
        client = PolicyClient(f"ws://127.0.0.1:{port}", backoff_s=0.01, session="s")
        client.reset()
        assert client.reconnects == 1
        assert [m["id"] for m in seen] == [1, 1] and seen[0]["seq"] == seen[1]["seq"]
        client.close()
        server.shutdown()


# --- the scheduler, tick by tick -------------------------------------------------------------------------------
T_A, DT = 8, 0.1


def chunk(cid: int) -> dict[str, np.ndarray]:
    """A chunk whose actions encode (chunk id, index), so the executed sequence can be read back."""
    idx = np.arange(T_A, dtype=np.float32)
    return {
        "mobile_base": np.stack([np.full(T_A, cid, np.float32), idx, idx], 1),
        "torso": np.zeros((T_A, 4), np.float32),
    }


def simulate(sched: ChunkScheduler, ticks: int, latency_s) -> list:
    """Drive the scheduler as the runner does: an observation captured at tick c comes back after
    ``latency_s(chunk number)`` seconds and is seen at the first tick at or after that time."""
    sched.begin(chunk(0), latency_s(0))
    arrival, out, n = None, [], 1
    for k in range(ticks):
        if arrival is not None and arrival[0] <= k * DT + 1e-9:
            sched.arrive(chunk(n), arrival[1], arrival[2])
            arrival, n = None, n + 1
        d = sched.step(k, in_flight=arrival is not None)
        if d.capture:
            lat = latency_s(n)
            arrival = (k * DT + lat, k, lat)
        if d.chunk >= 0:
            assert d.action["mobile_base"][0] == d.chunk and d.action["mobile_base"][1] == d.index
        else:
            np.testing.assert_array_equal(d.action["mobile_base"], 0.0)  # hold: base stopped
        out.append((k, d.chunk, d.index))
    return out


def check_gapless(ticks: list, chunks: list, derived: bool = True) -> None:
    """One action per tick, consecutive within a chunk, never repeated, and (with the derived start index)
    each action executed at the tick it was meant for."""
    pairs = [(c, i) for _, c, i in ticks if c >= 0]
    assert len(pairs) == len(set(pairs))
    for (_, c0, i0), (_, c1, i1) in itertools.pairwise(ticks):
        if c1 == c0 >= 0:
            assert i1 == i0 + 1
        elif c1 >= 0:
            assert c1 > c0 and i1 == chunks[c1].start_index
    if derived:
        for k, c, i in ticks:
            if c > 0:
                assert i == k - chunks[c].capture_tick  # action i belongs to tick capture + i


@pytest.mark.parametrize(
    ("latency", "lead"), [(0.003, 1), (0.05, 1), (0.1, 2), (0.15, 2), (0.25, 3), (0.35, 4)]
)
def test_stale_actions_are_dropped_by_the_measured_latency(latency, lead):
    sched = ChunkScheduler(T_A, DT, latency_margin_s=0.02)
    ticks = simulate(sched, 60, lambda n: latency)
    assert sched.lead == lead == math.ceil((latency + 0.02) / DT)
    assert all(c >= 0 for _, c, _ in ticks)  # never starved
    check_gapless(ticks, sched.chunks, sched.start_index is None)
    used = [c for c in sched.chunks[1:] if c.start_index is not None]
    assert used and all(c.start_index == lead for c in used)  # the stale ones are dropped
    assert all(c.executed == T_A - lead for c in used[:-1])


def test_a_late_chunk_holds_then_resumes_aligned_and_the_lead_grows():
    lat = {3: 0.45}  # chunk 3 is slow
    sched = ChunkScheduler(T_A, DT, latency_margin_s=0.02, latency_window=3)
    ticks = simulate(sched, 60, lambda n: lat.get(n, 0.05))
    holds = [k for k, c, _ in ticks if c < 0]
    late = sched.chunks[3]
    assert holds == list(range(late.capture_tick + 1, late.capture_tick + 5))  # until it came at c + 4.5
    assert late.start_index == 5 and late.start_tick == late.capture_tick + 5
    check_gapless(ticks, sched.chunks, sched.start_index is None)
    # Chunk 4 was captured at once (the lead had grown to 5, chunk 3 had 3 actions left): from index 3.
    assert (
        sched.chunks[4].start_index == 3 and sched.chunks[5].start_index == 5
    )  # the slow latency is remembered
    assert [c for c in sched.chunks if c.start_index is not None][-1].start_index == 1  # ... and forgotten


def test_a_fully_stale_chunk_is_dropped():
    sched = ChunkScheduler(T_A, DT, latency_margin_s=0.02)
    ticks = simulate(sched, 30, lambda n: 0.05 if n != 1 else 0.95)
    assert sched.chunks[1].dropped and sched.chunks[1].executed == 0
    assert sched.chunks[2].start_index is not None
    check_gapless(ticks, sched.chunks, sched.start_index is None)


def test_explicit_action_execute_start_idx_is_the_reference_behaviour():
    sched = ChunkScheduler(T_A, DT, start_index=1)
    ticks = simulate(sched, 40, lambda n: 0.004)
    check_gapless(ticks, sched.chunks, sched.start_index is None)
    assert sched.chunks[0].start_index == 0  # the first chunk runs from 0: the robot waited for it
    assert all(c.start_index == 1 and c.executed == 7 for c in sched.chunks[1:-1])
    with pytest.raises(ValueError):
        ChunkScheduler(T_A, DT, start_index=8)


# --- the runner on the simulated R1 ----------------------------------------------------------------------------
class Latency:
    """A policy that takes at least ``seconds`` per chunk (injected latency)."""

    def __init__(self, policy, seconds: float) -> None:
        self.policy, self.seconds = policy, seconds
        self.chunks: list[dict] = []

    def act(self, obs):
        t = time.monotonic()
        out = self.policy.act(obs)
        time.sleep(max(0.0, self.seconds - (time.monotonic() - t)))
        self.chunks.append(out)
        return out

    def observe(self, obs):
        return self.policy.observe(obs)

    def reset(self):
        self.policy.reset()


class Spy:
    """Records what the runner does with the robot."""

    def __init__(self, robot) -> None:
        self.robot, self.applied, self.observed = robot, [], []

    def get_observation(self):
        obs = self.robot.get_observation()
        self.observed.append(obs)
        return obs

    def apply(self, action):
        self.applied.append(action)
        self.robot.apply(action)


@pytest.fixture(scope="module")
def sim_r1():
    from brs_jax.hw.robot import R1Interface, SafetyConfig
    from brs_jax.hw.sim_backend import SimR1Backend

    backend = SimR1Backend("wipe_table", seed=0)
    r1 = R1Interface(backend, SafetyConfig(home_speed=4.0, torso_speed=2.0)).start()
    assert r1.wait_homed(60)
    yield backend, r1
    r1.close()


def test_async_runner_on_the_simulated_r1_drops_stale_actions_by_measured_latency(sim_r1):
    from brs_jax.policy import Policy
    from tests.fixtures.small_model import TINY_GOAL
    from tests.test_policy import tiny_bundle

    backend, r1 = sim_r1
    policy = Policy(tiny_bundle(TINY_GOAL, backend.task_spec))
    policy.warmup(r1.raw_obs())
    slow = Latency(policy, 0.1)
    robot = Spy(R1Robot(r1))
    log = AsyncChunkRunner(slow, robot, hz=10).run(30)
    # Every tick executed one action of a chunk, in order, without repeats, at the chunk's intended tick.
    assert [t.tick for t in log.ticks] == list(range(30)) and log.missed_ticks == 0
    assert log.holds == 0
    check_gapless([(t.tick, t.chunk, t.index) for t in log.ticks], log.chunks)
    used = log.chunks[1:]
    assert len(used) >= 3
    for c in used:
        assert c.latency_s >= 0.1
        if c.start_index is not None:  # started: the stale actions (their time had passed) were dropped
            assert c.start_index == c.start_tick - c.capture_tick >= math.ceil(c.latency_s / DT) == 2
    # The robot received exactly the logged actions of the policy's chunks, and its observations are real.
    for t, applied in zip(log.ticks, robot.applied):
        for k, v in slow.chunks[t.chunk].items():
            np.testing.assert_array_equal(applied[k], v[t.index])
    assert all("goal" in o and o["qpos/left_arm"].shape == (6,) for o in robot.observed)
    # Two reads to start (observe, act), then one per chunk (the last may still be in flight at the end).
    assert len(robot.observed) - 2 - len(used) in (0, 1)
    assert 9.0 <= log.achieved_hz <= 11.0


def test_a_served_policy_drives_the_simulated_r1(sim_r1, tmp_path):
    """The whole deployment path: a bundle served by `python -m brs_jax.serve`, the numpy client, the runner,
    the simulated R1 (what `python -m brs_jax.client --robot sim` runs)."""
    from brs_jax.client import run_on_r1
    from tests.fixtures.small_model import TINY_GOAL
    from tests.test_policy import save_tiny_bundle
    from tests.test_serve import start_server

    backend, r1 = sim_r1
    save_tiny_bundle(tmp_path / "bundle", TINY_GOAL, backend.task_spec)
    url, proc = start_server(tmp_path / "bundle", tmp_path / "stderr", "--batch-buckets", "1")
    try:
        before = r1.raw_obs()
        summary = run_on_r1(r1, url, 2.0, progress=False)
        after = r1.raw_obs()
    finally:
        proc.terminate()
        proc.wait(30)
        proc.stdout.close()
    assert summary["ticks"] == 20 and summary["chunks"] >= 3 and summary["holds"] <= 2
    counts = summary["start_index_counts"]
    assert counts.pop("0") == 1 and all(int(k) >= 1 for k in counts), summary  # only the first starts at 0
    moved = max(np.abs(after[k] - before[k]).max() for k in ("qpos/left_arm", "qpos/right_arm"))
    assert moved > 1e-3  # the random policy's joint targets really moved the simulated arms
