"""End-to-end training runs: the real WB-VIMA (``configs/smoke.py``: same architecture, narrow layers) on the
real loader over synthetic BRS files, through ``python -m brs_jax.train`` in subprocesses, as a user runs it.
The issue's must-show tests: logs + checkpoints + a bundle whose sampler equals the training process's (3),
bitwise resume after SIGKILL (1), 4-device data parallelism (2); then Ctrl-C, NaN and config refusal.

Every run is a subprocess so that it can be killed (SIGKILL, SIGINT), can have its own device count, and so
that all runs share one set of XLA flags. ``FAST_COMPILE`` turns LLVM's optimisations off: it cuts the compile
time of the train step about fourfold on this CPU and changes nothing these tests assert, since they compare
runs made under the same flags. The persistent compilation cache makes every run after the first nearly
compile-free.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from brs_jax import diffusion, networks
from brs_jax.checkpoint import CheckpointStore, load_bundle
from brs_jax.data.synthetic import write_synthetic_training_file
from brs_jax.export import main as export_main
from brs_jax.metrics import CSV_HEADER, read_csv, repair_csv
from brs_jax.train import build_parser
from brs_jax.train import main as train_main

REPO = Path(__file__).resolve().parents[1]
FAST_COMPILE = "--xla_backend_optimization_level=0"
ACTIONS_ENV, MARKER_ENV = "BRS_TEST_ACTIONS", "BRS_TEST_MARKER"
OBS_KEY, SAMPLE_KEY = 7, 8


# --- evaluation hooks, imported by the trainer subprocesses through eval.hooks --------------------------
def record_actions(cfg, workdir):
    """At the last step, sample actions with the params the training process holds and save them."""

    def hook(step, bundle):
        if step != cfg.train.num_steps:
            return {}
        obs = networks.fake_obs(bundle.model_config, 2, jax.random.key(OBS_KEY))
        actions = np.asarray(
            diffusion.sample(bundle.model_config, bundle.params, obs, jax.random.key(SAMPLE_KEY))
        )
        np.save(os.environ[ACTIONS_ENV], actions)
        return {"abs_action_mean": float(np.abs(actions).mean())}

    return hook


def block_at_step_3(cfg, workdir):
    """Hold the run at step 3 (after the step-2 checkpoint was started) until the test kills it."""

    def hook(step, bundle):
        if step == 3:
            Path(os.environ[MARKER_ENV]).touch()
            time.sleep(600)
        return {}

    return hook


def interrupt_at_step_5(cfg, workdir):
    """Press Ctrl-C at step 5: SIGINT to this process, handled as one from a terminal."""

    def hook(step, bundle):
        if step == 5:
            os.kill(os.getpid(), signal.SIGINT)
        return {}

    return hook


# Sampling from an exported bundle, in a subprocess under the same XLA flags as the trainer.
_SAMPLE_BUNDLE = f"""
import sys, jax, numpy as np
from brs_jax import diffusion, networks
from brs_jax.checkpoint import load_bundle
b = load_bundle(sys.argv[1])
obs = networks.fake_obs(b.model_config, 2, jax.random.key({OBS_KEY}))
np.save(sys.argv[2], np.asarray(diffusion.sample(b.model_config, b.params, obs, jax.random.key({SAMPLE_KEY}))))
"""


# --- helpers --------------------------------------------------------------------------------------------
def _env(**extra):
    return os.environ | {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": FAST_COMPILE} | extra


def _cmd(data, workdir, *overrides, resume=False):
    return [
        sys.executable, "-m", "brs_jax.train", "--config", str(REPO / "configs" / "smoke.py"),
        "--workdir", str(workdir), *(["--resume"] if resume else []),
        f"data.paths=('{data['file']}',)", f"data.cache_dir={data['cache']}", *overrides,
    ]  # fmt: skip


def _run(cmd, timeout=300, **env):
    return subprocess.run(cmd, cwd=REPO, env=_env(**env), capture_output=True, text=True, timeout=timeout)


def _steps(workdir):
    store = CheckpointStore(workdir, read_only=True)
    steps = store.all_steps()
    store.close()
    return steps


def _arrays(workdir, step, item):
    store = CheckpointStore(workdir, read_only=True)
    tree = jax.device_get(store.restore_single_device(step, item))
    store.close()
    return tree


def _assert_bitwise_equal(a, b):
    flat_a, flat_b = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in flat_a] == [p for p, _ in flat_b]
    for (path, x), (_, y) in zip(flat_a, flat_b):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), jax.tree_util.keystr(path)


def _event_tags(workdir):
    """Scalar tags and steps in the run's TensorBoard event files (TFRecord framing + Event protos)."""
    from tensorboardX.proto import event_pb2

    tags = {}
    for path in Path(workdir).glob("events.out.tfevents.*"):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
            pos += 12 + length + 4
            for v in event.summary.value:
                tags.setdefault(v.tag, set()).add(event.step)
    return tags


