"""Windowing, padding and masks against hand-computed expectations from the spec (wbvima_spec a.3)."""

from __future__ import annotations

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.data import DataConfig, TrainLoader, keys, list_episodes, read_lowdim, synthetic
from brs_jax.data.windows import episode_offsets, gather_actions, window_index, window_steps

T, F = True, False


def test_window_index_counts_and_order():
    lengths = np.array([5, 3, 1, 2])
    ep, start = window_index(lengths, np.arange(4), obs_window=2)
    # T − 1 windows per episode for T_o = 2; a 1-step episode has none.
    assert ep.tolist() == [0, 0, 0, 0, 1, 1, 3]
    assert start.tolist() == [0, 1, 2, 3, 0, 1, 0]
    ep, start = window_index(lengths, np.array([1, 0]), obs_window=3)  # T − T_o + 1, in the order given
    assert ep.tolist() == [1, 0, 0, 0]
    assert start.tolist() == [0, 0, 1, 2]
    ep, start = window_index(lengths, np.arange(4), obs_window=1)
    assert len(ep) == lengths.sum()


def test_window_steps_first_last_and_boundaries():
    lengths = np.array([5, 3])
    offsets = episode_offsets(lengths)
    assert offsets.tolist() == [0, 5]
    # First window of episode 0, last window of episode 0, first window of episode 1 (T_o = 2, T_a = 8).
    obs, act, mask = window_steps(np.array([0, 0, 1]), np.array([0, 3, 0]), offsets, lengths, 2, 8)
    assert obs.tolist() == [[0, 1], [3, 4], [5, 6]]
    assert mask[0].tolist() == [[T, T, T, T, T, F, F, F], [T, T, T, T, F, F, F, F]]
    assert mask[1].tolist() == [[T, T, F, F, F, F, F, F], [T, F, F, F, F, F, F, F]]
    assert mask[2].tolist() == [[T, T, T, F, F, F, F, F], [T, T, F, F, F, F, F, F]]
    # Real entries point at the chunk's own steps, never across the episode boundary.
    assert act[1, 0, :2].tolist() == [3, 4] and act[1, 1, 0] == 4
    assert act[2, 0, :3].tolist() == [5, 6, 7] and act[2, 1, :2].tolist() == [6, 7]
    assert act[mask].max() < 8 and np.all(act[0][mask[0]] < 5)


def test_window_steps_other_horizons():
    lengths = np.array([4])
    offsets = episode_offsets(lengths)
    obs, act, mask = window_steps(np.array([0, 0]), np.array([0, 1]), offsets, lengths, 3, 2)
    assert obs.tolist() == [[0, 1, 2], [1, 2, 3]]
    assert mask.tolist() == [[[T, T], [T, T], [T, T]], [[T, T], [T, T], [T, F]]]
    obs, act, mask = window_steps(np.array([0]), np.array([3]), offsets, lengths, 1, 3)
    assert obs.tolist() == [[3]] and mask.tolist() == [[[T, F, F]]]
    assert act.tolist() == [[[3, 3, 3]]]  # padded entries point at the last step (their value is replaced)


def test_gather_actions_pads_with_ones():
    actions = np.arange(5 * 2, dtype=np.float32).reshape(5, 2) / 10
    offsets, lengths = episode_offsets(np.array([5])), np.array([5])
    _, act, mask = window_steps(np.array([0]), np.array([3]), offsets, lengths, 2, 4)
    out = gather_actions(actions, act, mask)
    np.testing.assert_array_equal(out[0, 0], [actions[3], actions[4], [1, 1], [1, 1]])
    np.testing.assert_array_equal(out[0, 1], [actions[4], [1, 1], [1, 1], [1, 1]])


def _loop_reference(raw_episodes, stats, ep_id, start, t_o, t_a):
    """A plain-loop transcription of the spec: obs [c, c+T_o), per obs step t the chunk actions[t:t+T_a] padded
    with ones, pad_mask True for real entries."""
    low = raw_episodes[ep_id]
    acts = stats.normalize_actions(low.action)
    prop = stats.normalize_prop(low.prop)
    n = low.length
    obs = np.stack([prop[start + k] for k in range(t_o)])
    chunk = np.ones((t_o, t_a, layout.ACTION_DIM), np.float32)
    mask = np.zeros((t_o, t_a), bool)
    for k in range(t_o):
        for j in range(t_a):
            if start + k + j < n:
                chunk[k, j] = acts[start + k + j]
                mask[k, j] = True
    return obs, chunk, mask


