"""The small layers shared by the WB-VIMA networks (``networks.py``, ``pointnet.py``) and the image
baselines (``models/``): the parameter-spec init, dense / conv / norm / dropout layers and activations, the
plain MLPs, and the host-side generator of test inputs.

Pure functions over nested-dict params, as in ``networks.py``. The model modules build on this one; it
imports nothing of the package, so ``pointnet`` and ``networks`` share these without importing each other
both ways.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

Params = dict[str, Any]


# --- parameter init: a tree of specs, materialised with one draw per distribution ----------------------
# Hundreds of separate PRNG draws make XLA compile init for ~30 s on this CPU; one uniform and one normal
# draw, sliced, compile in about a second. The spec tree also gives every shape without computing anything.


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """How to initialise one leaf: ``uniform`` U(±scale), ``normal`` N(0, scale²), ``orthogonal`` (gain
    scale, over the last axis as output), ``zeros`` or ``ones``."""

    kind: Literal["uniform", "normal", "orthogonal", "zeros", "ones"]
    shape: tuple[int, ...]
    scale: float = 1.0


def _is_spec(x: Any) -> bool:
    return isinstance(x, ParamSpec)


def materialize(specs: Any, key: jax.Array) -> Params:
    """Draw every leaf of a spec tree; deterministic in ``key``."""
    leaves, treedef = jax.tree.flatten(specs, is_leaf=_is_spec)
    k_uniform, k_normal, k_orth = jax.random.split(key, 3)
    pools = {}
    for kind, k in (("uniform", k_uniform), ("normal", k_normal)):
        total = sum(math.prod(leaf.shape) for leaf in leaves if leaf.kind == kind)
        if kind == "uniform":
            pools[kind] = jax.random.uniform(k, (total,), jnp.float32, -1.0, 1.0)
        else:
            pools[kind] = jax.random.normal(k, (total,), jnp.float32)
    offsets = {"uniform": 0, "normal": 0}
    out = []
    for i, leaf in enumerate(leaves):
        if leaf.kind in pools:
            n = math.prod(leaf.shape)
            start = offsets[leaf.kind]
            offsets[leaf.kind] += n
            out.append(leaf.scale * pools[leaf.kind][start : start + n].reshape(leaf.shape))
        elif leaf.kind == "orthogonal":
            init_fn = jax.nn.initializers.orthogonal(scale=leaf.scale)
            out.append(init_fn(jax.random.fold_in(k_orth, i), leaf.shape, jnp.float32))
        else:
            out.append((jnp.zeros if leaf.kind == "zeros" else jnp.ones)(leaf.shape, jnp.float32))
    return jax.tree.unflatten(treedef, out)


def param_shapes(specs: Any) -> Any:
    """The spec tree with each leaf replaced by its shape."""
    return jax.tree.map(lambda s: s.shape, specs, is_leaf=_is_spec)


def torch_dense_specs(fan_in: int, fan_out: int) -> dict[str, ParamSpec]:
    """PyTorch's default Linear init (kaiming-uniform with a = √5): weight and bias U(±1/√fan_in)."""
    bound = 1.0 / math.sqrt(fan_in)
    return {
        "kernel": ParamSpec("uniform", (fan_in, fan_out), bound),
        "bias": ParamSpec("uniform", (fan_out,), bound),
    }


def conv_specs(kernel_size: int, c_in: int, c_out: int, fan_in: int | None = None) -> dict[str, ParamSpec]:
    """Conv1d params, kernel (k, in, out), torch default init with fan_in = in·k (ConvTranspose1d: out·k)."""
    bound = 1.0 / math.sqrt(c_in * kernel_size if fan_in is None else fan_in)
    return {
        "kernel": ParamSpec("uniform", (kernel_size, c_in, c_out), bound),
        "bias": ParamSpec("uniform", (c_out,), bound),
    }


def norm_specs(width: int) -> dict[str, ParamSpec]:
    return {"scale": ParamSpec("ones", (width,)), "bias": ParamSpec("zeros", (width,))}


def mlp_specs(widths: tuple[int, ...] | list[int], gain: float) -> dict[str, Any]:
    """Linears between consecutive ``widths``: orthogonal weights with ``gain``, zero biases (spec b.3/b.4:
    gain 1 for the PointNet, √2 for the ReLU MLPs)."""
    return {
        f"linear_{i}": {
            "kernel": ParamSpec("orthogonal", (widths[i], widths[i + 1]), gain),
            "bias": ParamSpec("zeros", (widths[i + 1],)),
        }
        for i in range(len(widths) - 1)
    }


def mlp_init(key: jax.Array, widths: tuple[int, ...] | list[int], gain: float = math.sqrt(2.0)) -> Params:
    return materialize(mlp_specs(widths, gain), key)


# --- small layers --------------------------------------------------------------------------------------


def dense(p: dict, x: jax.Array) -> jax.Array:
    """``x @ kernel + bias``; the kernel is (in, out), i.e. a torch ``nn.Linear`` weight transposed."""
    y = x @ p["kernel"]
    return y + p["bias"] if "bias" in p else y


def gelu(x: jax.Array) -> jax.Array:
    """Exact-erf GELU in torch's formula, 0.5·x·(1 + erf(x/√2)) (``jax.nn.gelu`` defaults to tanh, and its
    exact branch uses a slower erfc form: 0.67 vs 0.2 ms for a 4096×256 block on XLA:CPU)."""
    return 0.5 * x * (1.0 + jax.lax.erf(x * 0.7071067811865476))


