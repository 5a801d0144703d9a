"""TrainLoader: determinism by step, resume, held-out split, sharding, the point-cloud cache, goal tasks."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.data import (
    DataConfig,
    DataError,
    TrainLoader,
    compute_norm_stats,
    keys,
    list_episodes,
    read_episode,
    split_episodes,
    synthetic,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("loader")
    path = d / "train.hdf5"
    synthetic.write_synthetic_training_file(path, seed=7, num_demos=10, num_points=(10, 16))
    return d, path


def _cfg(dataset, **kw):
    d, path = dataset
    base = dict(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=16, cache_dir=str(d / "cache"),
                progress=False)  # fmt: skip
    base.update(kw)
    return DataConfig(**base)


def _equal(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


def test_batch_is_a_pure_function_of_seed_and_step(dataset):
    a, b = TrainLoader(_cfg(dataset), 8), TrainLoader(_cfg(dataset), 8)
    assert a.steps_per_epoch == b.steps_per_epoch > 1
    steps = [0, 1, a.steps_per_epoch - 1, a.steps_per_epoch, 3 * a.steps_per_epoch + 2]
    for s in reversed(steps):  # order of calls does not matter
        assert _equal(a.batch(s), b.batch(s))
    assert not _equal(a.batch(0), a.batch(a.steps_per_epoch))  # a new order each epoch
    other = TrainLoader(_cfg(dataset, seed=1), 8)
    assert not _equal(a.batch(0)["actions"], other.batch(0)["actions"])
    a.close(), b.close(), other.close()


def test_iterate_prefetches_the_same_batches_and_resumes(dataset):
    with TrainLoader(_cfg(dataset, prefetch=2), 8) as loader:
        got = list(loader.iterate(5, num_steps=4))
        assert [s for s, _ in got] == [5, 6, 7, 8]
        for s, b in got:
            assert _equal(b, loader.batch(s))
        # Leaving an endless iterator early stops its thread.
        it = loader.iterate(100)
        assert next(it)[0] == 100
        it.close()
        assert not loader._threads
    with pytest.raises(RuntimeError, match="close"):
        loader.batch(0)


def test_one_epoch_covers_every_training_window(dataset):
    loader = TrainLoader(_cfg(dataset), 8)
    ids = np.concatenate([loader.window_ids(s) for s in range(loader.steps_per_epoch)])
    assert set(ids.tolist()) == set(range(loader.num_windows))
    # Only the wrapped tail of the last batch repeats windows.
    assert len(ids) - loader.num_windows == loader.steps_per_epoch * 8 - loader.num_windows < 8
    loader.close()


def test_split_is_by_episode_held_out_and_deterministic(dataset):
    train, val = TrainLoader(_cfg(dataset), 4), TrainLoader(_cfg(dataset), 4, split="val")
    assert len(val.val_episodes) == 1 and len(train.train_episodes) == 9  # the reference's 90/10
    assert set(train.train_episodes) | set(train.val_episodes) == set(range(10))
    assert not set(train.train_episodes) & set(train.val_episodes)
    assert set(np.unique(train.window_episode)) == set(train.train_episodes)
    assert set(np.unique(val.window_episode)) == set(val.val_episodes)
    np.testing.assert_array_equal(train.val_episodes, TrainLoader(_cfg(dataset), 4).val_episodes)
    assert _equal(val.batch(0), val.batch(0))
    # Validation windows come in file order every time.
    assert np.all(np.diff(val.window_ids(0)) == 1)


@pytest.mark.parametrize(
    "episodes,fraction,n_val",
    [(10, 0.1, 1), (5, 0.1, 1), (20, 0.1, 2), (1, 0.1, 0), (2, 0.5, 1), (7, 0.0, 0)],
)
def test_split_sizes(episodes, fraction, n_val):
    train, val = split_episodes(episodes, fraction, seed=3)
    assert len(val) == n_val and len(train) == episodes - n_val
    assert sorted([*train, *val]) == list(range(episodes))


def test_single_episode_trains_and_has_no_validation(tmp_path):
    path = tmp_path / "one.hdf5"
    synthetic.write_synthetic_training_file(path, num_demos=1, lengths=[12], num_points=(3, 4))
    cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=4, cache_dir=str(tmp_path / "c"),
                     progress=False)  # fmt: skip
    assert TrainLoader(cfg, 4).num_windows == 11
    with pytest.raises(DataError, match=r"no validation episodes .* a single episode"):
        TrainLoader(cfg, 4, split="val")


def test_hosts_get_disjoint_slices_of_the_global_batch(dataset):
    whole = TrainLoader(_cfg(dataset, num_points=12), 8)  # 12 < max points: the random-subset path too
    parts = [TrainLoader(_cfg(dataset, num_points=12), 8, process_index=i, process_count=2) for i in range(2)]
    for s in (0, 3):
        full = whole.batch(s)
        halves = [p.batch(s) for p in parts]
        assert halves[0]["actions"].shape[0] == 4
        for key in ("actions", "pad_mask"):
            np.testing.assert_array_equal(np.concatenate([h[key] for h in halves]), full[key])
        for key in ("prop", "xyz", "rgb"):
            np.testing.assert_array_equal(np.concatenate([h["obs"][key] for h in halves]), full["obs"][key])
    with pytest.raises(ValueError, match="divisible"):
        TrainLoader(_cfg(dataset), 7, process_count=2)


def test_point_clouds_normalised_zero_padded_and_subsampled(dataset):
    _, path = dataset
    refs = list_episodes(path)
    spec = layout.REFERENCE_TASKS[synthetic.SYNTHETIC_TASK]
    lo, hi = spec.pcd_xyz_min, spec.pcd_xyz_max
    for n in (16, 12):  # 16 >= every frame's count (pad only); 12 < some counts (random subsets)
        loader = TrainLoader(_cfg(dataset, num_points=n, val_fraction=0.0), 6)
        assert loader.pointclouds.width == 16
        b = loader.batch(2)
        assert b["obs"]["xyz"].shape == (6, 2, n, 3) and b["obs"]["xyz"].dtype == np.float16
        for row, k, raw, t in batch_frames(loader, 2, refs):
            m = raw[keys.PCD_MASK][t]
            real_xyz = 2 * (raw[keys.PCD_XYZ][t][m] - lo) / (hi - lo) - 1
            real_rgb = raw[keys.PCD_RGB][t][m] / 255.0
            xyz = b["obs"]["xyz"][row, k].astype(np.float64)
            rgb = b["obs"]["rgb"][row, k].astype(np.float64)
            count = int(m.sum())
            if count <= n:  # real points in recorded order, then zeros (the reference's padding)
                np.testing.assert_allclose(xyz[:count], real_xyz, atol=1e-3)
                np.testing.assert_allclose(rgb[:count], real_rgb, atol=1e-3)
                assert not xyz[count:].any() and not rgb[count:].any()
            else:  # a random n-subset of the real points, without repeats
                d = np.abs(xyz[:, None, :] - real_xyz[None].astype(np.float16).astype(np.float64)).max(-1)
                match = d.argmin(1)
                assert d.min(1).max() < 1e-6 and len(set(match.tolist())) == n
        loader.close()
    # The subsets differ between steps but not between calls.
    loader = TrainLoader(_cfg(dataset, num_points=12, val_fraction=0.0), 6)
    assert _equal(loader.batch(1), loader.batch(1))


def test_repeated_pads_match_the_policys_preprocessing(dataset):
    """pcd_pads="repeat": each short frame's pad slots repeat its real points, slot for slot as
    pointcloud_ops.preprocess_pointcloud(pads="repeat") gives the policy the same recorded frame."""
    import jax.numpy as jnp

    from brs_jax.pointcloud_ops import preprocess_pointcloud

    _, path = dataset
    refs = list_episodes(path)
    spec = layout.REFERENCE_TASKS[synthetic.SYNTHETIC_TASK]
    with TrainLoader(_cfg(dataset, val_fraction=0.0, pcd_pads="repeat"), 6) as loader:
        b = loader.batch(3)
        short = 0
        for row, k, raw, t in batch_frames(loader, 3, refs):
            xyz_n, rgb_n, valid = preprocess_pointcloud(
                    jnp.asarray(raw[keys.PCD_XYZ][t]), jnp.asarray(raw[keys.PCD_RGB][t]),
                    jnp.asarray(raw[keys.PCD_MASK][t]), xyz_min=spec.pcd_xyz_min, xyz_max=spec.pcd_xyz_max,
                    num_points=16, pads="repeat",
                )  # fmt: skip
            short += int(not np.asarray(valid).all())
            np.testing.assert_allclose(b["obs"]["xyz"][row, k].astype(np.float64), xyz_n, atol=1e-3)
            np.testing.assert_allclose(b["obs"]["rgb"][row, k].astype(np.float64), rgb_n, atol=1e-3)
        assert short > 0  # the case under test occurred
    with pytest.raises(ValueError, match=r"DataConfig.pcd_pads='edge'"):
        TrainLoader(_cfg(dataset, pcd_pads="edge"), 6)


def batch_frames(loader, step, refs):
    """(row, obs step k, the raw episode, its step t) of every observation frame of batch ``step``."""
    obs_steps, _, _ = loader_steps(loader, step)
    for row in range(obs_steps.shape[0]):
        for k in range(obs_steps.shape[1]):
            g = int(obs_steps[row, k])
            e = int(np.searchsorted(loader.episode_offsets, g, side="right") - 1)
            yield row, k, read_episode(refs[e]), g - loader.episode_offsets[e]


def loader_steps(loader, step):
    from brs_jax.data.windows import window_steps

    w = loader.window_ids(step)
    return window_steps(
        loader.window_episode[w], loader.window_start[w], loader.episode_offsets, loader.episode_lengths, 2, 8
    )


def test_points_outside_the_task_box_are_cropped_as_at_inference(tmp_path):
    """Recordings keep their clouds as recorded; the cache drops what the policy's crop would drop."""
    import h5py

    from brs_jax import pointcloud_ops

    path = tmp_path / "d.hdf5"
    synthetic.write_synthetic_training_file(path, seed=4, num_demos=1, lengths=[12], num_points=(16, 16))
    spec = layout.REFERENCE_TASKS[synthetic.SYNTHETIC_TASK]
    with h5py.File(path, "a") as f:
        (group,) = [g for g in f["data"].values()] if "data" in f else [f[k] for k in f]
        xyz = group[keys.PCD_XYZ][()]
        xyz[:, :5, 0] = spec.pcd_xyz_max[0] + 0.5  # five points per frame beyond the box's far x
        group[keys.PCD_XYZ][...] = xyz
        mask = group[keys.PCD_MASK][()].astype(bool)
    cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=16, cache_dir=str(tmp_path / "c"),
                     val_fraction=0.0, progress=False)  # fmt: skip
    loader = TrainLoader(cfg, 2)
    keep = mask & np.asarray(pointcloud_ops.crop_mask(xyz, spec.pcd_xyz_min, spec.pcd_xyz_max))
    assert keep.sum() < mask.sum()
    np.testing.assert_array_equal(loader.pointclouds.counts, keep.sum(axis=1))
    lo, hi = np.asarray(spec.pcd_xyz_min), np.asarray(spec.pcd_xyz_max)
    for t in range(len(xyz)):
        got = loader.pointclouds.data[0, t].astype(np.float64)
        want = 2 * (xyz[t][keep[t]] - lo) / (hi - lo) - 1
        np.testing.assert_allclose(got[: len(want)], want, atol=2e-3)
        assert not got[len(want) :].any() and np.abs(got).max() <= 1.0 + 1e-3
    loader.close()


