"""Point-cloud preprocessing shared by data, simulator and server: crop, FPS, normalisation, padding."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import networks
from brs_jax.pointcloud_ops import (
    farthest_point_sample,
    normalize_pointcloud_np,
    preprocess_pointcloud,
    repeat_index_np,
    repeat_real_points,
)
from brs_jax.pointnet import pointnet_apply


def _fps_reference(x, n):
    idx, d = [0], np.full(len(x), np.inf)
    for _ in range(1, n):
        d = np.minimum(d, ((x - x[idx[-1]]) ** 2).sum(-1))
        idx.append(int(np.argmax(d)))  # numpy argmax = lowest index among ties
    return np.array(idx)


def test_fps_matches_textbook_loop_batched_and_masked(rng):
    x = rng.normal(size=(3, 600, 3)).astype(np.float32)
    mask = rng.random((3, 600)) > 0.3
    idx, valid = jax.jit(farthest_point_sample, static_argnums=1)(jnp.asarray(x), 64, jnp.asarray(mask))
    assert idx.shape == (3, 64) and bool(valid.all())
    for b in range(3):
        sub = np.where(mask[b])[0]
        np.testing.assert_array_equal(np.asarray(idx[b]), sub[_fps_reference(x[b][sub], 64)])


def test_fps_with_fewer_valid_points_than_requested(rng):
    x = rng.normal(size=(50, 3)).astype(np.float32)
    mask = np.zeros(50, bool)
    mask[[3, 7, 11]] = True
    idx, valid = farthest_point_sample(jnp.asarray(x), 8, jnp.asarray(mask))
    assert np.asarray(valid).tolist() == [True] * 3 + [False] * 5
    assert set(np.asarray(idx)[:3].tolist()) == {3, 7, 11}
    assert set(np.asarray(idx).tolist()) <= {3, 7, 11}


def test_preprocess_crops_normalises_and_zero_pads(rng):
    lo, hi = np.array([0.0, -1.0, -0.5], np.float32), np.array([2.0, 1.0, 1.5], np.float32)
    xyz = rng.uniform(-1, 3, (1000, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (1000, 3), dtype=np.uint8)
    inside = np.all((xyz >= lo) & (xyz <= hi), -1)
    xyz_n, rgb_n, valid = preprocess_pointcloud(
        jnp.asarray(xyz), jnp.asarray(rgb), None, xyz_min=lo, xyz_max=hi, num_points=256
    )
    assert xyz_n.shape == (256, 3) and rgb_n.shape == (256, 3)
    assert int(valid.sum()) == min(256, int(inside.sum()))
    v = np.asarray(valid)
    assert np.all(np.abs(np.asarray(xyz_n)[v]) <= 1.0 + 1e-6)
    assert np.all((np.asarray(rgb_n)[v] >= 0) & (np.asarray(rgb_n)[v] <= 1))
    # Few points: everything inside the box is kept and the rest is zero padding.
    few = preprocess_pointcloud(
        jnp.asarray(xyz[:100]), jnp.asarray(rgb[:100]), None, xyz_min=lo, xyz_max=hi, num_points=256
    )
    assert int(few[2].sum()) == int(inside[:100].sum())
    assert np.all(np.asarray(few[0])[~np.asarray(few[2])] == 0) and np.all(
        np.asarray(few[1])[~np.asarray(few[2])] == 0
    )
    # Exact values of the kept points equal the host-side normalisation used for training files.
    ref_xyz, _ = normalize_pointcloud_np(xyz[:100], rgb[:100], inside[:100], lo, hi)
    got = {tuple(np.round(p, 5)) for p in np.asarray(few[0])[np.asarray(few[2])]}
    assert got == {tuple(np.round(p, 5)) for p in ref_xyz[inside[:100]]}


def test_random_method_is_key_deterministic(rng):
    lo, hi = np.zeros(3, np.float32), np.ones(3, np.float32)
    xyz = jnp.asarray(rng.uniform(0, 1, (500, 3)).astype(np.float32))
    rgb = jnp.zeros((500, 3), jnp.uint8)
    kw = dict(xyz_min=lo, xyz_max=hi, num_points=64, method="random")
    a = preprocess_pointcloud(xyz, rgb, None, key=jax.random.key(0), **kw)[0]
    b = preprocess_pointcloud(xyz, rgb, None, key=jax.random.key(0), **kw)[0]
    c = preprocess_pointcloud(xyz, rgb, None, key=jax.random.key(1), **kw)[0]
    assert np.array_equal(np.asarray(a), np.asarray(b)) and not np.array_equal(np.asarray(a), np.asarray(c))


def test_repeated_pads_make_the_max_pool_see_only_the_real_points(rng):
    """pads="repeat": the same real points and valid mask as the zero pads, every pad slot a copy of a real
    point, so the PointNet's max-pooled feature equals its feature of the real points alone."""
    lo, hi = np.zeros(3, np.float32), np.ones(3, np.float32)
    # A far, compact object (as a box seen from afar) and points outside the crop box.
    xyz = np.concatenate([rng.uniform(0.85, 1.0, (30, 3)), rng.uniform(1.1, 1.5, (10, 3))]).astype(np.float32)
    rgb = rng.integers(0, 256, (40, 3), dtype=np.uint8)
    kw = dict(xyz_min=lo, xyz_max=hi, num_points=64)
    zero = preprocess_pointcloud(jnp.asarray(xyz), jnp.asarray(rgb), None, **kw)
    rep = preprocess_pointcloud(jnp.asarray(xyz), jnp.asarray(rgb), None, pads="repeat", **kw)
    v = np.asarray(zero[2])
    count = int(v.sum())
    assert 0 < count < 64 and np.array_equal(np.asarray(rep[2]), v)
    real = np.concatenate([np.asarray(zero[0])[v], np.asarray(zero[1])[v]], -1)
    slots = np.concatenate([np.asarray(rep[0]), np.asarray(rep[1])], -1)
    np.testing.assert_array_equal(slots[:count], real)  # real points first, in their order, then cycled
    np.testing.assert_array_equal(slots[count : 2 * count], real[: min(count, 64 - count)])
    params = networks.init(networks.ModelConfig(pointnet_hidden_dim=16, embed_dim=8, n_head=2, unet_down_dims=(8,)),
                           jax.random.key(0))["pointnet"]  # fmt: skip
    np.testing.assert_allclose(
        np.asarray(pointnet_apply(params, jnp.asarray(slots))), np.asarray(pointnet_apply(params, jnp.asarray(real))),
        rtol=1e-6, atol=1e-6,
    )  # fmt: skip
    # With zero pads the pads win channels of the max-pool, and the feature differs.
    zero_slots = np.concatenate([np.asarray(zero[0]), np.asarray(zero[1])], -1)
    assert not np.allclose(
        pointnet_apply(params, jnp.asarray(zero_slots)), pointnet_apply(params, jnp.asarray(real))
    )
    # A frame without real points stays zero pads (the vision check's zeroed cloud); bad modes are refused.
    empty = preprocess_pointcloud(
        jnp.asarray(xyz), jnp.asarray(rgb), jnp.zeros(40, bool), pads="repeat", **kw
    )
    assert (
        not np.asarray(empty[0]).any() and not np.asarray(empty[1]).any() and not np.asarray(empty[2]).any()
    )
    with pytest.raises(ValueError, match="unknown pad mode 'edge'"):
        preprocess_pointcloud(jnp.asarray(xyz), jnp.asarray(rgb), None, pads="edge", **kw)  # type: ignore[arg-type]


def test_repeat_index_of_real_first_clouds_matches_the_jax_fill(rng):
    """The loader's host index (real points first, as in the cache) and repeat_real_points agree."""
    counts = np.array([0, 1, 5, 12, 12])
    valid = np.arange(12)[None] < counts[:, None]
    x = np.where(valid[..., None], rng.normal(size=(5, 12, 3)), 0.0).astype(np.float32)
    idx = repeat_index_np(counts, 12)
    want = np.take_along_axis(x, idx[..., None], axis=1)
    got, _, _ = repeat_real_points(jnp.asarray(x), jnp.asarray(x), jnp.asarray(valid))
    np.testing.assert_array_equal(np.asarray(got), want)
    assert idx[1].tolist() == [0] * 12 and idx[2].tolist() == [0, 1, 2, 3, 4] * 2 + [0, 1]