def _sigkill_once(cmd, env, log, ready, what):
    """Start a trainer, SIGKILL it as soon as ``ready()`` holds (polled every 10 ms)."""
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 240
        while not ready():
            assert proc.poll() is None, f"trainer exited early: {log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"the run never reached {what}"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_synthetic_training_file(root / "syn.h5", seed=0, num_demos=6, lengths=[20] * 6)
    return {"file": root / "syn.h5", "cache": root / "cache"}


@pytest.fixture(scope="module")
def full_run(data, tmp_path_factory):
    """The uninterrupted smoke run: 4 steps, a checkpoint every step, validation at 2 and 4, an eval hook at 4."""
    root = tmp_path_factory.mktemp("full")
    workdir = root / "run"
    overrides = (
        "train.checkpoint_every=1",
        "eval.every=4",
        "eval.hooks=('tests.test_train_run:record_actions',)",
    )
    r = _run(_cmd(data, workdir, *overrides), **{ACTIONS_ENV: str(root / "actions.npy")})
    assert r.returncode == 0, r.stderr[-3000:]
    return {"workdir": workdir, "actions": root / "actions.npy", "stderr": r.stderr}


# --- must-show 3: logs, checkpoints, bundle ----------------------------------------------------------------
def test_short_run_writes_events_csv_checkpoints_and_an_exportable_bundle(full_run, tmp_path):
    workdir = full_run["workdir"]
    rows = read_csv(workdir / "metrics.csv")
    steps_of = {}
    for r in rows:
        steps_of.setdefault(r["name"], []).append(int(r["step"]))
    assert steps_of["train/loss"] == [1, 2, 3, 4]
    assert steps_of["val/l1"] == [2, 4] and steps_of["val/diffusion_loss"] == [2, 4]
    assert steps_of["eval/abs_action_mean"] == [4]
    assert {"train/grad_norm", "train/lr", "train/mse_arms", "val/l1_left_arm"} <= set(steps_of)
    losses = [float(r["value"]) for r in rows if r["name"] == "train/loss"]
    assert all(np.isfinite(losses)) and 50 < losses[0] < 500  # ≈ 8·21 for a fresh net (spec b.8)
    lr = [float(r["value"]) for r in rows if r["name"] == "train/lr"]
    assert lr[0] == pytest.approx(5e-6, rel=1e-5) and lr[1] > lr[0]  # the reference's warm-up from lr_min
    tags = _event_tags(workdir)
    assert tags["train/loss"] == {1, 2, 3, 4} and tags["val/l1"] == {2, 4}
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["train"]["num_steps"] == 4 and saved["model"]["embed_dim"] == 32
    assert (workdir / "norm_stats.json").is_file()
    assert _steps(workdir) == [2, 3, 4]  # keep=3 latest, plus the best by val/l1 (2 or 4)
    store = CheckpointStore(workdir, read_only=True)
    assert store.best_step() in (2, 4)
    store.close()

    bundle_dir = tmp_path / "bundle"
    assert export_main(["--workdir", str(workdir), "--out", str(bundle_dir)]) == 0
    bundle = load_bundle(bundle_dir)
    assert bundle.meta["step"] == 4 and bundle.meta["ema"] is False
    assert bundle.model_config.embed_dim == 32 and bundle.norm_stats.source
    out = tmp_path / "bundle_actions.npy"
    r = _run([sys.executable, "-c", _SAMPLE_BUNDLE, str(bundle_dir), str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    trained, exported = np.load(full_run["actions"]), np.load(out)
    assert trained.shape == (2, 8, 21)
    np.testing.assert_array_equal(exported, trained)


def test_export_refuses_ema_that_was_not_trained(full_run, tmp_path, capsys):
    assert export_main(["--workdir", str(full_run["workdir"]), "--out", str(tmp_path / "b"), "--ema"]) == 1
    assert "no EMA params" in capsys.readouterr().err


# --- must-show 1: exact resume after SIGKILL; Ctrl-C -----------------------------------------------------
@pytest.fixture(scope="module")
def killed_and_resumed(data, tmp_path_factory):
    """The smoke run SIGKILLed at step 3 (its step-2 checkpoint durable), then resumed with --resume and
    interrupted by Ctrl-C at step 5."""
    root = tmp_path_factory.mktemp("killed")
    workdir, marker, log = root / "run", root / "at_step_3", root / "stderr.txt"
    hook = ("eval.every=1", "eval.hooks=('tests.test_train_run:block_at_step_3',)")
    _sigkill_once(
        _cmd(data, workdir, *hook), _env(**{MARKER_ENV: str(marker)}), log,
        lambda: marker.exists() and (workdir / "checkpoints" / "2").is_dir(), "a durable step-2 checkpoint",
    )  # fmt: skip
    killed_steps = _steps(workdir)
    hook = (
        "train.num_steps=8",
        "train.val_every=0",
        "eval.every=1",
        "eval.hooks=('tests.test_train_run:interrupt_at_step_5',)",
    )
    resumed = _run(_cmd(data, workdir, *hook, resume=True))
    return {"workdir": workdir, "killed_steps": killed_steps, "resumed": resumed}


def test_resume_after_sigkill_is_bitwise_exact(full_run, killed_and_resumed):
    run = killed_and_resumed
    assert run["killed_steps"] == [2]  # step 3 was computed, then lost with the process
    assert "resuming" in run["resumed"].stderr, run["resumed"].stderr[-3000:]
    for item in ("params", "train_state"):
        _assert_bitwise_equal(_arrays(run["workdir"], 4, item), _arrays(full_run["workdir"], 4, item))
    # The logs read like one run: the lost step 3 is logged once, by the resumed process.
    rows = [(r["name"], int(r["step"])) for r in read_csv(run["workdir"] / "metrics.csv")]
    assert [s for name, s in rows if name == "train/loss"] == [1, 2, 3, 4, 5]


def test_sigkill_at_the_first_compile_then_two_resumes_is_bitwise_exact(full_run, data, tmp_path):
    """Killed while its first train step compiles (an empty compilation cache makes that take seconds): no
    checkpoint and no metrics row yet. A run once left a 0-byte metrics.csv there, and every later --resume
    failed with KeyError: 'step'. Then resumed twice, the second time from a checkpoint, with overrides on
    both sides of --resume."""
    workdir, log = tmp_path / "run", tmp_path / "stderr.txt"
    env = _env(BRS_JAX_CACHE_DIR=str(tmp_path / "empty_xla_cache"))
    # metrics.csv is created right before the first step compiles.
    _sigkill_once(_cmd(data, workdir), env, log, (workdir / "metrics.csv").exists, "its metrics.csv")
    assert _steps(workdir) == [] and read_csv(workdir / "metrics.csv") == []
    first = _cmd(data, workdir, "train.num_steps=2")
    first = [*first[:-1], "--resume", first[-1]]  # an override after --resume, others before it
    r = _run(first)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _steps(workdir) == [2] and "resuming" not in r.stderr  # nothing to resume: it starts afresh
    r = _run(_cmd(data, workdir, resume=True))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in r.stderr and _steps(workdir) == [2, 4]
    for item in ("params", "train_state"):
        _assert_bitwise_equal(_arrays(workdir, 4, item), _arrays(full_run["workdir"], 4, item))
    rows = [(r["name"], int(r["step"])) for r in read_csv(workdir / "metrics.csv")]
    assert [s for name, s in rows if name == "train/loss"] == [1, 2, 3, 4]
    assert [s for name, s in rows if name == "val/l1"] == [2, 4]


def test_a_damaged_metrics_csv_is_repaired_on_resume_and_lost_rows_come_back_from_checkpoints(tmp_path):
    path, header = tmp_path / "metrics.csv", ",".join(CSV_HEADER)
    rows = "1,10.000,train/loss,2.5\r\n2,11.000,train/loss,2.25\r\n2,11.000,val/l1,0.5\r\n3,12.000,train/loss,2.0\r\n"
    saved = {2: (11.0, {"val/l1": 0.5}), 4: (13.0, {"val/l1": 0.25})}
    cases = {
        "empty": b"",
        "headerless": rows.encode(),
        "truncated": (header + "\r\n" + rows + "4,13.0").encode(),
        "garbled": (header + "\r\n" + rows[:30] + "\x00\xff,\r\n" + rows[30:]).encode(),
    }
    for case, content in cases.items():
        path.write_bytes(content)
        done = repair_csv(path, 2, saved)
        got = [(r["step"], r["name"], r["value"]) for r in read_csv(path)]
        if case == "empty":
            assert got == [("2", "val/l1", "0.5")] and "restored 1 row" in done, (case, done)
        else:
            assert got[-1] == ("2", "val/l1", "0.5") and len(got) >= 2 and done, (case, got, done)
            assert all(int(step) <= 2 for step, _, _ in got), case
        assert repair_csv(path, 2, saved) == ""  # repaired once: nothing left to do
    path.unlink()
    assert (
        repair_csv(path, 0) == "" and path.read_bytes() == f"{header}\r\n".encode()
    )  # a new run: the header only


def test_ctrl_c_saves_a_checkpoint_before_exiting(killed_and_resumed):
    r = killed_and_resumed["resumed"]
    assert r.returncode == 130, r.stderr[-3000:]
    assert "SIGINT: saving a checkpoint" in r.stderr and "stopped at step 5" in r.stderr
    assert _steps(killed_and_resumed["workdir"]) == [2, 4, 5]  # 5 is no checkpoint_every=2 step


# --- must-show 2: data parallelism over 4 devices -----------------------------------------------------------
def test_four_device_data_parallel_run_matches_the_one_device_run(full_run, data, tmp_path):
    """XLA reads --xla_force_host_platform_device_count when its CPU client starts, hence the subprocess.
    Same data, same keys: only the reduction order over the sharded batch differs."""
    workdir = tmp_path / "run"
    flags = f"{FAST_COMPILE} --xla_force_host_platform_device_count=4"
    r = _run(_cmd(data, workdir, "train.num_steps=3", "train.val_every=0"), XLA_FLAGS=flags)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "data parallel over 4 cpu device(s) in 1 process(es): batch 4 = 1 per device" in r.stderr
    four, one = _arrays(workdir, 3, "params"), _arrays(full_run["workdir"], 3, "params")
    diff = jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))), four, one)
    assert max(jax.tree.leaves(diff)) <= 1e-5, diff
    assert max(float(np.max(np.abs(x))) for x in jax.tree.leaves(one)) > 0.01  # not a comparison of zeros
    first = _arrays(full_run["workdir"], 2, "params")  # and training did move them in step 3
    assert max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(first))) > 0


