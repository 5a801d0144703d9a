"""The PointNet encoder of the point-cloud token.

Reference (``wbvima_spec.md`` b.3): per point concat[xyz, rgb] → Linear → GELU(erf) → … → Linear (no
output activation), then max over the points, pads included (spec pitfall 5). Params (created by
``networks.init``: orthogonal, gain 1, zero biases): {"linear_0": {"kernel": (in, out), "bias": (out,)}, …}.
Its input, the cropped, downsampled and normalised cloud, comes from ``pointcloud_ops.preprocess_pointcloud``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from brs_jax.layers import dense, gelu


def _linear(p: dict, x: jax.Array, dtype: jnp.dtype) -> jax.Array:
    """A PointNet layer with ``dtype`` matmul inputs and float32 accumulation and output."""
    if dtype == jnp.float32:
        return dense(p, x)
    y = jnp.matmul(x.astype(dtype), p["kernel"].astype(dtype), preferred_element_type=jnp.float32)
    return y + p["bias"]


def _hidden(params: dict, x: jax.Array, dtype: jnp.dtype) -> jax.Array:
    """Every layer but the last, each followed by GELU."""
    for i in range(len(params) - 1):
        x = gelu(_linear(params[f"linear_{i}"], x, dtype))
    return x


def _per_point(params: dict, points: jax.Array, dtype: jnp.dtype) -> jax.Array:
    return _linear(params[f"linear_{len(params) - 1}"], _hidden(params, points, dtype), dtype)


def _first_argmax(h: jax.Array) -> jax.Array:
    """Lowest point index attaining the max of each channel: (..., N, D) → (..., D) int32.

    max-then-min-index instead of ``argmax``, which lowers to a slow variadic reduce on XLA:CPU.
    """
    n = h.shape[-2]
    best = jnp.max(h, axis=-2, keepdims=True)
    iota = jax.lax.broadcasted_iota(jnp.int32, h.shape, h.ndim - 2)
    return jnp.minimum(jnp.min(jnp.where(h == best, iota, n), axis=-2), n - 1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _maxpool_sparse(dtype: jnp.dtype, params: dict, points: jax.Array) -> jax.Array:
    return jnp.max(_per_point(params, points, dtype), axis=-2)


def _maxpool_sparse_fwd(dtype: jnp.dtype, params: dict, points: jax.Array) -> tuple[jax.Array, tuple]:
    h = _per_point(params, points, dtype)
    return jnp.max(h, axis=-2), (params, points, _first_argmax(h))


def _maxpool_sparse_bwd(dtype: jnp.dtype, res: tuple, g: jax.Array) -> tuple[dict, jax.Array]:
    # Only the argmax point of each output channel receives gradient, so re-run the MLP on those ≤ D
    # points and back-propagate the diagonal. Ties (identical pad points) get the whole cotangent on one
    # point instead of a split; their activations are identical, so the parameter gradient is the same.
    params, points, idx = res
    gather_idx = jnp.broadcast_to(idx[..., None], (*idx.shape, points.shape[-1]))

    def diagonal(p: dict, pts: jax.Array) -> jax.Array:
        h = _hidden(p, jnp.take_along_axis(pts, gather_idx, axis=-2), dtype)  # row d: argmax point of d
        last = p[f"linear_{len(p) - 1}"]
        w = last["kernel"].astype(dtype)
        return (
            jnp.einsum("...dk,kd->...d", h.astype(dtype), w, preferred_element_type=jnp.float32)
            + last["bias"]
        )

    _, vjp = jax.vjp(diagonal, params, points)
    return vjp(g)


_maxpool_sparse.defvjp(_maxpool_sparse_fwd, _maxpool_sparse_bwd)


def pointnet_apply(
    params: dict, points: jax.Array, *, sparse_backward: bool = True, dtype: jnp.dtype = jnp.float32
) -> jax.Array:
    """PointNet feature of each cloud: (..., N, C) → (..., out_dim), max-pooled over all N rows.

    ``sparse_backward=True`` uses the custom VJP above (same parameter gradients, a fraction of the
    backward FLOPs); ``False`` is plain autodiff. The forward pass is identical. ``dtype`` is the matmul
    input type (float32 = the reference; bfloat16 halves the matmul time on CPUs with AVX512-BF16 and
    changes features by ~1e-2 relative).
    """
    points = points.astype(jnp.float32)
    dtype = jnp.dtype(dtype)
    if sparse_backward:
        return _maxpool_sparse(dtype, params, points)
    return jnp.max(_per_point(params, points, dtype), axis=-2)
