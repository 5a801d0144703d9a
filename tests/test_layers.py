"""The shared layers against their textbook definitions (float64 numpy)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import layers


@pytest.mark.parametrize("batch", [1, 16])
@pytest.mark.parametrize(
    ("k", "stride", "padding"), [(5, 1, None), (3, 2, (1, 1)), (4, 1, None), (1, 1, None)]
)
def test_conv1d_equals_a_direct_convolution(batch, k, stride, padding):
    rng = np.random.default_rng(k * 10 + stride)
    x = rng.normal(size=(batch, 8, 6)).astype(np.float32)
    p = {
        "kernel": rng.normal(size=(k, 6, 5)).astype(np.float32),
        "bias": rng.normal(size=5).astype(np.float32),
    }
    left, right = ((k - 1) // 2, k // 2) if padding is None else padding
    xp = np.pad(x.astype(np.float64), ((0, 0), (left, right), (0, 0)))
    l_out = (8 + left + right - k) // stride + 1
    want = (
        np.stack(
            [np.einsum("nkc,kco->no", xp[:, l * stride : l * stride + k], p["kernel"]) for l in range(l_out)],
            axis=1,
        )
        + p["bias"]
    )
    got = layers.conv1d(jax.tree.map(jnp.asarray, p), jnp.asarray(x), stride=stride, padding=padding)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("batch", [1, 16])
@pytest.mark.parametrize(("k", "stride", "padding"), [(4, 2, 1), (3, 2, 1), (4, 2, 0), (5, 3, 2)])
def test_conv_transpose1d_equals_the_scatter_definition(batch, k, stride, padding):
    # torch ConvTranspose1d: input row m adds x[m]·W_i to output row m·stride + i − padding (if in range).
    rng = np.random.default_rng(k * 100 + stride * 10 + padding)
    x = rng.normal(size=(batch, 4, 6)).astype(np.float32)
    p = {
        "kernel": rng.normal(size=(k, 6, 5)).astype(np.float32),
        "bias": rng.normal(size=5).astype(np.float32),
    }
    l_out = (4 - 1) * stride - 2 * padding + k
    want = np.broadcast_to(p["bias"].astype(np.float64), (batch, l_out, 5)).copy()
    for m in range(4):
        for i in range(k):
            if 0 <= (row := m * stride + i - padding) < l_out:
                want[:, row] += x[:, m].astype(np.float64) @ p["kernel"][i]
    got = layers.conv_transpose1d(
        jax.tree.map(jnp.asarray, p), jnp.asarray(x), stride=stride, padding=padding
    )
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