# --- failure behaviour --------------------------------------------------------------------------------------
def test_workdir_of_another_config_is_refused_with_the_differing_fields(full_run, data, capsys):
    workdir = full_run["workdir"]
    before = (workdir / "config.json").stat().st_mtime_ns
    args = _cmd(data, workdir, "train.lr=0.001", "model.embed_dim=64", "train.num_steps=8", resume=True)[3:]
    assert train_main(args) == 1
    err = capsys.readouterr().err
    assert "train.lr: 0.0007 -> 0.001" in err and "model.embed_dim: 32 -> 64" in err
    assert "num_steps" not in err  # extending a run is allowed
    assert train_main(_cmd(data, workdir)[3:]) == 1
    assert "--resume" in capsys.readouterr().err
    assert (workdir / "config.json").stat().st_mtime_ns == before and _steps(workdir) == [2, 3, 4]


def test_non_finite_loss_stops_naming_the_step_and_keeps_the_last_good_checkpoint(data, tmp_path):
    # This run compiles a program of its own anyway (the learning rate is a constant in it), so it also
    # covers the loop with an EMA.
    workdir = tmp_path / "run"
    overrides = ("train.lr=1e30", "train.ema=true", "train.checkpoint_every=1", "train.val_every=0")
    r = _run(_cmd(data, workdir, *overrides))
    assert r.returncode == 1, r.stderr[-3000:]
    line = next(x for x in r.stderr.splitlines() if "non-finite loss at step" in x)
    bad = int(line.split("non-finite loss at step ")[1].split()[0])
    assert bad >= 2 and f"Last good checkpoint: step {bad - 1}" in line
    assert _steps(workdir) == list(range(max(1, bad - 3), bad))  # keep=3; nothing of the bad step
    for item in ("params", "ema_params"):
        assert all(np.isfinite(x).all() for x in jax.tree.leaves(_arrays(workdir, bad - 1, item)))
    raw, ema = _arrays(workdir, bad - 1, "params"), _arrays(workdir, bad - 1, "ema_params")
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(raw), jax.tree.leaves(ema)))
    assert export_main(["--workdir", str(workdir), "--out", str(tmp_path / "bundle")]) == 0
    assert load_bundle(tmp_path / "bundle").meta["ema"] is True  # EMA params are exported by default


def test_cli_help_explains_every_flag():
    parser = build_parser()
    for action in parser._actions:
        assert action.help, action.option_strings or action.dest
    assert "--resume" in parser.format_help() and "path=value" in parser.format_help()
