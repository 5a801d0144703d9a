"""ACT (action chunking with transformers, Zhao et al. 2023) as pure functions: the paper's third baseline.

The paper's appendix uses "the recommended hyperparameters provided in Zhao et al."; the defaults here are
those of ACT's README / ``imitate_episodes.py`` (``tonyzhaozh/act``): chunk size 100, hidden 512, 8 heads,
feed-forward 3200, 4 encoder and 7 decoder layers, latent 32, dropout 0.1, KL weight 10, post-norm (DETR)
layers with ReLU. Architecture (``detr/models/detr_vae.py``, rewritten, not copied):

* **CVAE encoder** (training only): a transformer encoder over ``[CLS, proj(proprio), proj(a_1…a_k)]`` with
  a fixed sinusoid position table and the chunk's padding masked as keys; the CLS output gives (μ, log σ²)
  of a 32-d latent, sampled with the reparametrisation trick. At inference the latent is zero.
* **Backbone**: one ResNet-18 shared by all cameras (``resnet.feature_map``, GroupNorm instead of ACT's
  frozen BatchNorm: no pretrained statistics exist here), a 1×1 projection to the hidden width, the
  cameras' feature maps side by side along the width, each with DETR's normalised 2-D sine embedding.
* **Transformer**: the encoder reads ``[proj(latent), proj(proprio), image tokens]`` (two learned position
  embeddings for the first two); the decoder runs ``chunk_size`` learned queries over zero targets, with a
  final LayerNorm, and a Linear gives the (k, 21) chunk.
* **Loss**: ``L1 + kl_weight · KL``; L1 as ACT's ``(|a − â| ⊙ ¬pad).mean()`` (a mean over every entry,
  padded ones included as zeros), KL summed over the latent and averaged over the batch.

Deliberate differences: the decoder's **last** layer feeds the action head (ACT's code reads
``transformer(...)[0]``, the first layer's output of the stacked intermediates, so 6 of its 7 decoder
layers never reach the loss — tonyzhaozh/act#25, #10); ``is_pad_head`` (unused by ACT's loss) is left out;
every transformer matrix has DETR's xavier-uniform init (ACT's CVAE encoder keeps torch's defaults).
ACT conditions on the current observation only: ``loss``/``act`` read the newest step of a window.

Temporal ensembling (``ensemble_*``): a pure function over a buffer of the last k chunks; the action of
the current step averages every chunk's prediction for it with ACT's weights exp(−k_w·i), i = 0 for the
oldest chunk (k_w = 0.01). Observations and batches: ``rgb_dp``'s layout (``prop``, ``image/<camera>``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import layers, layout, networks
from brs_jax.layers import Params, ParamSpec, dense
from brs_jax.layout import image_key
from brs_jax.models import resnet
from brs_jax.models.resnet import ResNetConfig
from brs_jax.networks import ModelConfig
from brs_jax.normalize import normalize_image


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """Static ACT description; defaults are Zhao et al.'s recommended values."""

    cameras: tuple[str, ...] = layout.CAMERAS
    image_size: tuple[int, int] = (224, 224)  # (H, W) of fake_obs; any size ≥ 32 runs
    obs_window: int = 1  # ACT reads the current observation; a longer window's newest step is used
    chunk_size: int = 100  # k, ACT's num_queries
    prop_dim: int = layout.PROP_DIM
    # Proprio parts not read (layout.prop_keep), as ModelConfig.prop_exclude.
    prop_exclude: tuple[str, ...] = ()
    resnet: ResNetConfig = dataclasses.field(default_factory=lambda: ResNetConfig(out_dim=None))
    hidden_dim: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    enc_layers: int = 4  # the main encoder's and the CVAE encoder's
    dec_layers: int = 7
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0
    ensemble_k: float = 0.01  # temporal ensembling's exponential weight

    def __post_init__(self) -> None:
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"ACTConfig.cameras={self.cameras}: expected distinct camera names")
        if self.resnet.out_dim is not None:
            raise ValueError(
                f"ACTConfig.resnet.out_dim={self.resnet.out_dim}: ACT reads the feature map; use out_dim=None"
            )
        if self.hidden_dim % self.n_heads:
            raise ValueError(
                f"ACTConfig.hidden_dim={self.hidden_dim} is not divisible by n_heads={self.n_heads}"
            )
        if self.hidden_dim % 4:
            raise ValueError(
                f"ACTConfig.hidden_dim={self.hidden_dim}: the 2-D sine embedding needs a multiple of 4"
            )
        for name in ("obs_window", "chunk_size", "enc_layers", "dec_layers", "latent_dim", "dim_feedforward"):
            if getattr(self, name) < 1:
                raise ValueError(f"ACTConfig.{name}={getattr(self, name)}: expected ≥ 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ACTConfig.dropout={self.dropout}: expected 0 ≤ p < 1")
        layout.prop_keep(self.prop_exclude, "ACTConfig.prop_exclude")

    @property
    def action_horizon(self) -> int:
        """Actions per chunk (what the data windows must provide)."""
        return self.chunk_size


