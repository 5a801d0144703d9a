"""``python -m brs_jax.data``: every flag documented; info, stats, convert, show on synthetic files."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
from PIL import Image

from brs_jax.data import synthetic
from brs_jax.data.cli import build_parser, main
from brs_jax.normalize import NormStats


def test_help_explains_every_flag():
    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subs.choices) == {"info", "stats", "convert", "verify", "show"}
    for name, sub in subs.choices.items():
        for action in sub._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help and len(action.help) > 10, (name, action.dest)
    out = subprocess.run(
        [sys.executable, "-m", "brs_jax.data", "convert", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "--task" in out.stdout and "--drop-images" in out.stdout


def test_info_stats_and_show(tmp_path, capsys):
    path = tmp_path / "d.hdf5"
    synthetic.write_synthetic_training_file(path, seed=3, num_demos=2, lengths=[20, 30], num_points=(50, 80))
    assert main(["info", str(path), "--json"]) == 0
    (info,) = json.loads(capsys.readouterr().out)
    assert (info["layout"], info["episodes"], info["steps"], info["length_max"]) == ("training", 2, 50, 30)
    assert info["duration_s"] == 5.0 and info["rates_hz"]["recording_freq"] == 10.0
    with h5py.File(path, "r") as f:
        n_max = {f[f"demo_{i}/obs/point_cloud/fused/xyz"].shape[1] for i in range(2)}
    assert info["keys"]["obs/point_cloud/fused/xyz"] == sorted(f"(T, {n}, 3) float32" for n in n_max)
    assert info["keys"]["action/left_gripper"] == ["(T,) float64"]
    assert main(["info", str(path)]) == 0
    assert "training file, 2 episode(s), 50 steps (5.0 s)" in capsys.readouterr().out

    out = tmp_path / "stats.json"
    assert main(["stats", str(path), "--task", synthetic.SYNTHETIC_TASK, "--out", str(out)]) == 0
    assert "prop/qpos/torso" in capsys.readouterr().out
    assert NormStats.load(str(out)).observed["action/torso"]["count"] == 50
    assert main(["stats", str(path)]) == 2  # no task: a clear error, not a traceback
    assert "clean_the_toilet" in capsys.readouterr().err

    png = tmp_path / "show.png"
    args = ["show", str(path), "--episode", "1", "--frame", "7", "--task", synthetic.SYNTHETIC_TASK, "--out"]
    assert main([*args, str(png)]) == 0
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # coloured points and plots, not a blank canvas
    assert main(["show", str(path), "--episode", "5", "--out", str(png)]) == 2


@pytest.mark.parametrize("to", ["training", "tfds"])
def test_convert(tmp_path, capsys, to):
    synthetic.write_synthetic_recordings(tmp_path / "rec", seed=1, num_episodes=2, num_points=(4, 9))
    out = tmp_path / ("train.hdf5" if to == "training" else "tfds")
    argv = [
        "convert",
        str(tmp_path / "rec"),
        "--to",
        to,
        "--out",
        str(out),
        "--task",
        synthetic.SYNTHETIC_TASK,
    ]
    assert main(argv) == 0
    assert str(out) in capsys.readouterr().out
    if to == "training":
        assert main(["verify", str(out)]) == 0
    else:
        assert main(argv) == 2 and "already exists" in capsys.readouterr().err
        assert main([*argv, "--overwrite"]) == 0
