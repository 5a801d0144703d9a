"""WB-VIMA's networks as pure functions over a nested-dict params pytree.

The model (``wbvima_spec.md`` b): per observation step a proprioception token (ReLU MLP) and a point-cloud
token (PointNet, ``pointnet.py``); a causal GPT over ``[prop_0, pcd_0, R_0, prop_1, pcd_1, R_1]`` whose
readout tokens R condition the whole-body head: three conditional 1-D UNets (base 3, torso 4, arms 14),
each conditioned on the readout and on the upstream parts' actions. The diffusion math (schedule, loss,
sampler) lives in ``diffusion.py``, the small layers shared with ``models/`` in ``layers.py``; this module
is the networks, their init, and the test inputs.

Why plain functions and not Flax modules: the params tree maps one-to-one onto the reference state_dict
(``convert.py``), the PointNet needs a custom VJP, and the sampler and the inference token cache call
pieces of the model separately (encode one step, FiLM tables for all DDIM steps, UNet bodies in a scan).

Variant switches of the same code (baselines are configs, not copies):
  * ``action_decoding``: ``"autoregressive"`` (three UNets) or ``"flat"`` (one UNet on all 21 dims,
    conditioned on the readout only).
  * ``obs_fusion``: ``"attention"`` (the GPT) or ``"concat_mlp"`` (DP3-style: every step's modality
    features are concatenated over the T_o window and a fusion MLP gives one conditioning vector for the
    newest step; the loss then covers the newest step's action chunk only, see ``diffusion.loss``).
  * ``use_color``: False feeds the PointNet xyz only (DP3).
  * ``obs_modality``: ``"pointcloud"`` or ``"goal"`` (the state-based wipe_table task: a goal vector,
    encoded by an MLP, takes the point-cloud token's place; no PointNet).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import layout
from brs_jax.layers import (
    Params,
    ParamSpec,
    conv1d,
    conv_specs,
    conv_transpose1d,
    dense,
    dropout,
    dropout_keeps,
    gelu,
    group_norm,
    host_rng,
    layer_norm,
    materialize,
    mish,
    mlp_apply,
    mlp_specs,
    norm_specs,
    torch_dense_specs,
)
from brs_jax.pointnet import pointnet_apply

_GPT_DECAYED = ("attn_qkv", "attn_out", "mlp_fc", "mlp_out", "mlp_gate")  # the 10 decayed matrices (spec d)
# diffusion_policy builds the UNet's final Conv1dBlock without passing n_groups, so its GroupNorm always
# has the default 8 groups, whatever unet_n_groups says.
FINAL_BLOCK_GROUPS = 8


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static model description; the defaults are the released ``wbvima.yaml`` (spec b)."""

    # windows
    obs_window: int = layout.OBS_WINDOW  # T_o
    action_horizon: int = layout.ACTION_HORIZON  # T_a
    num_points: int = layout.NUM_POINTS  # the cloud size fed in (fake_obs, benchmarks); any N works
    # Pad slots of a cloud with fewer real points than N: "zero" as the reference (pads join the max-pool),
    # "repeat" copies of the frame's real points (pointcloud_ops.repeat_real_points), in training and at
    # inference alike; the data follow (train.model_windows).
    pcd_pads: Literal["zero", "repeat"] = "zero"
    prop_dim: int = layout.PROP_DIM
    # Proprio parts (layout.PROP_KEYS names) the model does not read: zeroed before the prop MLP, in training
    # and at inference alike. E.g. ("odom/base_velocity",): with the measured base velocity in its input, a
    # policy can copy the last base command instead of looking where to go (docs/visuomotor.md).
    prop_exclude: tuple[str, ...] = ()
    # variant switches (module docstring)
    obs_modality: Literal["pointcloud", "goal"] = "pointcloud"
    obs_fusion: Literal["attention", "concat_mlp"] = "attention"
    action_decoding: Literal["autoregressive", "flat"] = "autoregressive"
    use_color: bool = True
    goal_dim: int = 3
    # observation encoders
    embed_dim: int = 256  # token width E (xf_n_embd)
    prop_hidden_dim: int = 256
    prop_hidden_depth: int = 2
    pointnet_hidden_dim: int = 256
    pointnet_hidden_depth: int = 2
    goal_hidden_dim: int = 256
    goal_hidden_depth: int = 2
    # "argmax": custom VJP through the max-pool (same gradients, ~1/16 of the PointNet backward FLOPs);
    # "autodiff": plain JAX autodiff. Forward results are identical.
    pointnet_backward: Literal["argmax", "autodiff"] = "argmax"
    # Clouds per PointNet pass: a loop over chunks keeps each (N, hidden) activation in cache, which on
    # XLA:CPU is ~2.5× faster than one batched pass. Results do not depend on it.
    pointnet_chunk: int = 1
    # Matmul input type of the PointNet (float32 accumulation). "float32" matches the reference;
    # "bfloat16" is ~2× faster per matmul on CPUs with AVX512-BF16 and changes features by ~1e-2.
    pointnet_dtype: Literal["float32", "bfloat16"] = "float32"
    # transformer (GPT-1 style, post-LN, GEGLU)
    n_layer: int = 2
    n_head: int = 8
    n_positions: int = 512
    dropout: float = 0.1
    # DP3-style fusion MLP (obs_fusion="concat_mlp")
    fusion_hidden_dims: tuple[int, ...] = (512, 512)
    # conditional UNet-1D heads
    diffusion_step_embed_dim: int = 128
    unet_down_dims: tuple[int, ...] = (64, 128)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    # diffusion
    num_train_timesteps: int = 100
    num_inference_steps: int = 16
    # Weights of the ε-prediction loss per action key (layout.ACTION_KEYS), e.g. (("mobile_base", 10.0),);
    # unnamed keys weigh 1, and () is the reference's unweighted sum. For a base command that carries
    # information in few windows (docs/visuomotor.md "Run 7").
    loss_weights: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        choices = {
            "obs_modality": ("pointcloud", "goal"),
            "obs_fusion": ("attention", "concat_mlp"),
            "action_decoding": ("autoregressive", "flat"),
            "pointnet_backward": ("argmax", "autodiff"),
            "pointnet_dtype": ("float32", "bfloat16"),
            "pcd_pads": ("zero", "repeat"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r}: expected one of {allowed}")
        layout.prop_keep(self.prop_exclude, "ModelConfig.prop_exclude")
        self.action_loss_weights()  # validates the names and values
        if self.embed_dim % self.n_head:
            raise ValueError(
                f"ModelConfig.embed_dim={self.embed_dim} is not divisible by n_head={self.n_head}"
            )
        for d in self.unet_down_dims:
            if d % self.unet_n_groups:
                raise ValueError(
                    f"ModelConfig.unet_n_groups={self.unet_n_groups} does not divide the UNet width {d} "
                    f"(unet_down_dims={self.unet_down_dims}); GroupNorm needs equal groups"
                )
        if self.unet_down_dims[0] % FINAL_BLOCK_GROUPS:
            raise ValueError(
                f"ModelConfig.unet_down_dims[0]={self.unet_down_dims[0]} must be divisible by "
                f"{FINAL_BLOCK_GROUPS} (the final block's GroupNorm groups, fixed in the reference)"
            )
        levels = len(self.unet_down_dims) - 1
        if self.action_horizon % (2**levels):
            raise ValueError(
                f"ModelConfig.action_horizon={self.action_horizon} must be divisible by 2**{levels} "
                f"for unet_down_dims={self.unet_down_dims}"
            )
        if self.diffusion_step_embed_dim < 4 or self.diffusion_step_embed_dim % 2:
            raise ValueError(
                f"ModelConfig.diffusion_step_embed_dim={self.diffusion_step_embed_dim}: need an even width ≥ 4"
            )
        if self.obs_fusion == "attention" and 2 * self.obs_window > self.n_positions:
            raise ValueError(
                f"ModelConfig.n_positions={self.n_positions} < 2·obs_window={2 * self.obs_window}"
            )
        if self.num_train_timesteps < self.num_inference_steps:
            raise ValueError("ModelConfig.num_inference_steps must not exceed num_train_timesteps")
        if self.pointnet_chunk < 1:
            raise ValueError(f"ModelConfig.pointnet_chunk={self.pointnet_chunk} must be ≥ 1")

    @property
    def tokens_per_step(self) -> int:
        """Observation tokens per step: proprioception and the point cloud (or the goal)."""
        return 2

    @property
    def head_parts(self) -> tuple[tuple[str, int], ...]:
        """(name, action width) of each UNet head in decoding order."""
        if self.action_decoding == "flat":
            return (("flat", layout.ACTION_DIM),)
        return tuple((p, layout.DECODE_PART_DIMS[p]) for p in layout.DECODE_PARTS)

    def action_loss_weights(self) -> np.ndarray:
        """(21,) float32 weight of each action dimension in the loss (``loss_weights``, else 1)."""
        w = np.ones(layout.ACTION_DIM, np.float32)
        for item in self.loss_weights:
            if len(item) != 2 or item[0] not in layout.ACTION_SLICES or not float(item[1]) >= 0:
                raise ValueError(
                    f"ModelConfig.loss_weights entry {item!r}: expected (action key, weight ≥ 0) with a key of "
                    f"{layout.ACTION_KEYS}"
                )
            w[layout.ACTION_SLICES[item[0]]] = float(item[1])
        return w

    @property
    def decoded_steps(self) -> int:
        """How many obs steps get a conditioning vector (and an action chunk): T_o, or 1 for concat_mlp."""
        return self.obs_window if self.obs_fusion == "attention" else 1


# --- GPT -----------------------------------------------------------------------------------------------


def gpt_specs(cfg: ModelConfig) -> dict[str, Any]:
    """HF OpenAIGPT init: N(0, 0.02) weights (the GEGLU gate too) and embedding, zero biases, LN 1/0."""
    e = cfg.embed_dim

    def linear(fan_in: int, fan_out: int, bias: bool = True) -> dict[str, ParamSpec]:
        p = {"kernel": ParamSpec("normal", (fan_in, fan_out), 0.02)}
        if bias:
            p["bias"] = ParamSpec("zeros", (fan_out,))
        return p

    specs: dict[str, Any] = {"pos_embed": ParamSpec("normal", (cfg.n_positions, e), 0.02)}
    for i in range(cfg.n_layer):
        specs[f"block_{i}"] = {
            "attn_qkv": linear(e, 3 * e),
            "attn_out": linear(e, e),
            "ln_1": norm_specs(e),
            "mlp_fc": linear(e, 4 * e),
            "mlp_gate": linear(e, 4 * e, bias=False),
            "mlp_out": linear(4 * e, e),
            "ln_2": norm_specs(e),
        }
    return specs


def readout_layout(cfg: ModelConfig, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Position ids and the (L, L) allowed-attention matrix of ``steps`` steps of ``[obs…, readout]``.

    Obs tokens of step t share position 2t and the readout gets 2t + 1 (``[0, 0, 1, 2, 2, 3]``). A query
    may attend to earlier-or-equal positions in the sequence (causal) that are not readout tokens, so
    readouts never influence any output (spec b.5).
    """
    f = cfg.tokens_per_step
    pos = np.concatenate([[2 * t] * f + [2 * t + 1] for t in range(steps)]).astype(np.int32)
    is_obs = np.tile(np.array([True] * f + [False]), steps)
    length = pos.shape[0]
    allowed = np.tril(np.ones((length, length), bool)) & is_obs[None, :]
    return pos, allowed


def gpt_apply(
    cfg: ModelConfig,
    params: Params,
    x: jax.Array,
    pos_ids: np.ndarray,
    allowed: np.ndarray,
    *,
    key: jax.Array | None = None,
    return_attention: bool = False,
    out_rows: int | None = None,
) -> jax.Array | tuple[jax.Array, list[jax.Array]]:
    """The post-LN GPT: (B, L, E) → (B, L, E); dropout (p = cfg.dropout at 4 sites) only when ``key``.

    No final LayerNorm (GPT-1). With ``return_attention`` also the (B, H, L', L) probabilities per layer.
    ``out_rows`` keeps only the last rows: the final layer then computes those queries only (every earlier
    layer still runs on all positions, which the last one attends to), e.g. 1 for the newest readout.
    """
    b, length, e = x.shape
    heads, hd, rate = cfg.n_head, e // cfg.n_head, cfg.dropout
    rows = [length] * cfg.n_layer
    if out_rows is not None:
        rows[-1] = out_rows
    # Dropout sites: embedding; per layer attention probabilities, attention output, MLP output.
    site_shapes = [(b, length, e)]
    for r in rows:
        site_shapes += [(b, heads, r, length), (b, r, e), (b, r, e)]
    keeps = iter(dropout_keeps(key, site_shapes, rate))
    h = dropout(x + params["pos_embed"][pos_ids], next(keeps), rate)
    neg = jnp.finfo(jnp.float32).min
    probs_all = []
    for i, r in enumerate(rows):
        p = params[f"block_{i}"]
        q, k, v = jnp.split(dense(p["attn_qkv"], h), 3, axis=-1)
        h, q = h[:, length - r :], q[:, length - r :]
        q = q.reshape(b, r, heads, hd)
        k, v = (z.reshape(b, length, heads, hd) for z in (k, v))
        s = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(hd)
        probs = jax.nn.softmax(jnp.where(allowed[length - r :], s, neg), axis=-1)
        probs_all.append(probs)
        a = jnp.einsum("bhqk,bkhd->bqhd", dropout(probs, next(keeps), rate), v).reshape(b, r, e)
        a = dropout(dense(p["attn_out"], a), next(keeps), rate)
        n = layer_norm(p["ln_1"], h + a)
        m = gelu(dense(p["mlp_fc"], n)) * dense(p["mlp_gate"], n)
        m = dropout(dense(p["mlp_out"], m), next(keeps), rate)
        h = layer_norm(p["ln_2"], n + m)
    return (h, probs_all) if return_attention else h


# --- conditional UNet-1D (diffusion_policy's ConditionalUnet1D) -----------------------------------------


def _unet_levels(cfg: ModelConfig, input_dim: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(in, out) channels of the down levels and of the up levels, as diffusion_policy builds them."""
    dims = [input_dim, *cfg.unet_down_dims]
    in_out = list(itertools.pairwise(dims))
    return in_out, list(reversed(in_out[1:]))


def _res_specs(c_in: int, c_out: int, cond_dim: int, k: int) -> dict[str, Any]:
    p = {
        "conv_0": conv_specs(k, c_in, c_out),
        "norm_0": norm_specs(c_out),
        "conv_1": conv_specs(k, c_out, c_out),
        "norm_1": norm_specs(c_out),
        "film": torch_dense_specs(cond_dim, 2 * c_out),
    }
    if c_in != c_out:
        p["residual"] = conv_specs(1, c_in, c_out)
    return p


def unet_specs(cfg: ModelConfig, input_dim: int, global_cond_dim: int) -> dict[str, Any]:
    """Params of one ConditionalUnet1D (spec b.7), torch default init; GroupNorm 1/0."""
    dsed, k = cfg.diffusion_step_embed_dim, cfg.unet_kernel_size
    cond_dim = dsed + global_cond_dim
    down, up = _unet_levels(cfg, input_dim)
    specs: dict[str, Any] = {
        "time_mlp": {
            "linear_0": torch_dense_specs(dsed, 4 * dsed),
            "linear_1": torch_dense_specs(4 * dsed, dsed),
        }
    }
    for i, (c_in, c_out) in enumerate(down):
        level = {
            "res_0": _res_specs(c_in, c_out, cond_dim, k),
            "res_1": _res_specs(c_out, c_out, cond_dim, k),
        }
        if i < len(down) - 1:
            level["downsample"] = conv_specs(3, c_out, c_out)
        specs[f"down_{i}"] = level
    mid = cfg.unet_down_dims[-1]
    specs["mid"] = {f"res_{i}": _res_specs(mid, mid, cond_dim, k) for i in range(2)}
    for i, (c_in, c_out) in enumerate(up):
        level = {
            "res_0": _res_specs(2 * c_out, c_in, cond_dim, k),
            "res_1": _res_specs(c_in, c_in, cond_dim, k),
        }
        if i < len(down) - 1:  # diffusion_policy's `is_last` test compares with len(in_out): always upsample
            level["upsample"] = conv_specs(4, c_in, c_in, fan_in=c_in * 4)
        specs[f"up_{i}"] = level
    start = cfg.unet_down_dims[0]
    specs["final"] = {"conv": conv_specs(k, start, start), "norm": norm_specs(start)}
    specs["out"] = conv_specs(1, start, input_dim)
    return specs


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """SinusoidalPosEmb: concat[sin(t f), cos(t f)], f_k = exp(−k ln(10000)/(dim/2 − 1)) (sin first)."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * jnp.float32(-math.log(10000.0) / (half - 1)))
    arg = jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def unet_time_features(cfg: ModelConfig, params: Params, t: jax.Array) -> jax.Array:
    """Mish(diffusion_step_encoder(t)): the timestep half of every FiLM input, (..., dsed)."""
    e = timestep_embedding(t, cfg.diffusion_step_embed_dim)
    tm = params["time_mlp"]
    return mish(dense(tm["linear_1"], mish(dense(tm["linear_0"], e))))


def _res_blocks(params: Params) -> list[tuple[str, str]]:
    """(level, block) names of every residual block, in the UNet's forward order."""
    out = []
    for level in sorted((k for k in params if k.startswith("down_")), key=lambda s: int(s[5:])):
        out += [(level, "res_0"), (level, "res_1")]
    out += [("mid", "res_0"), ("mid", "res_1")]
    for level in sorted((k for k in params if k.startswith("up_")), key=lambda s: int(s[3:])):
        out += [(level, "res_0"), (level, "res_1")]
    return out


def film_parts(params: Params, time_features: jax.Array) -> Params:
    """Per residual block ``{"t": temb·W_t + b, "w": W_c}``: FiLM = Linear(Mish(concat[temb, cond])) splits,
    Mish acting elementwise, into a timestep part and the kernel rows of the condition part.

    Both depend on the parameters only (and the timesteps), so the sampler can compute them once per
    checkpoint (``diffusion.sampler_constants``) instead of once per call.
    """
    dsed = time_features.shape[-1]
    parts: Params = {}
    for level, block in _res_blocks(params):
        f = params[level][block]["film"]
        w = f["kernel"]
        parts.setdefault(level, {})[block] = {"t": time_features @ w[:dsed] + f["bias"], "w": w[dsed:]}
    return parts


def films_from_parts(parts: Params, cond: jax.Array) -> Params:
    """FiLM (scale | bias) of every residual block from :func:`film_parts` and the condition. Both
    broadcast: the sampler passes timestep parts (S, 1, 2C) and cond (1, N, G) to get all S DDIM steps'
    FiLMs (S, N, 2C) at once."""
    mc = mish(cond)
    return {level: {b: d["t"] + mc @ d["w"] for b, d in blocks.items()} for level, blocks in parts.items()}


def unet_films(params: Params, time_features: jax.Array, cond: jax.Array) -> Params:
    """FiLM (scale | bias) of every residual block: Linear(Mish(concat[temb, cond]))."""
    return films_from_parts(film_parts(params, time_features), cond)


def _res_apply(p: Params, x: jax.Array, film: jax.Array, groups: int) -> jax.Array:
    c_out = p["conv_0"]["kernel"].shape[-1]
    h = mish(group_norm(p["norm_0"], conv1d(p["conv_0"], x), groups))
    h = film[:, None, :c_out] * h + film[:, None, c_out:]  # plain scale·h + bias (not 1 + scale)
    h = mish(group_norm(p["norm_1"], conv1d(p["conv_1"], h), groups))
    return h + (conv1d(p["residual"], x) if "residual" in p else x)


def unet_body(cfg: ModelConfig, params: Params, x: jax.Array, films: Params) -> jax.Array:
    """The UNet given precomputed FiLMs: x (N, T_a, A) → ε̂ (N, T_a, A)."""
    g = cfg.unet_n_groups
    skips = []
    n_down = sum(k.startswith("down_") for k in params)
    for i in range(n_down):
        level = params[f"down_{i}"]
        x = _res_apply(level["res_0"], x, films[f"down_{i}"]["res_0"], g)
        x = _res_apply(level["res_1"], x, films[f"down_{i}"]["res_1"], g)
        skips.append(x)
        if "downsample" in level:
            x = conv1d(level["downsample"], x, stride=2, padding=(1, 1))
    for block in ("res_0", "res_1"):
        x = _res_apply(params["mid"][block], x, films["mid"][block], g)
    for i in range(n_down - 1):
        level = params[f"up_{i}"]
        # diffusion_policy pops one skip per up level, so the first level's skip is never used.
        x = jnp.concatenate([x, skips.pop()], axis=-1)
        x = _res_apply(level["res_0"], x, films[f"up_{i}"]["res_0"], g)
        x = _res_apply(level["res_1"], x, films[f"up_{i}"]["res_1"], g)
        if "upsample" in level:
            x = conv_transpose1d(level["upsample"], x)
    x = mish(group_norm(params["final"]["norm"], conv1d(params["final"]["conv"], x), FINAL_BLOCK_GROUPS))
    return conv1d(params["out"], x)


def unet_apply(cfg: ModelConfig, params: Params, x: jax.Array, t: jax.Array, cond: jax.Array) -> jax.Array:
    """ε̂ = UNet(x (N, T_a, A), t (N,) int or float, global condition (N, G))."""
    return unet_body(cfg, params, x, unet_films(params, unet_time_features(cfg, params, t), cond))


def global_cond(cond: jax.Array, upstream: list[jax.Array]) -> jax.Array:
    """concat[readout (N, E), upstream chunks (N, T_a, A_j) flattened time-major], in decoding order."""
    n = cond.shape[0]
    return jnp.concatenate([cond] + [u.reshape(n, -1) for u in upstream], axis=-1)


# --- the whole model -----------------------------------------------------------------------------------


def param_specs(cfg: ModelConfig) -> dict[str, Any]:
    """The spec tree of every parameter of ``cfg`` (see ``layers.param_shapes``)."""
    e = cfg.embed_dim
    specs: dict[str, Any] = {
        "prop_mlp": mlp_specs(
            [cfg.prop_dim] + [cfg.prop_hidden_dim] * cfg.prop_hidden_depth + [e], math.sqrt(2.0)
        )
    }
    if cfg.obs_modality == "pointcloud":
        widths = [6 if cfg.use_color else 3] + [cfg.pointnet_hidden_dim] * cfg.pointnet_hidden_depth + [e]
        specs["pointnet"] = mlp_specs(widths, 1.0)
    else:
        widths = [cfg.goal_dim] + [cfg.goal_hidden_dim] * cfg.goal_hidden_depth + [e]
        specs["goal_mlp"] = mlp_specs(widths, math.sqrt(2.0))
    if cfg.obs_fusion == "attention":
        specs["transformer"] = gpt_specs(cfg)
    else:
        fused_in = cfg.obs_window * cfg.tokens_per_step * e
        specs["fusion_mlp"] = mlp_specs([fused_in, *cfg.fusion_hidden_dims, e], math.sqrt(2.0))
    specs["heads"] = {}
    upstream = 0
    for name, dim in cfg.head_parts:
        specs["heads"][name] = unet_specs(cfg, dim, e + cfg.action_horizon * upstream)
        upstream += dim
    return specs


@functools.partial(jax.jit, static_argnums=0)
def init(cfg: ModelConfig, key: jax.Array) -> Params:
    """Fresh params for ``cfg`` with the reference's init of every module; one compiled program."""
    return materialize(param_specs(cfg), key)


def tokenize(cfg: ModelConfig, params: Params, obs: dict[str, jax.Array]) -> jax.Array:
    """Observation tokens of every step: (..., F = 2, E), order [prop, pcd | goal], any leading shape.

    ``obs`` holds ``prop`` (..., prop_dim) and ``xyz``/``rgb`` (..., N, 3) or ``goal`` (..., goal_dim).
    """
    prop = jnp.asarray(obs["prop"], jnp.float32)
    if cfg.prop_exclude:
        prop = prop * layout.prop_keep(cfg.prop_exclude, "ModelConfig.prop_exclude")
    prop = mlp_apply(params["prop_mlp"], prop, output_activation=True)
    if cfg.obs_modality == "pointcloud":
        xyz = jnp.asarray(obs["xyz"], jnp.float32)
        pts = jnp.concatenate([xyz, jnp.asarray(obs["rgb"], jnp.float32)], axis=-1) if cfg.use_color else xyz
        lead, n, c = pts.shape[:-2], pts.shape[-2], pts.shape[-1]
        flat = pts.reshape(-1, n, c)

        def encode(clouds: jax.Array) -> jax.Array:
            sparse = cfg.pointnet_backward == "argmax"
            return pointnet_apply(
                params["pointnet"], clouds, sparse_backward=sparse, dtype=cfg.pointnet_dtype
            )

        m, chunk = flat.shape[0], cfg.pointnet_chunk
        if m <= chunk:
            feat = encode(flat)
        else:
            # Loop over reshaped chunks (not lax.map's batch_size, which vmaps every chunk into batched
            # dots: 2× slower here); a remainder that does not fill a chunk runs as one extra pass.
            full = m - m % chunk
            feat = jax.lax.map(encode, flat[:full].reshape(full // chunk, chunk, n, c)).reshape(full, -1)
            if full < m:
                feat = jnp.concatenate([feat, encode(flat[full:])])
        other = feat.reshape(*lead, -1)
    else:
        goal = jnp.asarray(obs["goal"], jnp.float32)
        other = mlp_apply(params["goal_mlp"], goal, output_activation=True)
    return jnp.stack([prop, other], axis=-2)


def condition(
    cfg: ModelConfig,
    params: Params,
    tokens: jax.Array,
    *,
    key: jax.Array | None = None,
    newest_only: bool = False,
) -> jax.Array:
    """Observation tokens (B, T, F, E) → conditioning vectors (B, T_c, E).

    attention: the GPT readouts of every step (T_c = T); the readout input is a constant zero vector, so
    it carries only its position embedding. concat_mlp: one vector for the newest step (T_c = 1) from the
    fusion MLP on the whole window. ``key`` enables dropout (training). ``newest_only``: just the newest
    step's vector (B, 1, E), what the sampler needs (the GPT's last layer then runs one query).
    """
    b, t, f, e = tokens.shape
    if cfg.obs_fusion == "concat_mlp":
        if t != cfg.obs_window:
            raise ValueError(f"concat_mlp fusion needs exactly obs_window={cfg.obs_window} steps, got {t}")
        return mlp_apply(params["fusion_mlp"], tokens.reshape(b, t * f * e), output_activation=False)[:, None]
    if 2 * t > cfg.n_positions:  # the embedding gather would clamp silently
        raise ValueError(
            f"{t} observation steps need {2 * t} positions; ModelConfig.n_positions={cfg.n_positions}"
        )
    seq = jnp.concatenate([tokens, jnp.zeros((b, t, 1, e), tokens.dtype)], axis=2).reshape(b, t * (f + 1), e)
    pos, allowed = readout_layout(cfg, t)
    if newest_only:  # the newest readout is the sequence's last token
        return gpt_apply(cfg, params["transformer"], seq, pos, allowed, key=key, out_rows=1)
    out = gpt_apply(cfg, params["transformer"], seq, pos, allowed, key=key)
    return out.reshape(b, t, f + 1, e)[:, :, f]


def encode(
    cfg: ModelConfig, params: Params, obs: dict[str, jax.Array], *, key: jax.Array | None = None
) -> jax.Array:
    """Observations (B, T_o, …) → conditioning vectors (B, T_c, E) (readout tokens for attention)."""
    return condition(cfg, params, tokenize(cfg, params, obs), key=key)


# --- utilities -----------------------------------------------------------------------------------------


def count_params(params: Params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


def weight_decay_mask(params: Params) -> Params:
    """True only for the GPT blocks' weight matrices (the reference's decay group, spec d); False for
    biases, LayerNorms, the position embedding, the encoders, the fusion MLP and every UNet."""

    def decayed(path: tuple, _: Any) -> bool:
        names = [getattr(k, "key", None) for k in path]
        return (
            len(names) == 4
            and names[0] == "transformer"
            and str(names[1]).startswith("block_")
            and names[2] in _GPT_DECAYED
            and names[3] == "kernel"
        )

    return jax.tree_util.tree_map_with_path(decayed, params)


def fake_obs(cfg: ModelConfig, batch_size: int, key: jax.Array | None = None) -> dict[str, jax.Array]:
    """Random normalised observations in the layout of ``docs/architecture.md`` §2 (tests, benchmarks),
    deterministic in ``key``. Clouds have their last eighth zero-padded, as the reference pads short clouds.
    Host-side (numpy seeded from the key, not traceable): no PRNG program is compiled per shape.
    """
    return _fake_obs(cfg, batch_size, host_rng(key))


def _fake_obs(cfg: ModelConfig, batch_size: int, rng: np.random.Generator) -> dict[str, jax.Array]:
    lead = (batch_size, cfg.obs_window)
    obs = {"prop": rng.uniform(-1.0, 1.0, (*lead, cfg.prop_dim))}
    if cfg.obs_modality == "pointcloud":
        n = cfg.num_points
        real = (np.arange(n) < n - n // 8)[:, None]
        obs["xyz"] = np.where(real, rng.uniform(-1.0, 1.0, (*lead, n, 3)), 0.0)
        obs["rgb"] = np.where(real, rng.uniform(0.0, 1.0, (*lead, n, 3)), 0.0)
    else:
        obs["goal"] = rng.uniform(-1.0, 1.0, (*lead, cfg.goal_dim))
    return {k: jnp.asarray(v, jnp.float32) for k, v in obs.items()}


def fake_batch(cfg: ModelConfig, batch_size: int, key: jax.Array | None = None) -> dict[str, Any]:
    """A random training batch (§2): obs, actions (B, T_o, T_a, 21) and pad_mask (B, T_o, T_a).

    Grippers are ±1 as in the data. The last sample's chunks run past the episode end: their tail is
    masked and padded with 1.0, as the reference's ``any_ones_like``.
    """
    rng = host_rng(key)
    t_o, t_a = cfg.obs_window, cfg.action_horizon
    actions = rng.uniform(-1.0, 1.0, (batch_size, t_o, t_a, layout.ACTION_DIM))
    for g in ("left_gripper", "right_gripper"):
        sl = layout.ACTION_SLICES[g]
        actions[..., sl] = np.where(actions[..., sl] > 0, 1.0, -1.0)
    valid = np.full((batch_size, t_o), t_a)
    if batch_size > 1:
        valid[-1] = np.maximum(t_a - 2 - np.arange(t_o), 1)  # a later obs step has fewer actions left
    pad_mask = np.arange(t_a)[None, None, :] < valid[..., None]
    actions = np.where(pad_mask[..., None], actions, 1.0)
    return {
        "obs": _fake_obs(cfg, batch_size, rng),
        "actions": jnp.asarray(actions, jnp.float32),
        "pad_mask": jnp.asarray(pad_mask),
    }