def mish(x: jax.Array) -> jax.Array:
    """Mish x·tanh(softplus(x)) with one exp: tanh(log(1 + n)) = n(n + 2) / (n(n + 2) + 2), n = eˣ.

    As accurate as the textbook form (max relative error 2.8e-7 vs 3.5e-7 in float32, checked against
    float64) and 3× cheaper to compile and run on XLA:CPU; above 20 it is x, as torch's softplus threshold.
    """
    n = jnp.exp(jnp.minimum(x, 20.0))
    t = n * (n + 2.0)
    return jnp.where(x > 20.0, x, x * t / (t + 2.0))


def _conv(p: Params, xp: jax.Array, l_out: int, stride: int, reverse_taps: bool = False) -> jax.Array:
    """Conv of an already padded (N, L_p, C_in) input: tap i of output l reads row l·stride + i (row
    l + k − 1 − i with ``reverse_taps``), kernel (k, in, out).

    im2col from k strided static slices, then one matmul. Measured on the 2-core CPU (2026-12-13,
    interleaved A/B): at batch 1 a length-4 128→128 conv takes 9.9 µs this way against 12.4 µs with a 0/1
    "taps" product (an extra tiny dot and a transpose per conv); the batch-1 sampler −2 ms; the batch-32
    training gradient 263 vs 287 ms (compile +1.4 s).
    """
    k, c_in, c_out = p["kernel"].shape
    if k == 1 and stride == 1 and xp.shape[1] == l_out:  # pointwise conv: no im2col needed
        return xp @ p["kernel"][0] + p["bias"]
    end = (l_out - 1) * stride + 1
    starts = [k - 1 - i if reverse_taps else i for i in range(k)]
    # stack + reshape, not a channel concat: XLA fuses it into one loop instead of a kernel per slice.
    cols = jnp.stack([xp[:, s : s + end : stride] for s in starts], axis=2)
    return cols.reshape(xp.shape[0], l_out, k * c_in) @ p["kernel"].reshape(k * c_in, c_out) + p["bias"]


def conv1d(p: Params, x: jax.Array, stride: int = 1, padding: tuple[int, int] | None = None) -> jax.Array:
    """torch Conv1d on x (N, L, C_in) → (N, L', C_out); kernel (k, in, out). Default padding "same":
    (k−1)//2 left, k//2 right — torch's k//2 on both sides for the reference's odd kernels (even kernels are
    the cleaner extension; torch's padding would lengthen the sequence)."""
    k = p["kernel"].shape[0]
    left, right = ((k - 1) // 2, k // 2) if padding is None else padding
    l_out = (x.shape[1] + left + right - k) // stride + 1
    return _conv(p, jnp.pad(x, ((0, 0), (left, right), (0, 0))), l_out, stride)


def conv_transpose1d(p: Params, x: jax.Array, stride: int = 2, padding: int = 1) -> jax.Array:
    """torch ConvTranspose1d(k, stride, padding): output length (L − 1)·stride − 2p + k (2L here).
    The kernel is stored (k, in, out), i.e. the torch weight (in, out, k) with k moved first.

    out[l] = Σ_i x_d[l + p − i]·W_i over the input dilated by ``stride`` (zeros between rows); padded by
    k − 1 − p on both sides, tap i reads row l + k − 1 − i, so no kernel flip is materialised.
    """
    k = p["kernel"].shape[0]
    edge = k - 1 - padding  # negative padding crops, as torch does for padding > k − 1
    dilated = jax.lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (edge, edge, stride - 1), (0, 0, 0)))
    return _conv(p, dilated, (x.shape[1] - 1) * stride - 2 * padding + k, 1, reverse_taps=True)


def group_norm(p: Params, x: jax.Array, groups: int, eps: float = 1e-5) -> jax.Array:
    """torch GroupNorm on (N, L, C): contiguous channel groups, biased variance, affine."""
    n, length, c = x.shape
    g = x.reshape(n, length, groups, c // groups)
    mean = jnp.mean(g, axis=(1, 3), keepdims=True)
    var = jnp.mean(jnp.square(g - mean), axis=(1, 3), keepdims=True)
    g = (g - mean) * jax.lax.rsqrt(var + eps)
    return g.reshape(n, length, c) * p["scale"] + p["bias"]


def layer_norm(p: Params, x: jax.Array, eps: float = 1e-5) -> jax.Array:
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def dropout_keeps(
    key: jax.Array | None, shapes: list[tuple[int, ...]], rate: float
) -> list[jax.Array | None]:
    """Keep masks for several dropout sites from ONE uniform draw (each separate PRNG draw costs ~0.5 s
    of XLA:CPU compile time); ``None`` everywhere when ``key`` is None (eval) or the rate is 0."""
    if key is None or rate == 0.0:
        return [None] * len(shapes)
    sizes = [math.prod(s) for s in shapes]
    u = jax.random.uniform(key, (sum(sizes),))
    offsets = np.cumsum([0, *sizes])
    return [u[offsets[i] : offsets[i + 1]].reshape(s) >= rate for i, s in enumerate(shapes)]


def dropout(x: jax.Array, keep: jax.Array | None, rate: float) -> jax.Array:
    return x if keep is None else jnp.where(keep, x / (1.0 - rate), 0.0)


# --- ReLU MLPs (proprioception, goal, fusion) ----------------------------------------------------------


def mlp_apply(params: Params, x: jax.Array, *, output_activation: bool) -> jax.Array:
    n = len(params)
    for i in range(n):
        x = dense(params[f"linear_{i}"], x)
        if i < n - 1 or output_activation:
            x = jax.nn.relu(x)
    return x


# --- test inputs ---------------------------------------------------------------------------------------


def host_rng(key: jax.Array | None) -> np.random.Generator:
    """A numpy generator seeded from a JAX key: test inputs without compiling a PRNG program per shape."""
    if key is None:
        return np.random.default_rng(0)
    if jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.random.default_rng(np.asarray(key, np.uint32).ravel().tolist())