# (1, 100): ACT's chunk (ACTConfig.chunk_size) on episodes all shorter than it: mostly padding.
@pytest.mark.parametrize("t_o,t_a", [(2, 8), (3, 4), (1, 1), (1, 100)])
def test_loader_batches_match_the_spec_loop(tmp_path, t_o, t_a):
    path = tmp_path / "d.hdf5"
    synthetic.write_synthetic_training_file(
        path, seed=1, num_demos=4, lengths=[6, 9, 3, 7], num_points=(4, 8)
    )
    cfg = DataConfig(
        paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=8, obs_window=t_o, action_horizon=t_a,
        val_fraction=0.0, cache_dir=str(tmp_path / "cache"), progress=False,
    )  # fmt: skip
    loader = TrainLoader(cfg, batch_size=5)
    raw = [read_lowdim(r) for r in list_episodes(path)]
    assert loader.num_windows == sum(max(n - t_o + 1, 0) for n in [6, 9, 3, 7])
    seen = set()
    for step in range(loader.steps_per_epoch):
        b = loader.batch(step)
        assert b["obs"]["prop"].shape == (5, t_o, layout.PROP_DIM)
        assert b["actions"].shape == (5, t_o, t_a, layout.ACTION_DIM) and b["pad_mask"].dtype == bool
        for row, w in enumerate(loader.window_ids(step)):
            e, c = int(loader.window_episode[w]), int(loader.window_start[w])
            seen.add((e, c))
            obs, chunk, mask = _loop_reference(raw, loader.norm_stats, e, c, t_o, t_a)
            np.testing.assert_array_equal(b["obs"]["prop"][row], obs)
            np.testing.assert_array_equal(b["actions"][row], chunk)
            np.testing.assert_array_equal(b["pad_mask"][row], mask)
    # One epoch visits every window (episode starts and ends included).
    assert seen == {(e, c) for e, n in enumerate([6, 9, 3, 7]) for c in range(n - t_o + 1)}


def test_first_and_last_window_hand_values(tmp_path):
    """T = 4, T_o = 2, T_a = 8 with torso actions chosen so that the normalised values are known by hand."""
    ep = synthetic.synthetic_episode(0, 4, num_points=(3, 3))
    lo, hi = np.array(layout.TORSO_LOW), np.array(layout.TORSO_HIGH)
    # Raw torso action at step t = value that normalises to (t / 10) in every column.
    ep[keys.ACTION["torso"]] = np.stack([lo + (t / 10 + 1) / 2 * (hi - lo) for t in range(4)])
    ep[keys.ACTION["left_gripper"]] = np.array([90.0, 10.0, 50.0, 50.1])  # open, closed, closed (≤ 50), open
    path = tmp_path / "one.hdf5"
    from brs_jax.data import write_training_file

    write_training_file(path, [ep])
    cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=3, val_fraction=0.0,
                     cache_dir=str(tmp_path / "c"), progress=False)  # fmt: skip
    loader = TrainLoader(cfg, batch_size=3)
    assert loader.num_windows == 3
    b = loader.batch(0)
    order = np.argsort(loader.window_start[loader.window_ids(0)])
    torso = b["actions"][order][..., layout.ACTION_SLICES["torso"]]
    grip = b["actions"][order][..., layout.ACTION_SLICES["left_gripper"]][..., 0]
    # First window: obs (0, 1); chunks [0, 1, 2, 3, pad×4] and [1, 2, 3, pad×5].
    np.testing.assert_allclose(torso[0, 0, :, 0], [0.0, 0.1, 0.2, 0.3, 1, 1, 1, 1], atol=1e-6)
    np.testing.assert_allclose(torso[0, 1, :, 0], [0.1, 0.2, 0.3, 1, 1, 1, 1, 1], atol=1e-6)
    # Last window: obs (2, 3); chunks [2, 3, pad×6] and [3, pad×7].
    np.testing.assert_allclose(torso[2, 0, :, 0], [0.2, 0.3, 1, 1, 1, 1, 1, 1], atol=1e-6)
    np.testing.assert_allclose(torso[2, 1, :, 0], [0.3, 1, 1, 1, 1, 1, 1, 1], atol=1e-6)
    assert b["pad_mask"][order][2].sum(axis=1).tolist() == [2, 1]
    np.testing.assert_array_equal(grip[0, 0, :4], [-1, 1, 1, -1])  # stroke <= 50 mm is closed = +1
