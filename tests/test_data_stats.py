"""compute_norm_stats: one pass over low-dim fields; versioned JSON that is validated when loaded."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from brs_jax import layout
from brs_jax.data import compute_norm_stats, keys, list_episodes, read_episode, synthetic
from brs_jax.normalize import NormStats, NormStatsError


def test_observed_statistics_equal_numpy(tmp_path, monkeypatch):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    synthetic.write_synthetic_training_file(a, seed=1, num_demos=3, num_points=(2, 4), arm_columns=7)
    synthetic.write_synthetic_recordings(tmp_path / "rec", seed=2, num_episodes=2, num_points=(2, 4))
    synthetic.write_synthetic_training_file(b, seed=3, num_demos=1, num_points=(2, 4))
    spec = layout.REFERENCE_TASKS["put_items_onto_shelves"]

    read, original = [], h5py.Dataset.__getitem__

    def recording_getitem(self, key):
        read.append(self.name)
        return original(self, key)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", recording_getitem)
    stats = compute_norm_stats([str(a), str(tmp_path / "rec"), str(b)], spec)
    monkeypatch.undo()
    assert read and not [n for n in read if "point_cloud" in n or "/rgb/" in n]  # low-dim fields only
    assert not stats.differences(NormStats.reference(spec))  # the normalisation is the task's reference one
    eps = [read_episode(r) for p in (a, *sorted((tmp_path / "rec").iterdir()), b) for r in list_episodes(p)]
    arm = np.concatenate([e[keys.joint_state("left_arm")][:, :6] for e in eps])  # first 6 of 7 columns
    grip = np.concatenate([e[keys.ACTION["right_gripper"]] for e in eps])
    obs = stats.observed
    assert obs["prop/qpos/left_arm"]["shape"] == [6] and obs["prop/qpos/left_arm"]["count"] == len(arm)
    np.testing.assert_allclose(obs["prop/qpos/left_arm"]["mean"], arm.mean(0), rtol=1e-12)
    np.testing.assert_allclose(obs["prop/qpos/left_arm"]["std"], arm.std(0), rtol=1e-10)
    np.testing.assert_array_equal(obs["prop/qpos/left_arm"]["min"], arm.min(0))
    np.testing.assert_array_equal(obs["action/right_gripper"]["max"], [grip.max()])
    assert set(obs) == {f"prop/{k}" for k in layout.PROP_KEYS} | {f"action/{k}" for k in layout.ACTION_KEYS}


def test_saved_json_round_trips_and_mismatches_are_errors(tmp_path):
    path = tmp_path / "g.hdf5"
    synthetic.write_synthetic_training_file(path, num_demos=2, goal_dim=3, pointcloud=False)
    stats = compute_norm_stats([str(path)], synthetic.goal_task_spec(3))
    assert stats.goal.width == 3 and stats.observed["goal"]["shape"] == [3]
    out = tmp_path / "norm_stats.json"
    stats.save(str(out))
    back = NormStats.load(str(out))
    assert back.to_dict() == stats.to_dict()
    d = json.loads(out.read_text())
    d["prop"]["qpos/torso"]["width"] = 5
    d["prop"]["qpos/torso"]["low"].append(0.0)
    d["prop"]["qpos/torso"]["high"].append(1.0)
    with pytest.raises(NormStatsError, match=r"qpos/torso.*width 5, expected 4"):
        NormStats.from_dict(d, "norm_stats.json")
    d = json.loads(out.read_text())
    del d["action"]["torso"]
    with pytest.raises(NormStatsError, match="keys"):
        NormStats.from_dict(d, "norm_stats.json")
    assert stats.differences(compute_norm_stats([str(path)], synthetic.goal_task_spec(3))) == []
