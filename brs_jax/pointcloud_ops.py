"""Point-cloud operations: the preprocessing shared by training data, the simulator, the hardware fusion
node and the inference server, apart from the encoder (``pointnet.py``) so that ``data/``, ``sim/`` and
``hw/`` use them without importing a model.

Preprocessing follows the BRS pipeline (``wbvima_spec.md`` a.2-a.4, ``hardware_spec.md`` e): crop to an
axis-aligned box (inclusive bounds), downsample to N points, normalise xyz by the task's spatial limits to
[-1, 1] and rgb to [0, 1], and zero-pad in *normalised* space (a pad point sits at the box centre, black),
as the reference does. Everything here except the ``_np`` host twins is jittable and works on any leading
batch shape.

Pads: the reference's zero pads take part in the PointNet's max-pool (``wbvima_spec.md`` pitfall 5). On the
robot a fused cloud is rarely short of N points; in the simulator a box seen from afar has ~25 of them and
pads fill ~90 % of the slots, so most max-pooled channels are a pad's constant. ``pads="repeat"``
(:func:`repeat_real_points`) fills each pad slot with one of the frame's real points instead, so the max-pool
sees exactly the real points (``docs/visuomotor.md`` "Pads").
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

PadMode = Literal["zero", "repeat"]
PAD_MODES: tuple[str, ...] = ("zero", "repeat")


def crop_mask(xyz: jax.Array, xyz_min: jax.Array, xyz_max: jax.Array) -> jax.Array:
    """True for points inside the box [xyz_min, xyz_max] (inclusive, as the Jetson fusion node)."""
    lo = jnp.asarray(xyz_min, jnp.float32)
    hi = jnp.asarray(xyz_max, jnp.float32)
    return jnp.all((xyz >= lo) & (xyz <= hi), axis=-1)


def normalize_xyz(xyz: jax.Array, xyz_min: jax.Array, xyz_max: jax.Array) -> jax.Array:
    lo = jnp.asarray(xyz_min, jnp.float32)
    hi = jnp.asarray(xyz_max, jnp.float32)
    return 2.0 * (xyz.astype(jnp.float32) - lo) / (hi - lo) - 1.0


def normalize_rgb(rgb: jax.Array) -> jax.Array:
    return rgb.astype(jnp.float32) / 255.0


def farthest_point_sample(
    xyz: jax.Array, num_samples: int, mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Farthest-point sampling over the last-but-one axis.

    Args:
      xyz: (..., M, 3) points.
      num_samples: how many to pick.
      mask: (..., M) bool, False points are never picked.
    Returns:
      ``(idx, valid)``: (..., num_samples) int32 indices into M, and a bool that is False for the slots
      beyond the number of valid points (those repeat an already chosen index).

    Starts from the first valid point. Instead of ``argmax`` (slow on XLA:CPU, it lowers to a variadic
    reduce) each iteration takes the max, then the lowest index that attains it: two plain reductions.
    """
    batch = xyz.shape[:-2]
    m = xyz.shape[-2]
    axis = len(batch)
    if mask is None:
        mask = jnp.ones((*batch, m), bool)
    coords = [xyz[..., c].astype(jnp.float32) for c in range(3)]  # SoA: three (..., M) planes
    iota = jax.lax.broadcasted_iota(jnp.int32, (*batch, m), axis)
    big = jnp.int32(m)

    def first_where(cond: jax.Array) -> jax.Array:
        return jnp.minimum(jnp.min(jnp.where(cond, iota, big), axis=-1), m - 1)

    def gather(plane: jax.Array, i: jax.Array) -> jax.Array:
        return jnp.take_along_axis(plane, i[..., None], axis=-1)  # (..., 1)

    start = first_where(mask)
    dist0 = jnp.where(mask, jnp.inf, -jnp.inf)
    idx0 = jnp.zeros((*batch, num_samples), jnp.int32).at[..., 0].set(start)

    def body(i: jax.Array, carry: tuple[jax.Array, jax.Array, jax.Array]) -> tuple:
        dist, idx, last = carry
        d = sum((c - gather(c, last)) ** 2 for c in coords)
        dist = jnp.minimum(dist, d)  # invalid points stay at -inf
        best = jnp.max(dist, axis=-1, keepdims=True)
        nxt = first_where(dist == best)
        idx = jax.lax.dynamic_update_index_in_dim(idx, nxt[..., None], i, axis)
        return dist, idx, nxt

    _, idx, _ = jax.lax.fori_loop(1, num_samples, body, (dist0, idx0, start))
    num_valid = jnp.sum(mask, axis=-1, keepdims=True)
    valid = jax.lax.broadcasted_iota(jnp.int32, (*batch, num_samples), axis) < num_valid
    return idx, valid


def random_sample(key: jax.Array, mask: jax.Array, num_samples: int) -> tuple[jax.Array, jax.Array]:
    """A uniformly random subset of the valid points (the reference's non-FPS branch), valid ones first."""
    scores = jax.random.uniform(key, mask.shape)
    scores = jnp.where(mask, scores, 2.0)  # invalid points sort last
    _, idx = jax.lax.top_k(-scores, num_samples)
    num_valid = jnp.sum(mask, axis=-1, keepdims=True)
    valid = jax.lax.broadcasted_iota(jnp.int32, idx.shape, idx.ndim - 1) < num_valid
    return idx.astype(jnp.int32), valid