# --- params --------------------------------------------------------------------------------------------


def _xavier(fan_in: int, fan_out: int, cols: int | None = None) -> ParamSpec:
    """xavier_uniform_ of a torch (fan_out, fan_in) matrix, stored (fan_in, cols or fan_out)."""
    return ParamSpec("uniform", (fan_in, cols or fan_out), math.sqrt(6.0 / (fan_in + fan_out)))


def _attn_specs(e: int) -> dict[str, Any]:
    """nn.MultiheadAttention: in_proj (3E, E) as one (E, 3E) kernel [q | k | v], zero biases."""
    return {
        "in_proj": {"kernel": _xavier(e, 3 * e), "bias": ParamSpec("zeros", (3 * e,))},
        "out_proj": {"kernel": _xavier(e, e), "bias": ParamSpec("zeros", (e,))},
    }


def _ff_specs(e: int, f: int) -> dict[str, Any]:
    def linear(i: int, o: int) -> dict[str, ParamSpec]:
        return {"kernel": _xavier(i, o), "bias": ParamSpec("uniform", (o,), 1.0 / math.sqrt(i))}

    return {"linear1": linear(e, f), "linear2": linear(f, e)}


def _encoder_specs(cfg: ACTConfig) -> dict[str, Any]:
    e, f = cfg.hidden_dim, cfg.dim_feedforward
    return {
        f"layer_{i}": {
            "self_attn": _attn_specs(e),
            "norm1": layers.norm_specs(e),
            **_ff_specs(e, f),
            "norm2": layers.norm_specs(e),
        }
        for i in range(cfg.enc_layers)
    }


def param_specs(cfg: ACTConfig) -> dict[str, Any]:
    e, f, a = cfg.hidden_dim, cfg.dim_feedforward, layout.ACTION_DIM
    linear = layers.torch_dense_specs
    decoder: dict[str, Any] = {
        f"layer_{i}": {
            "self_attn": _attn_specs(e),
            "norm1": layers.norm_specs(e),
            "cross_attn": _attn_specs(e),
            "norm2": layers.norm_specs(e),
            **_ff_specs(e, f),
            "norm3": layers.norm_specs(e),
        }
        for i in range(cfg.dec_layers)
    }
    decoder["norm"] = layers.norm_specs(e)
    return {
        "backbone": resnet.param_specs(cfg.resnet),
        "input_proj": linear(cfg.resnet.feature_dim, e),  # the 1×1 Conv2d
        "prop_proj": linear(cfg.prop_dim, e),
        "latent_out_proj": linear(cfg.latent_dim, e),
        "additional_pos_embed": ParamSpec("normal", (2, e)),  # nn.Embedding: N(0, 1)
        "query_embed": ParamSpec("normal", (cfg.chunk_size, e)),
        "encoder": _encoder_specs(cfg),
        "decoder": decoder,
        "action_head": linear(e, a),
        "cvae": {
            "cls_embed": ParamSpec("normal", (1, e)),
            "prop_proj": linear(cfg.prop_dim, e),
            "action_proj": linear(a, e),
            "encoder": _encoder_specs(cfg),
            "latent_proj": linear(e, 2 * cfg.latent_dim),
        },
    }


@functools.partial(jax.jit, static_argnums=0)
def init(cfg: ACTConfig, key: jax.Array) -> Params:
    return layers.materialize(param_specs(cfg), key)


def weight_decay_mask(params: Params) -> Params:
    """Every parameter: ACT's AdamW (weight decay 1e-4, lr 1e-5) decays all of them."""
    return jax.tree.map(lambda _: True, params)


