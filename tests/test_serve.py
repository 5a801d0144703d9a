"""The inference server as a real process on loopback: agreement with the in-process policy, sessions
(observe, reset, resume, replay), variable cloud sizes, 1000 malformed messages, 8 concurrent clients,
clients that vanish mid-request, oversized frames, the health endpoint, and no compilation after start-up."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import jax
import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from brs_jax import layout, protocol
from brs_jax.checkpoint import save_bundle
from brs_jax.client import PolicyClient, ServerError
from brs_jax.policy import Policy
from tests.test_policy import raw_obs, reference_chunk, save_tiny_bundle

MAX_POINTS = 128


class Server:
    def __init__(self, url: str, proc: subprocess.Popen, bundle, stderr: Path) -> None:
        self.url, self.proc, self.bundle, self.stderr = url, proc, bundle, stderr

    def alive(self) -> bool:
        return self.proc.poll() is None

    def health(self) -> dict:
        http = self.url.replace("ws://", "http://") + "/health"
        with urllib.request.urlopen(http, timeout=10) as r:
            return json.loads(r.read())


def start_server(
    bundle_dir: Path, stderr: Path, *args: str, timeout: float = 300.0
) -> tuple[str, subprocess.Popen]:
    """``python -m brs_jax.serve`` on a free loopback port; returns (url, process) once it prints READY."""
    cmd = [sys.executable, "-m", "brs_jax.serve", "--bundle", str(bundle_dir), "--port", "0", *args]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    with stderr.open("w") as err:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    lines: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("READY "):
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    ready = [x for x in lines if x.startswith("READY ")]
    if not ready:
        proc.kill()
        raise RuntimeError(f"server did not start: {lines}\n{stderr.read_text()[-3000:]}")
    return ready[0].split()[1], proc


@contextlib.contextmanager
def serving(tmp: Path, bundle=None, *args: str) -> Iterator[Server]:
    """A server process for ``bundle`` (default: the tiny test bundle), saved under ``tmp``, until exit."""
    if bundle is None:
        bundle = save_tiny_bundle(tmp / "bundle")
    else:
        save_bundle(tmp / "bundle", bundle)
    stderr = tmp / "server.stderr"
    url, proc = start_server(tmp / "bundle", stderr, *args)
    try:
        yield Server(url, proc, bundle, stderr)
    finally:
        proc.terminate()
        proc.wait(30)
        proc.stdout.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serving(
        tmp_path_factory.mktemp("serve"), None, "--max-points", str(MAX_POINTS), "--batch-buckets", "1,8"
    ) as s:
        yield s


def keyed(i: int) -> np.ndarray:
    return np.asarray(jax.random.PRNGKey(i))


def test_replies_equal_the_in_process_policy_and_sampler(server, rng):
    policy = Policy(server.bundle, max_points=MAX_POINTS)
    obs = [raw_obs(rng, 64, mask=(i == 2)) for i in range(3)]
    with PolicyClient(server.url) as client:
        for i, o in enumerate(obs):
            reply = client.infer(o, key=keyed(i))
            local = policy.step(o, key=keyed(i))
            np.testing.assert_array_equal(reply.normalized, local.normalized)  # same programs, same numbers
            for k in layout.ACTION_KEYS:
                np.testing.assert_array_equal(reply.actions[k], local.parts[k])
                assert (
                    reply.actions[k].shape == (8, layout.ACTION_DIMS[k])
                    and reply.actions[k].dtype == np.float32
                )
            window = [obs[0], obs[0]] if i == 0 else obs[i - 1 : i + 1]
            np.testing.assert_allclose(
                reply.normalized, reference_chunk(server.bundle, window, keyed(i)), atol=2e-5
            )
            np.testing.assert_array_equal(reply.key, keyed(i))
            assert reply.step == i + 1 and not reply.replayed
            t = reply.timing
            assert 0 < t["inference_ms"] <= t["receive_to_reply_ms"] <= reply.rtt_ms
            assert t["batch_size"] == 1 and t["batch_bucket"] == 1


def test_sessions_observe_reset_resume_and_replay(server, rng):
    policy = Policy(server.bundle, max_points=MAX_POINTS)
    o = [raw_obs(rng) for _ in range(4)]
    a = PolicyClient(server.url, session="robot-7")
    assert a.observe(o[0]) == 1
    policy.observe(o[0])
    np.testing.assert_array_equal(
        a.infer(o[1], key=keyed(1)).normalized, policy.step(o[1], key=keyed(1)).normalized
    )
    a.close()
    # A new connection with the same session resumes the history.
    b = PolicyClient(server.url, session="robot-7")
    r = b.infer(o[2], key=keyed(2))
    assert r.step == 3
    np.testing.assert_array_equal(r.normalized, policy.step(o[2], key=keyed(2)).normalized)
    b.reset()
    policy.reset()
    r = b.infer(o[3], key=keyed(3))
    assert r.step == 1
    np.testing.assert_array_equal(r.normalized, policy.step(o[3], key=keyed(3)).normalized)
    # Resending the latest seq (a reconnect after a lost reply) replays the stored reply: no second push.
    with connect(server.url, compression=None) as ws:
        msg = {
            "type": "infer",
            "id": 1,
            "session": "robot-8",
            "seq": 10,
            "obs": protocol.encode_observation(o[0]),
        }
        ws.send(protocol.pack(msg))
        first = protocol.unpack(ws.recv(timeout=30))
        ws.send(protocol.pack(msg | {"id": 2}))
        again = protocol.unpack(ws.recv(timeout=30))
        assert first["step"] == again["step"] == 1 and again["replayed"] and again["id"] == 2
        assert first["normalized"]["data"] == again["normalized"]["data"]
        ws.send(protocol.pack(msg | {"id": 3, "seq": 9}))
        stale = protocol.unpack(ws.recv(timeout=30))
        assert stale["type"] == "error" and stale["code"] == "stale_seq" and stale["field"] == "seq"
    b.close()


def test_variable_cloud_sizes(server, rng):
    policy = Policy(server.bundle, max_points=MAX_POINTS)
    with PolicyClient(server.url) as client:
        for i, m in enumerate([0, 5, 64, 65, 128]):
            o = raw_obs(rng, m)
            np.testing.assert_array_equal(
                client.infer(o, key=keyed(i)).normalized, policy.step(o, key=keyed(i)).normalized
            )
        with pytest.raises(ServerError, match=r"M ≤ 128") as e:
            client.infer(raw_obs(rng, MAX_POINTS + 1))
        assert e.value.field == "obs/pointcloud/xyz"


# --- malformed input ---------------------------------------------------------------------------------------
def malformed_messages(rng: np.random.Generator, n: int) -> list:
    """``n`` messages that break the protocol in every way we can think of, cycling through kinds."""
    good = {"type": "infer", "id": 5, "obs": protocol.encode_observation(raw_obs(rng))}
    good_bytes = protocol.pack(good)

    def with_obs(**changes):
        obs = raw_obs(rng)
        for k, v in changes.items():
            k = k.replace("__", "/")
            if v is None:
                obs.pop(k)
            else:
                obs[k] = v
        return protocol.pack({"type": "infer", "id": 5, "obs": protocol.encode_observation(obs)})

    def with_array(key, arr_map):
        msg = {"type": "infer", "id": 5, "obs": dict(good["obs"])}
        msg["obs"][key] = arr_map
        return protocol.pack(msg)

    kinds = [
        lambda: rng.bytes(int(rng.integers(1, 300))),
        lambda: "a text frame " + str(rng.integers(1000)),
        lambda: msgpack.packb([1, 2, 3]),
        lambda: msgpack.packb(int(rng.integers(1 << 30))),
        lambda: msgpack.packb({"id": 1}),
        lambda: msgpack.packb({"type": "launch", "id": 1}),
        lambda: msgpack.packb({"type": "infer", "id": 1}),
        lambda: msgpack.packb({"type": "infer", "id": 1, "obs": [1, 2]}),
        lambda: msgpack.packb({"type": "infer", "id": "x", "obs": {}}),
        lambda: msgpack.packb({"type": "infer", "id": 1, "session": 3, "obs": {}}),
        lambda: msgpack.packb({"type": "infer", "id": 1, "seq": -1, "obs": {}}),
        lambda: msgpack.packb({"type": "reset", "id": 1, "extra": True}),
        lambda: msgpack.packb({1: 2}),
        lambda: good_bytes[: int(rng.integers(1, len(good_bytes) - 1))],
        lambda: with_obs(qpos__torso=None),
        lambda: with_obs(camera=np.zeros(3, np.float32)),
        lambda: with_obs(qpos__torso=np.zeros(int(rng.integers(5, 9)), np.float32)),
        lambda: with_obs(qpos__left_arm=np.zeros((2, 6), np.float32)),
        lambda: with_obs(odom__base_velocity=np.zeros(3, np.int32)),
        lambda: with_obs(pointcloud__rgb=np.zeros((64, 3), np.float32)),
        lambda: with_obs(pointcloud__xyz=np.full((64, 3), np.nan, np.float32)),
        lambda: with_obs(qpos__left_gripper=np.float32(np.inf)),
        lambda: with_obs(pointcloud__mask=np.ones(3, bool)),
        lambda: with_obs(pointcloud__xyz=np.zeros((MAX_POINTS + 7, 3), np.float32)),
        lambda: with_array("qpos/torso", {"dtype": "float32", "shape": [4], "data": b"\x00" * 15}),
        lambda: with_array("qpos/torso", {"dtype": "complex64", "shape": [4], "data": b"\x00" * 32}),
        lambda: with_array("qpos/torso", {"dtype": "float32", "shape": [-4], "data": b""}),
        lambda: with_array("qpos/torso", {"dtype": "float32", "shape": "4", "data": b"\x00" * 16}),
        lambda: with_array("qpos/torso", {"dtype": "float32", "shape": [4], "data": "text"}),
        lambda: with_array("qpos/torso", [0.0, 0.0, 0.0, 0.0]),
        lambda: protocol.pack(good | {"key": protocol.encode_array(np.zeros(3, np.uint32))}),
        lambda: protocol.pack(good | {"key": protocol.encode_array(np.zeros(2, np.int64))}),
    ]
    return [kinds[i % len(kinds)]() for i in range(n)]


def test_1000_malformed_messages_get_an_error_each_and_break_nothing(server, rng):
    messages = malformed_messages(rng, 1000)
    codes = {}
    with connect(server.url, compression=None) as ws:
        for i, m in enumerate(messages):
            ws.send(m)
            reply = protocol.unpack(ws.recv(timeout=30))
            assert reply["type"] == "error", (i, m[:80], reply)
            assert reply["code"] in ("bad_message", "bad_request", "bad_observation"), reply
            assert reply["message"] and "receive_to_reply_ms" in reply["timing"]
            codes[reply["code"]] = codes.get(reply["code"], 0) + 1
            if reply["code"] == "bad_observation":
                assert reply["field"].startswith("obs/") and reply["id"] == 5
    assert set(codes) == {"bad_message", "bad_request", "bad_observation"}
    assert server.alive()
    o = raw_obs(rng)
    with PolicyClient(server.url) as client:
        reply = client.infer(o, key=keyed(0))
    np.testing.assert_array_equal(
        reply.normalized, Policy(server.bundle, max_points=MAX_POINTS).step(o, key=keyed(0)).normalized
    )


def test_an_oversized_frame_closes_only_its_connection_and_the_client_reconnects(server, rng):
    limit = server.health()["max_message_bytes"]
    with connect(server.url, compression=None) as ws, pytest.raises(ConnectionClosed) as e:
        ws.send(b"\x00" * (limit + 1))
        ws.recv(timeout=30)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009
    client = PolicyClient(server.url)
    o = raw_obs(rng)
    client.infer(o)
    huge = raw_obs(rng, 1)
    huge["pointcloud/xyz"] = np.zeros((limit // 8, 3), np.float64)  # > limit bytes
    huge["pointcloud/rgb"] = np.zeros((limit // 8, 3), np.uint8)
    with pytest.raises(ServerError, match="closed the connection"):
        client.infer(huge)
    assert client.infer(o).step == 2  # reconnected, same session
    assert client.reconnects == 1
    client.close()
    assert server.alive()


# --- concurrency --------------------------------------------------------------------------------------------
def test_eight_concurrent_clients_all_get_correct_answers(server):
    n_clients, n_steps = 8, 4
    streams = [[raw_obs(np.random.default_rng(100 + c)) for _ in range(n_steps)] for c in range(n_clients)]
    barrier = threading.Barrier(n_clients)
    replies: dict[int, list] = {}
    errors: list[BaseException] = []

    def run(c: int) -> None:
        try:
            with PolicyClient(server.url, session=f"concurrent-{c}") as client:
                client.reset()
                barrier.wait(timeout=60)
                replies[c] = [client.infer(o, key=keyed(1000 * c + t)) for t, o in enumerate(streams[c])]
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=run, args=(c,)) for c in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    policy = Policy(server.bundle, max_points=MAX_POINTS)
    for c in range(n_clients):
        policy.reset()
        for t, o in enumerate(streams[c]):
            local = policy.step(o, key=keyed(1000 * c + t))
            # Batched with others (bucket 8) the floats may differ in the last bits from batch 1.
            np.testing.assert_allclose(replies[c][t].normalized, local.normalized, atol=2e-5)
            assert replies[c][t].step == t + 1
    assert max(r.timing["batch_size"] for rs in replies.values() for r in rs) > 1  # requests were batched


def test_a_client_vanishing_mid_request_disturbs_no_one(server, rng):
    o = raw_obs(rng)
    expected = Policy(server.bundle, max_points=MAX_POINTS).step(o, key=keyed(4)).normalized
    stop = threading.Event()
    results, errors = [], []

    def steady() -> None:
        try:
            with PolicyClient(server.url) as client:
                while not stop.is_set():
                    client.reset()
                    results.append(client.infer(o, key=keyed(4)).normalized)
        except BaseException as e:
            errors.append(e)

    t = threading.Thread(target=steady)
    t.start()
    for i in range(20):  # send a request, hang up before the answer (with and without a named session)
        msg = {"type": "infer", "id": i, "obs": protocol.encode_observation(raw_obs(rng))}
        if i % 2:
            msg["session"] = f"vanishing-{i}"
        with connect(server.url, compression=None, close_timeout=0.1) as ws:
            ws.send(protocol.pack(msg))
            ws.socket.close()  # abrupt: no close frame
    time.sleep(0.5)
    stop.set()
    t.join(60)
    assert not errors and len(results) >= 3
    for r in results:
        np.testing.assert_allclose(r, expected, atol=2e-5)
    assert server.alive()


# --- health, compilation ----------------------------------------------------------------------------------
def test_health_endpoint_and_no_compilation_after_start(server, rng):
    with PolicyClient(server.url) as client:  # every kind of request once, so this test stands alone
        client.observe(raw_obs(rng, 100))
        client.infer(raw_obs(rng, 30))
        meta = client.metadata()
    health = server.health()
    for d in (meta, health):
        assert d["protocol"] == protocol.PROTOCOL_VERSION
        assert d["batch_buckets"] == [1, 8] and d["point_buckets"] == [64, 128]
        assert d["model_config"]["embed_dim"] == server.bundle.model_config.embed_dim
        assert d["norm_stats"]["format"] == "brs_jax.NormStats"
        assert d["observation"]["max_points"] == MAX_POINTS
        assert d["actions"]["left_arm"] == [8, 6]
    assert health["stats"]["compiles_after_ready"] == 0, health["stats"]
    assert health["stats"]["compiles_before_ready"] >= 8  # the counter works: start-up compiled everything
    assert health["stats"]["infer_requests"] >= 1 and health["stats"]["errors"] >= 1000
    assert server.alive()
    assert "Traceback" not in server.stderr.read_text()