def test_cache_is_built_once_and_rebuilt_when_a_file_changes(tmp_path):
    path = tmp_path / "d.hdf5"
    synthetic.write_synthetic_training_file(path, seed=2, num_demos=2, num_points=(3, 6))
    cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=6, cache_dir=str(tmp_path / "c"),
                     val_fraction=0.0, progress=False)  # fmt: skip
    first = TrainLoader(cfg, 4)
    stat = os.stat(first.pointclouds.path)
    second = TrainLoader(cfg, 4)
    assert second.pointclouds.path == first.pointclouds.path
    assert os.stat(second.pointclouds.path).st_mtime_ns == stat.st_mtime_ns  # reused, not rebuilt
    assert _equal(first.batch(0), second.batch(0))
    synthetic.write_synthetic_training_file(path, seed=3, num_demos=2, num_points=(3, 6))
    third = TrainLoader(cfg, 4)
    assert third.pointclouds.path != first.pointclouds.path
    data_files = sorted(f for f in os.listdir(tmp_path / "c") if f.endswith(".json"))
    assert len(data_files) == 2 and not [f for f in os.listdir(tmp_path / "c") if f.endswith(".tmp")]


def test_a_failed_cache_build_leaves_nothing_behind(tmp_path):
    """A bad frame found half-way through the build: a DataError naming the step, and no cache files, final
    or temporary, in the cache directory (each file is written atomically and the completing metadata last)."""
    import h5py

    path = tmp_path / "d.hdf5"
    synthetic.write_synthetic_training_file(path, seed=2, num_demos=2, num_points=(3, 6))
    with h5py.File(path, "a") as f:
        demo = f[sorted(f)[-1]]  # the last episode: the build fails after writing the first one's frames
        xyz, mask = demo[keys.PCD_XYZ], demo[keys.PCD_MASK][()]
        t, i = np.argwhere(mask)[-1]
        row = xyz[t]
        row[i] = np.nan
        xyz[t] = row
    cfg = DataConfig(paths=(str(path),), task=synthetic.SYNTHETIC_TASK, num_points=6, cache_dir=str(tmp_path / "c"),
                     val_fraction=0.0, progress=False)  # fmt: skip
    with pytest.raises(DataError, match=rf"NaN/inf in real points at step {t}"):
        TrainLoader(cfg, 4)
    assert os.listdir(tmp_path / "c") == []


