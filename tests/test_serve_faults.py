"""The inference server under bad input and faults, as a real process on loopback (issue 17): values no robot
can produce, a seeded fuzz campaign, clients pipelining past the limits, clients hanging up on queued work,
and the log lines of ``--log-level``."""

from __future__ import annotations

import time

import numpy as np
import pytest
from websockets.sync.client import connect

from brs_jax import layout, protocol
from brs_jax.client import PolicyClient, ServerError
from brs_jax.policy import Policy
from tests.serve_fuzz import check_reply, fuzz_messages
from tests.test_policy import raw_obs
from tests.test_serve import Server, keyed, serving

MAX_POINTS = 128
MAX_QUEUE, MAX_SESSION_QUEUE = 32, 4


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    args = ("--max-points", str(MAX_POINTS), "--batch-buckets", "1,8", "--max-queue", str(MAX_QUEUE),
            "--max-session-queue", str(MAX_SESSION_QUEUE), "--log-level", "INFO")  # fmt: skip
    with serving(tmp_path_factory.mktemp("serve_faults"), None, *args) as s:
        yield s


def _wait_idle(server: Server, timeout: float = 60.0) -> dict:
    """The health stats once nothing is outstanding any more."""
    deadline = time.monotonic() + timeout
    while (stats := server.health()["stats"])["queued"]:
        assert time.monotonic() < deadline, stats
        time.sleep(0.05)
    return stats


def test_log_level_info_prints_the_start_up_lines(server):
    log = server.stderr.read_text()
    assert "brs_jax.policy INFO compiled act[B=8]" in log and "compiled normalize[B=1,M=64]" in log
    assert "brs_jax.serve INFO serving ws://" in log and "compiled and warmed up" in log


def test_a_joint_value_no_robot_reads_is_refused_and_leaves_the_session_as_it_was(server, rng):
    good, bad = raw_obs(rng), raw_obs(rng)
    bad["qpos/torso"] = np.array([0.0, 2e38, 0.0, 0.0], np.float32)  # finite float32, overflows 2 (x - low)
    fresh = Policy(server.bundle, max_points=MAX_POINTS).step(good, key=keyed(3))
    with PolicyClient(server.url, session="huge-torso") as client:
        with pytest.raises(ServerError) as e:
            client.infer(bad, key=keyed(3))
        assert e.value.field == "obs/qpos/torso" and e.value.code == "bad_observation"
        assert "2e+38" in str(e.value) and "[-2.993, 2.731] rad" in str(e.value)
        reply = client.infer(good, key=keyed(3))
    assert reply.step == 1 and np.isfinite(reply.normalized).all()
    np.testing.assert_array_equal(reply.normalized, fresh.normalized)  # as a session that never saw it
    for k in layout.ACTION_KEYS:
        np.testing.assert_array_equal(reply.actions[k], fresh.parts[k])


def test_390_fuzzed_messages_each_get_the_reply_naming_their_field(server):
    messages = list(fuzz_messages(np.random.default_rng(17), 390, max_points=MAX_POINTS))
    before = server.health()["stats"]
    failures, kinds = [], set()
    with connect(server.url, compression=None, max_size=None) as ws:
        for m in messages:
            ws.send(m.data)
            reply = protocol.unpack(ws.recv(timeout=60))
            problem = check_reply(m, reply)
            if problem:
                failures.append(problem)
            kinds.add(reply.get("code", reply["type"]))
    assert not failures, failures[:10]
    assert kinds == {"actions", "bad_message", "bad_request", "bad_observation"}
    after = server.health()["stats"]
    assert after.get("internal_errors", 0) == before.get("internal_errors", 0) == 0
    assert after.get("non_finite", 0) == 0
    assert server.alive() and "Traceback" not in server.stderr.read_text()


def _pipeline(server: Server, sessions: list[str], rng) -> list[dict]:
    """Send one infer request per entry of ``sessions`` without waiting, then read every reply."""
    obs = protocol.encode_observation(raw_obs(rng))
    with connect(server.url, compression=None) as ws:
        for i, s in enumerate(sessions):
            ws.send(protocol.pack({"type": "infer", "id": i, "session": s, "obs": obs}))
        replies = [protocol.unpack(ws.recv(timeout=60)) for _ in sessions]
    assert sorted(r["id"] for r in replies) == list(range(len(sessions)))  # one reply each
    return replies


def test_pipelining_past_the_session_and_server_limits_gets_overloaded(server, rng):
    replies = _pipeline(server, ["pipelined"] * 40, rng)
    refused = [r for r in replies if r["type"] == "error"]
    assert refused and all(r["code"] == "overloaded" for r in refused)
    assert all(f"--max-session-queue {MAX_SESSION_QUEUE}" in r["message"] for r in refused)
    assert len(replies) - len(refused) >= MAX_SESSION_QUEUE  # the first ones were admitted and answered
    assert [r["step"] for r in replies if r["type"] == "actions"] == list(range(1, 41 - len(refused)))

    replies = _pipeline(server, [f"wide-{i}" for i in range(200)], rng)
    refused = [r for r in replies if r["type"] == "error"]
    assert refused and all(r["code"] == "overloaded" for r in refused)
    assert all(f"--max-queue {MAX_QUEUE}" in r["message"] for r in refused)
    assert _wait_idle(server)["queued"] == 0
    meta = server.health()
    assert meta["max_queue"] == MAX_QUEUE and meta["max_session_queue"] == MAX_SESSION_QUEUE


def test_a_client_hanging_up_drops_its_queued_work(server, rng):
    before = _wait_idle(server)
    obs = protocol.encode_observation(raw_obs(rng))
    with connect(server.url, compression=None, close_timeout=0.1) as ws:
        for i in range(MAX_QUEUE):  # named sessions: work a reconnecting client could have resumed
            ws.send(protocol.pack({"type": "infer", "id": i, "session": f"gone-{i}", "obs": obs}))
        ws.socket.close()  # abrupt: no close frame, no reply read
    after = _wait_idle(server)
    ran = after.get("infer_requests", 0) - before.get("infer_requests", 0)
    dropped = after.get("dropped", 0) - before.get("dropped", 0)
    assert ran + dropped == MAX_QUEUE and dropped > 0 and ran < MAX_QUEUE, (ran, dropped)
    assert server.alive()


def test_non_finite_actions_are_never_sent_nor_stored(tmp_path, rng):
    """A bundle whose weights went NaN (a diverged export): every step's result is non-finite. The server
    answers each with an error and keeps the session at step 0, instead of sending NaN actions."""
    import dataclasses

    import jax

    from tests.test_policy import tiny_bundle

    good = tiny_bundle()
    poisoned = dataclasses.replace(good, params=jax.tree.map(lambda x: x * np.nan, good.params))
    with (
        serving(tmp_path, poisoned, "--max-points", "64", "--batch-buckets", "1") as server,
        PolicyClient(server.url, session="poisoned") as client,
    ):
        for call in (client.observe, client.infer, client.infer):
            with pytest.raises(ServerError) as e:
                call(raw_obs(rng))
            assert e.value.code == "internal" and "non-finite" in str(e.value)
            assert "the session stays at step 0" in str(e.value)
        stats = client.metadata()["stats"]
    assert stats["non_finite"] == 3 and stats.get("infer_requests", 0) == 0
