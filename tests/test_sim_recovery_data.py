"""Recovery data (``--action-noise``, DART): the robot executes noisy actions while the file records the
expert's clean commands; the labelling function is the one the environment's step applies."""

from __future__ import annotations

import h5py
import jax
import numpy as np
import pytest

from brs_jax.sim import collect

TASK = "wipe_table"  # the env and runner fixtures of conftest.py
BATCH, STEPS = 3, 12
SEEDS = np.arange(BATCH)


@pytest.fixture(scope="module")
def clean(runner):
    return runner.run(SEEDS, max_steps=STEPS)[0]


@pytest.fixture(scope="module")
def noisy(runner):
    return runner.run(SEEDS, max_steps=STEPS, action_noise=0.2)[0]


def test_label_is_the_command_the_step_applies(runner):
    states = runner.reset(jax.vmap(jax.random.key)(np.asarray(SEEDS, np.uint32)))
    expert_states = runner.init(states)
    for i in range(3):
        action, expert_states = runner.act(states, expert_states, jax.random.split(jax.random.key(i), BATCH))
        nxt = runner.step(states, action)
        for got, want in zip(
            jax.tree.leaves(runner.label(states, action)), jax.tree.leaves(nxt.info["command"])
        ):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        states = nxt


def test_noise_moves_the_robot_but_the_labels_stay_the_experts(clean, noisy, runner):
    # Step 0 starts from the same state: the same expert command is recorded although a noisy one ran.
    for k in ("base_velocity", "upper", "gripper_stroke"):
        np.testing.assert_array_equal(noisy.command[k][0], clean.command[k][0])
    # The noise took the robot elsewhere: the observed joints differ from the next step on.
    q = "qpos/left_arm"
    assert np.array_equal(noisy.obs[q][0], clean.obs[q][0])
    assert not np.allclose(noisy.obs[q][1:], clean.obs[q][1:], atol=1e-4)
    # Deterministic under the seeds.
    again = runner.run(SEEDS, max_steps=STEPS, action_noise=0.2)[0]
    np.testing.assert_array_equal(again.obs[q], noisy.obs[q])
    np.testing.assert_array_equal(again.command["upper"], noisy.command["upper"])
    with pytest.raises(ValueError, match="action_noise"):
        runner.run(SEEDS, max_steps=1, action_noise=-0.1)


def test_noise_goes_only_to_the_named_parts(clean, runner):
    """noise_parts=("left_arm",): the left arm is pushed off its clean path, the right arm barely moves."""
    left = runner.run(SEEDS, max_steps=3, action_noise=0.2, noise_parts=("left_arm",))[0]
    moved = {
        k: np.abs(left.obs[f"qpos/{k}"][1] - clean.obs[f"qpos/{k}"][1]).max()
        for k in ("left_arm", "right_arm")
    }
    assert moved["left_arm"] > 1e-3 and moved["right_arm"] < 0.1 * moved["left_arm"], moved
    with pytest.raises(ValueError, match="--noise-parts: unknown action key 'base'"):
        runner.run(SEEDS, max_steps=1, action_noise=0.2, noise_parts=("base",))


def test_collected_file_records_the_noise(env, runner, tmp_path):
    path = tmp_path / "recovery.h5"
    res = collect.collect(
        env, 2, path, batch_size=BATCH, keep_failures=True, progress=False, runner=runner, action_noise=0.2
    )
    assert res.episodes == 2
    with h5py.File(path, "r") as f:
        assert f.attrs["brs_jax_action_noise"] == pytest.approx(0.2)
        assert f.attrs["brs_jax_noise_parts"] == ",".join(collect.NOISE_PARTS)


def test_collection_stops_once_the_attempts_left_cannot_succeed(env, monkeypatch, tmp_path):
    # An expert that always fails (as under too much noise): 4 episodes wanted, at most 6 attempts in
    # batches of 2 — after 2 batches the 2 attempts left cannot give 4 episodes, so the third never runs.
    calls = []

    class FailingRunner:
        def run(self, seeds, **kwargs):
            calls.append(list(seeds))
            return None, []

    monkeypatch.setattr(collect, "select_episodes", lambda ro, keep, n: ([], [], 0))
    with pytest.raises(RuntimeError, match=r"0 of 4 episodes succeeded in 4 attempts.*lower --action-noise"):
        collect.collect(
            env, 4, tmp_path / "x.h5", batch_size=2, max_attempts=6, progress=False,
            runner=FailingRunner(), action_noise=0.3,
        )  # fmt: skip
    assert calls == [[0, 1], [2, 3]]
    assert not (tmp_path / "x.h5").exists()