def test_goal_task_without_point_clouds(tmp_path):
    path = tmp_path / "wipe.hdf5"
    synthetic.write_synthetic_training_file(path, seed=4, num_demos=3, goal_dim=3, pointcloud=False)
    cfg = DataConfig(paths=(str(path),), task="wipe_table", cache_dir=str(tmp_path / "c"), progress=False)
    loader = TrainLoader(cfg, 4)
    assert loader.pointclouds is None and loader.task_spec == synthetic.goal_task_spec(3)
    b = loader.batch(0)
    assert set(b["obs"]) == {"prop", "goal"} and b["obs"]["goal"].shape == (4, 2, 3)
    w = loader.window_ids(0)[0]
    e, c = int(loader.window_episode[w]), int(loader.window_start[w])
    raw_goal = read_episode(list_episodes(path)[e])[keys.GOAL]
    np.testing.assert_allclose(
        b["obs"]["goal"][0], loader.norm_stats.normalize_goal(raw_goal[c : c + 2]), atol=0
    )
    assert not os.path.exists(tmp_path / "c") or not os.listdir(tmp_path / "c")


def test_norm_stats_and_float32_point_clouds(dataset):
    loader = TrainLoader(_cfg(dataset, pcd_dtype="float32"), 4)
    spec = layout.REFERENCE_TASKS[synthetic.SYNTHETIC_TASK]
    direct = compute_norm_stats([str(dataset[1])], spec)
    assert loader.norm_stats.observed == direct.observed
    assert not loader.norm_stats.differences(direct)
    assert loader.batch(0)["obs"]["xyz"].dtype == np.float32
    # Checkpoint stats with a goal range do not fit a point-cloud dataset without goals: fine; the reverse fails.
    goal_path = dataset[0] / "goal.hdf5"
    synthetic.write_synthetic_training_file(goal_path, num_demos=2, goal_dim=3, pointcloud=False)
    cfg = DataConfig(paths=(str(goal_path),), cache_dir=str(dataset[0] / "cache"), progress=False)
    with pytest.raises(DataError, match="goal"):
        TrainLoader(cfg, 4, norm_stats=direct)