def repeat_index_np(counts: np.ndarray, num_points: int) -> np.ndarray:
    """(..., num_points) slot → source index for clouds whose ``counts`` real points come first: slot ``i``
    takes real point ``i mod count`` (slot 0, a zero pad, where a frame has no real point)."""
    return np.arange(num_points) % np.maximum(np.asarray(counts), 1)[..., None]


def repeat_real_points(
    xyz_n: jax.Array, rgb_n: jax.Array, valid: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pad slots → copies of the frame's real points (slot ``i`` of the real-first order takes real point
    ``i mod count``), so a max over the slots is a max over the real points. A frame without real points
    stays all zero pads. Returns the filled xyz_n, rgb_n and ``valid`` unchanged."""
    order = jnp.argsort(~valid, axis=-1, stable=True)  # real points first, in their order
    count = jnp.sum(valid, axis=-1, keepdims=True)
    slots = jax.lax.broadcasted_iota(jnp.int32, valid.shape, valid.ndim - 1)
    src = jnp.take_along_axis(order, slots % jnp.maximum(count, 1), axis=-1)  # no real point: slot 0, a pad
    xyz_f = jnp.take_along_axis(xyz_n, src[..., None], axis=-2)
    rgb_f = jnp.take_along_axis(rgb_n, src[..., None], axis=-2)
    return xyz_f, rgb_f, valid


def preprocess_pointcloud(
    xyz: jax.Array,
    rgb: jax.Array,
    mask: jax.Array | None,
    *,
    xyz_min: jax.Array,
    xyz_max: jax.Array,
    num_points: int,
    method: Literal["fps", "random"] = "fps",
    key: jax.Array | None = None,
    crop: bool = True,
    pads: PadMode = "zero",
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Raw cloud → the model's input: crop, downsample to ``num_points``, normalise, pad (``pads``: zeros as
    the reference, or repeated real points, :func:`repeat_real_points`).

    Args:
      xyz: (..., M, 3) metres in the base(-COM) frame; rgb: (..., M, 3) uint8 (or float in [0, 255]);
      mask: (..., M) bool of real points or None.
    Returns:
      xyz_n (..., N, 3) in [-1, 1] for cropped points, rgb_n (..., N, 3) in [0, 1], valid (..., N) bool.
      Slots beyond the number of kept points are 0 in both (the reference's padding) or, with
      ``pads="repeat"``, copies of real points; ``valid`` marks the real slots either way.
    """
    if pads not in PAD_MODES:
        raise ValueError(f"unknown pad mode {pads!r}; use one of {PAD_MODES}")
    m = xyz.shape[-2]
    if mask is None:
        mask = jnp.ones(xyz.shape[:-1], bool)
    if m < num_points:  # pad the input so every method can return exactly num_points slots
        pad = [(0, 0)] * (xyz.ndim - 2) + [(0, num_points - m), (0, 0)]
        xyz, rgb = jnp.pad(xyz, pad), jnp.pad(rgb, pad)
        mask = jnp.pad(mask, pad[:-1])
    keep = mask & crop_mask(xyz, xyz_min, xyz_max) if crop else mask
    if xyz.shape[-2] == num_points:
        # Already at most N points (e.g. the Jetson node's output): nothing to downsample. Point order does
        # not matter to the max-pooled PointNet, so dropped points simply become pads in place.
        v = keep[..., None]
        xyz_n = jnp.where(v, normalize_xyz(xyz, xyz_min, xyz_max), 0.0)
        out = xyz_n, jnp.where(v, normalize_rgb(rgb), 0.0), keep
        return repeat_real_points(*out) if pads == "repeat" else out
    if method == "fps":
        idx, valid = farthest_point_sample(xyz, num_points, keep)
    elif method == "random":
        if key is None:
            raise ValueError("preprocess_pointcloud(method='random') needs a PRNG key")
        idx, valid = random_sample(key, keep, num_points)
    else:
        raise ValueError(f"unknown downsampling method {method!r}; use 'fps' or 'random'")
    sel_xyz = jnp.take_along_axis(xyz, idx[..., None], axis=-2)
    sel_rgb = jnp.take_along_axis(rgb, idx[..., None], axis=-2)
    v = valid[..., None]
    xyz_n = jnp.where(v, normalize_xyz(sel_xyz, xyz_min, xyz_max), 0.0)
    rgb_n = jnp.where(v, normalize_rgb(sel_rgb), 0.0)
    return repeat_real_points(xyz_n, rgb_n, valid) if pads == "repeat" else (xyz_n, rgb_n, valid)


def normalize_pointcloud_np(
    xyz: np.ndarray, rgb: np.ndarray, mask: np.ndarray, xyz_min: np.ndarray, xyz_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Host-side normalisation of an already cropped/downsampled cloud (training files): padded rows → 0."""
    lo = np.asarray(xyz_min, np.float32)
    hi = np.asarray(xyz_max, np.float32)
    m = np.asarray(mask, bool)[..., None]
    xyz_n = np.where(m, 2.0 * (np.asarray(xyz, np.float32) - lo) / (hi - lo) - 1.0, 0.0).astype(np.float32)
    rgb_n = np.where(m, np.asarray(rgb, np.float32) / 255.0, 0.0).astype(np.float32)
    return xyz_n, rgb_n