# --- position embeddings (constants of the static shapes) ---------------------------------------------


def sinusoid_table(n: int, dim: int) -> np.ndarray:
    """ACT's CVAE table: angle p / 10000^(2⌊j/2⌋/dim), sin on even j, cos on odd j; (n, dim)."""
    angle = np.arange(n)[:, None] / np.power(10000.0, 2 * (np.arange(dim) // 2) / dim)
    return np.where(np.arange(dim) % 2 == 0, np.sin(angle), np.cos(angle)).astype(np.float32)


def sine_embedding_2d(h: int, w: int, dim: int) -> np.ndarray:
    """DETR's PositionEmbeddingSine(dim/2, normalize=True) of an h × w map: (h, w, dim) = [y part | x part],
    each interleaving sin/cos of (i / (n + 1e-6) · 2π) / 10000^(2⌊j/2⌋/(dim/2)), i = 1 … n."""
    half = dim // 2
    freq = np.power(10000.0, 2 * (np.arange(half) // 2) / half)

    def axis(n: int) -> np.ndarray:
        p = np.arange(1, n + 1, dtype=np.float64) / (n + 1e-6) * 2 * math.pi
        a = p[:, None] / freq
        return np.stack([np.sin(a[:, 0::2]), np.cos(a[:, 1::2])], axis=-1).reshape(n, half)

    y = np.broadcast_to(axis(h)[:, None], (h, w, half))
    x = np.broadcast_to(axis(w)[None], (h, w, half))
    return np.concatenate([y, x], axis=-1).astype(np.float32)


# --- transformer layers ---------------------------------------------------------------------------------


def _dropout_sites(cfg: ACTConfig, b: int, n_cvae: int, n_src: int) -> list[tuple[int, ...]]:
    """Shapes of every dropout site in call order, so all masks come from one uniform draw (each separate
    PRNG draw costs ~0.5 s of XLA:CPU compile time, ``layers.dropout_keeps``)."""
    e, f, h, q = cfg.hidden_dim, cfg.dim_feedforward, cfg.n_heads, cfg.chunk_size

    def enc(n: int) -> list[tuple[int, ...]]:
        return [(b, h, n, n), (b, n, e), (b, n, f), (b, n, e)] * cfg.enc_layers

    dec = [(b, h, q, q), (b, q, e), (b, h, q, n_src), (b, q, e), (b, q, f), (b, q, e)] * cfg.dec_layers
    return (enc(n_cvae) if n_cvae else []) + enc(n_src) + dec


def _attention(
    cfg: ACTConfig,
    p: Params,
    query: jax.Array,
    key: jax.Array,
    value: jax.Array,
    keeps: Iterator[jax.Array | None],
    key_valid: jax.Array | None = None,
) -> jax.Array:
    """nn.MultiheadAttention (dropout on the probabilities): (B, Lq, E) × (B, Lk, E) → (B, Lq, E);
    ``key_valid`` (B, Lk) masks padded keys (the key_padding_mask)."""
    b, lq, e = query.shape
    lk, heads = key.shape[1], cfg.n_heads
    w, bias = p["in_proj"]["kernel"], p["in_proj"]["bias"]
    q, k, v = (
        x @ w[:, i * e : (i + 1) * e] + bias[i * e : (i + 1) * e] for i, x in enumerate((query, key, value))
    )
    q = q.reshape(b, lq, heads, e // heads)
    k, v = (z.reshape(b, lk, heads, e // heads) for z in (k, v))
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(e // heads)
    if key_valid is not None:
        s = jnp.where(key_valid[:, None, None, :], s, jnp.finfo(s.dtype).min)
    probs = layers.dropout(jax.nn.softmax(s, axis=-1), next(keeps), cfg.dropout)
    return dense(p["out_proj"], jnp.einsum("bhqk,bkhd->bqhd", probs, v).reshape(b, lq, e))


def _feed_forward(cfg: ACTConfig, p: Params, x: jax.Array, keeps: Iterator[jax.Array | None]) -> jax.Array:
    h = layers.dropout(jax.nn.relu(dense(p["linear1"], x)), next(keeps), cfg.dropout)
    return layers.dropout(dense(p["linear2"], h), next(keeps), cfg.dropout)


def _encode(
    cfg: ACTConfig,
    p: Params,
    x: jax.Array,
    pos: jax.Array,
    keeps: Iterator[jax.Array | None],
    key_valid: jax.Array | None = None,
) -> jax.Array:
    """DETR's post-norm encoder (no final norm): the position embedding joins queries and keys only."""
    ln = layers.layer_norm
    for i in range(cfg.enc_layers):
        lp = p[f"layer_{i}"]
        qk = x + pos
        a = _attention(cfg, lp["self_attn"], qk, qk, x, keeps, key_valid)
        x = ln(lp["norm1"], x + layers.dropout(a, next(keeps), cfg.dropout))
        x = ln(lp["norm2"], x + _feed_forward(cfg, lp, x, keeps))
    return x


def _decode(
    cfg: ACTConfig, p: Params, memory: jax.Array, pos: jax.Array, query_pos: jax.Array, keeps: Iterator
) -> jax.Array:
    """DETR's post-norm decoder over zero targets, then its final LayerNorm."""
    ln = layers.layer_norm
    x = jnp.zeros((memory.shape[0], *query_pos.shape), memory.dtype)
    mem_k = memory + pos
    for i in range(cfg.dec_layers):
        lp = p[f"layer_{i}"]
        q = x + query_pos
        a = _attention(cfg, lp["self_attn"], q, q, x, keeps)
        x = ln(lp["norm1"], x + layers.dropout(a, next(keeps), cfg.dropout))
        a = _attention(cfg, lp["cross_attn"], x + query_pos, mem_k, memory, keeps)
        x = ln(lp["norm2"], x + layers.dropout(a, next(keeps), cfg.dropout))
        x = ln(lp["norm3"], x + _feed_forward(cfg, lp, x, keeps))
    return ln(p["norm"], x)


# --- the model --------------------------------------------------------------------------------------------


def image_features(cfg: ACTConfig, params: Params, obs_step: dict[str, Any]) -> jax.Array:
    """The shared backbone over every camera of one step: (B, n_cam, h, w, feature_dim), cameras in
    ``cfg.cameras`` order (one ResNet pass; the cameras' images must have one size)."""
    missing = [image_key(c) for c in cfg.cameras if image_key(c) not in obs_step]
    if missing:
        raise KeyError(
            f"observation keys {missing} missing (ACTConfig.cameras={cfg.cameras}; got {sorted(obs_step)})"
        )
    sizes = {image_key(c): tuple(jnp.shape(obs_step[image_key(c)])) for c in cfg.cameras}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"ACT's cameras share one backbone pass and need one image shape, got {sizes}")
    images = jnp.stack([normalize_image(obs_step[image_key(c)], image_key(c)) for c in cfg.cameras], axis=1)
    return resnet.feature_map(cfg.resnet, params["backbone"], images)


def _image_tokens(cfg: ACTConfig, params: Params, features: jax.Array) -> tuple[jax.Array, np.ndarray]:
    """Image tokens (B, h·n_cam·w, E) and their position embedding (h·n_cam·w, E) from the backbone's
    features: projected, the cameras' maps side by side along the width (ACT's ``torch.cat(..., axis=3)``),
    each camera with its own copy of the 2-D sine embedding."""
    feats = dense(params["input_proj"], features)
    b, n_cam, h, w, e = feats.shape
    tokens = jnp.transpose(feats, (0, 2, 1, 3, 4)).reshape(b, h * n_cam * w, e)
    pos = np.tile(sine_embedding_2d(h, w, e)[:, None], (1, n_cam, 1, 1)).reshape(h * n_cam * w, e)
    return tokens, pos


def predict(
    cfg: ACTConfig,
    params: Params,
    obs_step: dict[str, Any],
    actions: jax.Array | None = None,
    valid: jax.Array | None = None,
    *,
    latent_noise: jax.Array | None = None,
    dropout_key: jax.Array | None = None,
    features: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array | None, jax.Array | None]:
    """One observation step (``prop`` (B, 21), ``image/<cam>`` (B, H, W, 3)) → (chunk (B, k, 21), μ, log σ²).

    Training (``actions`` (B, k, 21), ``valid`` (B, k) bool, ``latent_noise`` (B, latent)): the CVAE encoder
    gives μ, log σ² and z = μ + σ·noise. Inference (no actions): z = 0, μ = log σ² = None. ``dropout_key``
    enables dropout (p = ``cfg.dropout``) at every site. ``features`` (B, n_cam, h, w, C) replaces the
    backbone's :func:`image_features` (then ``obs_step`` needs only ``prop``).
    """
    prop = jnp.asarray(obs_step["prop"], jnp.float32)
    if cfg.prop_exclude:
        prop = prop * layout.prop_keep(cfg.prop_exclude, "ACTConfig.prop_exclude")
    b, e = prop.shape[0], cfg.hidden_dim
    if features is None:
        features = image_features(cfg, params, obs_step)
    img, img_pos = _image_tokens(cfg, params, features)
    n_cvae = 0 if actions is None else 2 + cfg.chunk_size
    sites = _dropout_sites(cfg, b, n_cvae, 2 + img.shape[1])
    keeps = iter(layers.dropout_keeps(dropout_key, sites, cfg.dropout))
    if actions is None:
        mu = logvar = None
        z = jnp.zeros((b, cfg.latent_dim), jnp.float32)
    else:
        if latent_noise is None or valid is None:
            raise ValueError("act.predict with actions needs valid (the pad mask) and latent_noise")
        c = params["cvae"]
        x = jnp.concatenate(
            [
                jnp.broadcast_to(c["cls_embed"], (b, 1, e)),
                dense(c["prop_proj"], prop)[:, None],
                dense(c["action_proj"], jnp.asarray(actions, jnp.float32)),
            ],
            axis=1,
        )
        key_valid = jnp.concatenate([jnp.ones((b, 2), bool), jnp.asarray(valid, bool)], axis=1)
        x = _encode(cfg, c["encoder"], x, sinusoid_table(n_cvae, e), keeps, key_valid)
        mu, logvar = jnp.split(dense(c["latent_proj"], x[:, 0]), 2, axis=-1)
        z = mu + jnp.exp(0.5 * logvar) * latent_noise
    src = jnp.concatenate(
        [dense(params["latent_out_proj"], z)[:, None], dense(params["prop_proj"], prop)[:, None], img], axis=1
    )
    pos = jnp.concatenate([params["additional_pos_embed"], img_pos], axis=0)
    memory = _encode(cfg, params["encoder"], src, pos, keeps)
    h = _decode(cfg, params["decoder"], memory, pos, params["query_embed"], keeps)
    return dense(params["action_head"], h), mu, logvar


def kl_divergence(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(μ, σ²) ‖ N(0, I)) summed over the latent, averaged over the batch (ACT's ``total_kld``)."""
    return jnp.mean(jnp.sum(-0.5 * (1.0 + logvar - jnp.square(mu) - jnp.exp(logvar)), axis=-1))


def _newest(cfg: ACTConfig, obs: dict[str, Any]) -> dict[str, Any]:
    return {k: v[:, -1] for k, v in obs.items() if k == "prop" or k in {image_key(c) for c in cfg.cameras}}


def _chunk_targets(cfg: ACTConfig, batch: dict[str, Any]) -> tuple[jax.Array, jax.Array]:
    actions = jnp.asarray(batch["actions"], jnp.float32)[:, -1]
    if actions.shape[1] < cfg.chunk_size:
        raise ValueError(
            f"batch['actions'] has chunks of {actions.shape[1]} actions; ACTConfig.chunk_size={cfg.chunk_size} "
            f"(make the data windows' action horizon ≥ the chunk size)"
        )
    return actions[:, : cfg.chunk_size], jnp.asarray(batch["pad_mask"], bool)[:, -1, : cfg.chunk_size]


def loss_with_noise(
    cfg: ACTConfig,
    params: Params,
    batch: dict[str, Any],
    latent_noise: jax.Array,
    *,
    dropout_key: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """``l1 + kl_weight · kl`` of the newest step's chunk with a given latent noise (B, latent_dim)."""
    actions, valid = _chunk_targets(cfg, batch)
    a_hat, mu, logvar = predict(
        cfg,
        params,
        _newest(cfg, batch["obs"]),
        actions,
        valid,
        latent_noise=latent_noise,
        dropout_key=dropout_key,
    )
    l1 = jnp.mean(jnp.abs(actions - a_hat) * valid[..., None])
    kl = kl_divergence(mu, logvar)
    value = l1 + cfg.kl_weight * kl
    return value, {"act_loss": value, "l1": l1, "kl": kl}


def loss(
    cfg: ACTConfig, params: Params, batch: dict[str, Any], key: jax.Array, *, train: bool = True
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss; the latent noise is drawn from ``key``, dropout only when ``train``."""
    k_noise, k_drop = jax.random.split(key)
    noise = jax.random.normal(k_noise, (jnp.shape(batch["actions"])[0], cfg.latent_dim), jnp.float32)
    return loss_with_noise(cfg, params, batch, noise, dropout_key=k_drop if train else None)


@functools.partial(jax.jit, static_argnums=0)
def act(cfg: ACTConfig, params: Params, obs: dict[str, Any], key: jax.Array) -> jax.Array:
    """The chunk (B, k, 21) for the newest step of ``obs`` (B, T_o, …), zero latent, no dropout; ``key`` is
    accepted for the policy-head interface (ACT's inference is deterministic)."""
    del key
    return predict(cfg, params, _newest(cfg, obs))[0]


# --- temporal ensembling ------------------------------------------------------------------------------------


class EnsembleBuffer(NamedTuple):
    """The last k chunks, newest first: ``chunks`` (B, k, k, A), ``filled`` (B, k) bool (slot holds one)."""

    chunks: jax.Array
    filled: jax.Array


def ensemble_init(cfg: ACTConfig, batch_size: int) -> EnsembleBuffer:
    k = cfg.chunk_size
    return EnsembleBuffer(
        jnp.zeros((batch_size, k, k, layout.ACTION_DIM), jnp.float32), jnp.zeros((batch_size, k), bool)
    )


def ensemble_step(
    cfg: ACTConfig, buffer: EnsembleBuffer, chunk: jax.Array
) -> tuple[jax.Array, EnsembleBuffer]:
    """Add this step's chunk (B, k, A) and return the ensembled action for this step (B, A) and the buffer.

    The chunk predicted ``j`` steps ago holds this step's action at index ``j``; ACT weights the
    predictions exp(−k_w·i) with i = 0 for the oldest, i.e. ∝ exp(k_w·j): older predictions weigh more.
    """
    chunks = jnp.concatenate([jnp.asarray(chunk, jnp.float32)[:, None], buffer.chunks[:, :-1]], axis=1)
    filled = jnp.concatenate([jnp.ones_like(buffer.filled[:, :1]), buffer.filled[:, :-1]], axis=1)
    age = jnp.arange(cfg.chunk_size)
    current = chunks[:, age, age]  # (B, k, A): each chunk's prediction for this step
    w = jnp.where(filled, jnp.exp(cfg.ensemble_k * (age - (cfg.chunk_size - 1))), 0.0)
    action = jnp.sum(w[..., None] * current, axis=1) / jnp.sum(w, axis=1, keepdims=True)
    return action, EnsembleBuffer(chunks, filled)


def ensemble_reset(buffer: EnsembleBuffer, reset: jax.Array) -> EnsembleBuffer:
    """Forget the chunks of the episodes where ``reset`` (B,) is True (a new episode starts there)."""
    return buffer._replace(filled=buffer.filled & ~jnp.asarray(reset, bool)[:, None])


# --- test inputs --------------------------------------------------------------------------------------------


def fake_obs(cfg: ACTConfig, batch_size: int, key: jax.Array | None = None) -> dict[str, jax.Array]:
    """Random observations (B, T_o, …) in ``rgb_dp``'s layout, deterministic in ``key``."""
    return resnet.fake_image_obs(cfg.cameras, cfg.image_size, cfg.obs_window, cfg.prop_dim, batch_size, key)


def fake_batch(cfg: ACTConfig, batch_size: int, key: jax.Array | None = None) -> dict[str, Any]:
    """A random batch with chunks of ``chunk_size`` actions: ``networks.fake_batch``'s actions and pad mask
    (its config only carries the window shapes: a one-level UNet has no horizon constraint)."""
    shapes = ModelConfig(
        obs_window=cfg.obs_window, action_horizon=cfg.chunk_size, obs_modality="goal", unet_down_dims=(64,)
    )
    return {**networks.fake_batch(shapes, batch_size, key), "obs": fake_obs(cfg, batch_size, key)}
