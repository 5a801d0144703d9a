"""TFDS/RLDS export: step records in array_record, read back bit for bit, built without TensorFlow."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from brs_jax.data import (
    DataError,
    keys,
    list_episodes,
    read_attrs,
    read_episode,
    synthetic,
    write_training_file,
)
from brs_jax.data.rlds import export_rlds, open_rlds, read_rlds


def _assert_same(a: dict, b: dict):
    assert set(a) == set(b)
    for k in a:
        x, y = np.asarray(a[k]), b[k]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k


def test_round_trip_is_bit_exact(tmp_path):
    train = tmp_path / "train.hdf5"
    eps = synthetic.write_synthetic_training_file(train, seed=5, num_demos=3, num_points=(2, 9), goal_dim=2)
    # Per-step shapes that differ between episodes in more than one axis (camera images).
    rng = np.random.default_rng(0)
    for i, ep in enumerate(eps):
        ep[keys.rgb_image("head")] = rng.integers(
            0, 256, (len(ep[keys.GOAL]), 2 + i, 3 + i, 3), dtype=np.uint8
        )
    write_training_file(train, eps, demo_attrs={"horizon": 7})
    recs = synthetic.write_synthetic_recordings(
        tmp_path / "rec", seed=6, num_episodes=1, num_points=(2, 4), goal_dim=2
    )
    out = export_rlds([str(train)], str(tmp_path / "tfds"), progress=False)
    assert os.path.isdir(out) and any(
        f.endswith("-of-00001") and "array_record" in f for f in os.listdir(out)
    )
    got = list(read_rlds(out))
    assert [m["index"] for m, _ in got] == [0, 1, 2]
    for (meta, ep), src in zip(got, eps):
        _assert_same(src, ep)
        assert meta["group"] == f"demo_{meta['index']}" and meta["attrs"]["horizon"] == 7
    source, meta = open_rlds(out)
    assert len(source) == sum(len(e[keys.GOAL]) for e in eps)
    first, last = source[0], source[len(eps[0][keys.GOAL]) - 1]
    assert first["is_first"] and not first["is_last"] and last["is_last"] and last["is_terminal"]
    assert first["observation"]["joint_state"]["left_arm"]["joint_position"].dtype == np.float64
    assert meta["files"][str(train)]["num_demos"] == 3
    # A recording exports too (its keys differ from the training file's, so separately).
    ((_, rec),) = read_rlds(export_rlds(recs, str(tmp_path / "tfds_rec"), progress=False))
    _assert_same(read_episode(list_episodes(recs[0])[0]), rec)
    assert read_attrs(recs[0])["horizon"] == len(rec[keys.ACTION["torso"]])


def test_export_refuses_mixed_keys_and_existing_output(tmp_path):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    synthetic.write_synthetic_training_file(a, num_demos=1, num_points=(2, 3))
    synthetic.write_synthetic_training_file(b, num_demos=1, num_points=(2, 3), images=(2, 2))
    with pytest.raises(DataError, match="keys differ"):
        export_rlds([str(a), str(b)], str(tmp_path / "x"), progress=False)
    export_rlds([str(a)], str(tmp_path / "y"), progress=False)
    with pytest.raises(DataError, match="already exists"):
        export_rlds([str(a)], str(tmp_path / "y"), progress=False)
    export_rlds([str(a)], str(tmp_path / "y"), overwrite=True, progress=False)


def test_split_over_the_in_memory_limit(tmp_path, monkeypatch):
    """tfds spills splits over its in-memory limit (1 GB) through TensorFlow; the export raises the limit for its
    own run. Shown with the limit shrunk to 1 kB instead of writing gigabytes."""
    from tensorflow_datasets.core import shuffle

    from brs_jax.data.rlds import BrsRlds

    src = tmp_path / "s.hdf5"
    eps = synthetic.write_synthetic_training_file(src, seed=2, num_demos=2, num_points=(2, 5))
    monkeypatch.setattr(shuffle, "MAX_MEM_BUFFER_SIZE", 1000)
    plain = BrsRlds(sources=[str(src)], data_dir=str(tmp_path / "plain"), file_format="array_record")
    with pytest.raises(ModuleNotFoundError, match="tensorflow"):  # what a >1 GB split does without the fix
        plain.download_and_prepare()
    out = export_rlds([str(src)], str(tmp_path / "fixed"), progress=False)
    assert shuffle.MAX_MEM_BUFFER_SIZE == 1000  # restored
    for (_, ep), ref in zip(read_rlds(out), eps):
        _assert_same(ref, ep)


def test_export_and_read_without_tensorflow(tmp_path):
    """TensorFlow is absent from the environment, and a fresh interpreter exports and reads back without it."""
    assert importlib.util.find_spec("tensorflow") is None, (
        "TensorFlow must not be installed: the export runs without it"
    )
    src = tmp_path / "s.hdf5"
    synthetic.write_synthetic_training_file(src, seed=1, num_demos=2, num_points=(2, 5))
    script = textwrap.dedent(
        f"""
        import sys
        try:
            import tensorflow
            raise SystemExit("tensorflow importable")
        except ImportError:
            pass
        from brs_jax.data.rlds import export_rlds, read_rlds
        out = export_rlds([{str(src)!r}], {str(tmp_path / "t")!r}, progress=False)
        n = sum(len(ep["action/torso"]) for _, ep in read_rlds(out))
        print("steps", n, "tensorflow" in sys.modules)
        """
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    steps = sum(len(e["action/torso"]) for e in (read_episode(r) for r in list_episodes(src)))
    assert res.stdout.strip().splitlines()[-1] == f"steps {steps} False"


def test_without_the_rlds_extra_the_export_says_what_to_install(tmp_path):
    """tensorflow-datasets is the optional extra [rlds]: without it the module and the CLI name the install."""
    src = tmp_path / "s.hdf5"
    synthetic.write_synthetic_training_file(src, seed=1, num_demos=1, num_points=(2, 5))
    script = textwrap.dedent(
        f"""
        import sys
        sys.modules["tensorflow_datasets"] = None  # as if not installed
        from brs_jax.data import cli
        try:
            import brs_jax.data.rlds
        except ModuleNotFoundError as e:
            print("module:", e.name, e)
        sys.exit(cli.main(["convert", {str(src)!r}, "--to", "tfds", "--out", {str(tmp_path / "t")!r}]))
        """
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    hint = 'pip install "brs-jax[rlds]"'
    assert res.returncode == 2, res.stderr[-3000:]
    assert res.stdout.startswith("module: tensorflow_datasets ") and hint in res.stdout
    assert res.stderr.startswith("error: ") and hint in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "t").exists()