def test_data_config_embeds_in_experiment_configs():
    from brs_jax import config

    cfg = config.apply_overrides(
        DataConfig(), ["paths=('a.hdf5', 'dir/')", "task=clean_the_toilet", "pcd_dtype=float32", "seed=3"]
    )
    assert cfg.paths == ("a.hdf5", "dir/") and cfg.pcd_dtype == "float32" and cfg.seed == 3
    assert config.from_dict(DataConfig, json.loads(config.to_json(cfg))) == cfg
    hash(cfg)  # a static, hashable config
    with pytest.raises(config.ConfigError):
        config.apply_overrides(cfg, ["pcd_dtype=float64"])


def test_iterate_raises_what_the_prefetch_thread_hit(dataset, monkeypatch):
    loader = TrainLoader(_cfg(dataset), 4)
    real = loader.batch

    def failing(step):
        if step == 3:
            raise RuntimeError("disk gone at step 3")
        return real(step)

    monkeypatch.setattr(loader, "batch", failing)
    got = []
    with pytest.raises(RuntimeError, match="disk gone at step 3"):
        for s, _ in loader.iterate(0):
            got.append(s)
    assert got == [0, 1, 2]


def test_training_batches_binarise_grippers_as_the_reference_dataset(tmp_path):
    """Float64 strokes just above 50 mm (50.0 in float32): the reference's dataset trains them as open actions
    (compared as stored) and closed states (cast to float32 first); so do the loader's batches."""
    import h5py

    path = tmp_path / "grip.hdf5"
    synthetic.write_synthetic_training_file(path, seed=2, num_demos=3, goal_dim=3, pointcloud=False)
    strokes = (50.0 + 1e-6, 50.0, 50.0 + 1e-5)  # one per demo; float32(50 + 1e-6) == 50.0
    with h5py.File(path, "r+") as f:
        for i, s in enumerate(strokes):
            for key in (keys.ACTION["left_gripper"], keys.PROP_SOURCE["qpos/left_gripper"]):
                n = f[f"demo_{i}/{key}"].shape[0]
                del f[f"demo_{i}/{key}"]
                f[f"demo_{i}/{key}"] = np.full(n, s, np.float64)
    cfg = DataConfig(paths=(str(path),), task="wipe_table", cache_dir=str(tmp_path / "c"), val_fraction=0.0,
                     progress=False)  # fmt: skip
    loader = TrainLoader(cfg, 4)
    col = layout.ACTION_SLICES["left_gripper"].start
    seen = set()
    for step in range(loader.steps_per_epoch):
        b, w = loader.batch(step), loader.window_ids(step)
        for row, e in enumerate(loader.window_episode[w]):
            s = strokes[int(e)]
            seen.add(s)
            want_action = 1.0 if s <= 50 else -1.0  # (demo["action/left_gripper"][:] <= 50)
            want_state = 1.0 if np.float32(s) <= 50 else -1.0  # (...gripper_position.astype(float32) <= 50)
            acts = b["actions"][row][b["pad_mask"][row]]
            assert (acts[:, col] == want_action).all(), (s, acts[:, col])
            assert (b["obs"]["prop"][row][:, layout.PROP_SLICES["qpos/left_gripper"]] == want_state).all()
    assert seen == set(strokes)
