"""Diffusion for WB-VIMA: the DDPM/DDIM schedule, the training loss and the autoregressive sampler.

The reference (``wbvima_spec.md`` b.6, b.8, c) uses one diffusers ``DDIMScheduler`` (100 training steps,
``squaredcos_cap_v2``, clip_sample, set_alpha_to_one, eta 0, "leading" spacing) for both ``add_noise`` in
training and the 16-step sampler. Here the sampler is one jitted function: the encoder runs once, then each
part (base → torso → arms) is denoised for 16 steps inside ``lax.scan``, each part conditioned on the
readout and on the final denoised upstream parts. The FiLM inputs of all 16 steps are computed before the
scan in one batched product (they depend only on the step and the fixed condition), so the scan body is
just the UNet's convolutions and the DDIM update.

Entry points (``cfg`` is a static, hashable ``ModelConfig``):
  * ``loss(cfg, params, batch, key, train=True) -> (scalar, metrics)``; ``loss_with_noise`` takes the
    noise and timesteps explicitly (parity tests).
  * ``sample(cfg, params, obs, key) -> (B, T_a, 21)``: actions of the newest obs step.
  * ``sample_all_steps(cfg, params, obs, key) -> (B, T_c, T_a, 21)``: every decoded step (validation);
    ``l1_metrics`` computes the reference's validation L1 from it.
  * ``sample_from_tokens(cfg, params, tokens, key)`` samples from a (B, T_o, F, E) token window: the
    sampler of ``brs_jax.policy``'s token cache (the GPT is causal, so earlier steps' tokens never depend on
    later ones, and re-running the tiny GPT on cached tokens equals encoding the whole window).
  * ``sampler_constants(cfg, params) -> SamplerConstants``: the sampler's parameter-only parts, which a
    process that samples many times from one checkpoint computes once (``brs_jax.policy``) and passes to
    ``denoise`` / ``sample_from_tokens``; without them they are computed inside each call.

Initial noise is drawn per obs step from ``fold_in(key, steps_back)`` (0 = newest) as one (B, T_a, 21) array
split into the parts, so ``sample``, ``sample_all_steps`` and ``sample_from_tokens`` give the same newest
chunk for the same key.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import layout
from brs_jax.networks import (
    ModelConfig,
    Params,
    condition,
    encode,
    film_parts,
    films_from_parts,
    global_cond,
    tokenize,
    unet_apply,
    unet_body,
    unet_time_features,
)

# diffusers DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2").alphas_cumprod, float32
# (spec Appendix B), copied for bit parity; index = timestep.
# fmt: off
REFERENCE_ALPHAS_CUMPROD = np.array(
    [
        9.993687272e-01, 9.982525110e-01, 9.966524243e-01, 9.945700169e-01, 9.920073152e-01,  # 0-4
        9.889668226e-01, 9.854514599e-01, 9.814646244e-01, 9.770103097e-01, 9.720926881e-01,  # 5-9
        9.667166471e-01, 9.608874321e-01, 9.546105862e-01, 9.478922486e-01, 9.407390356e-01,  # 10-14
        9.331577420e-01, 9.251558185e-01, 9.167410135e-01, 9.079215527e-01, 8.987058997e-01,  # 15-19
        8.891031146e-01, 8.791224360e-01, 8.687736392e-01, 8.580667377e-01, 8.470121026e-01,  # 20-24
        8.356205225e-01, 8.239030242e-01, 8.118710518e-01, 7.995361686e-01, 7.869104743e-01,  # 25-29
        7.740061879e-01, 7.608358264e-01, 7.474122047e-01, 7.337483168e-01, 7.198575139e-01,  # 30-34
        7.057532072e-01, 6.914491653e-01, 6.769592166e-01, 6.622974277e-01, 6.474781632e-01,  # 35-39
        6.325156689e-01, 6.174246073e-01, 6.022195220e-01, 5.869152546e-01, 5.715266466e-01,  # 40-44
        5.560685992e-01, 5.405561924e-01, 5.250044465e-01, 5.094285011e-01, 4.938435256e-01,  # 45-49
        4.782645702e-01, 4.627067745e-01, 4.471853077e-01, 4.317152202e-01, 4.163115025e-01,  # 50-54
        4.009891748e-01, 3.857631087e-01, 3.706480265e-01, 3.556586802e-01, 3.408096135e-01,  # 55-59
        3.261152208e-01, 3.115897775e-01, 2.972474396e-01, 2.831021249e-01, 2.691675127e-01,  # 60-64
        2.554571927e-01, 2.419844568e-01, 2.287624180e-01, 2.158038765e-01, 2.031214684e-01,  # 65-69
        1.907274723e-01, 1.786339432e-01, 1.668526232e-01, 1.553949714e-01, 1.442720890e-01,  # 70-74
        1.334948093e-01, 1.230735704e-01, 1.130185053e-01, 1.033393815e-01, 9.404560924e-02,  # 75-79
        8.514619619e-02, 7.664980739e-02, 6.856467575e-02, 6.089867279e-02, 5.365923047e-02,  # 80-84
        4.685338214e-02, 4.048774391e-02, 3.456849605e-02, 2.910138294e-02, 2.409172244e-02,  # 85-89
        1.954437420e-02, 1.546375919e-02, 1.185383741e-02, 8.718117140e-03, 6.059643812e-03,  # 90-94
        3.880999284e-03, 2.184299752e-03, 9.711928433e-04, 2.428572043e-04, 2.428540711e-07,  # 95-99
    ],
    np.float32,
)
# fmt: on


@functools.cache
def alphas_cumprod(num_train_timesteps: int = 100) -> np.ndarray:
    """ᾱ_t (float32) of the squaredcos_cap_v2 schedule, as diffusers computes it.

    β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T), 0.999) in float64, cast to float32; α = 1 − β in float32; the cumulative
    product accumulates in float64 as torch's CPU cumprod does (a float32 cumprod differs by up to 1.8e-7).
    For T = 100 this reproduces ``REFERENCE_ALPHAS_CUMPROD`` bit for bit (tested), which is returned.
    """
    if num_train_timesteps == REFERENCE_ALPHAS_CUMPROD.shape[0]:
        return REFERENCE_ALPHAS_CUMPROD
    return _cosine_alphas_cumprod(num_train_timesteps)


def _cosine_alphas_cumprod(n: int) -> np.ndarray:
    def abar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = np.array([min(1 - abar((i + 1) / n) / abar(i / n), 0.999) for i in range(n)], np.float32)
    alphas = np.float32(1.0) - betas
    return np.cumprod(alphas.astype(np.float64)).astype(np.float32)


@functools.cache
def ddim_timesteps(num_train_timesteps: int = 100, num_inference_steps: int = 16) -> np.ndarray:
    """The "leading" spacing of ``set_timesteps``: (arange(S) · (T // S))[::-1], e.g. 90, 84, …, 6, 0."""
    ratio = num_train_timesteps // num_inference_steps
    return (np.arange(num_inference_steps, dtype=np.int64) * ratio)[::-1].copy()


@functools.cache
def ddim_coefficients(num_train_timesteps: int = 100, num_inference_steps: int = 16) -> np.ndarray:
    """(S, 4) float32 per DDIM step: √(1−ᾱ_t), √ᾱ_t, √ᾱ_prev, √(1−ᾱ_prev), computed in float32 like diffusers;
    ᾱ_prev = ᾱ[t − T//S], or 1 past the start (set_alpha_to_one)."""
    ac = alphas_cumprod(num_train_timesteps)
    ts = ddim_timesteps(num_train_timesteps, num_inference_steps)
    ratio = num_train_timesteps // num_inference_steps
    one = np.float32(1.0)
    rows = []
    for t in ts:
        a_t = ac[t]
        a_prev = ac[t - ratio] if t - ratio >= 0 else one
        rows.append([(one - a_t) ** 0.5, a_t**0.5, a_prev**0.5, (one - a_prev) ** 0.5])
    return np.array(rows, np.float32)


def add_noise(cfg: ModelConfig, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε; ``t`` int of shape x0.shape[:k] (broadcast over the trailing dims)."""
    ac = jnp.asarray(alphas_cumprod(cfg.num_train_timesteps))[t]
    extra = (1,) * (x0.ndim - ac.ndim)
    sa, s1 = jnp.sqrt(ac).reshape(ac.shape + extra), jnp.sqrt(1.0 - ac).reshape(ac.shape + extra)
    return sa * x0 + s1 * noise


def ddim_update(x: jax.Array, eps: jax.Array, coef: jax.Array) -> jax.Array:
    """One DDIM step (eta 0, clip_sample to [-1, 1]) with a row of ``ddim_coefficients``.

    ε is not re-derived from the clipped x̂0, as in diffusers; at the last step √ᾱ_prev = 1 and
    √(1−ᾱ_prev) = 0, so the step returns the clipped x̂0.
    """
    x0 = jnp.clip((x - coef[0] * eps) / coef[1], -1.0, 1.0)
    return coef[2] * x0 + coef[3] * eps


def ddim_step(cfg: ModelConfig, x: jax.Array, eps: jax.Array, t: int) -> jax.Array:
    """``scheduler.step(eps, t, x).prev_sample`` for a timestep ``t`` of ``ddim_timesteps``."""
    ts = list(ddim_timesteps(cfg.num_train_timesteps, cfg.num_inference_steps))
    if t not in ts:
        raise ValueError(f"timestep {t} is not one of the DDIM timesteps {ts}")
    coef = ddim_coefficients(cfg.num_train_timesteps, cfg.num_inference_steps)[ts.index(t)]
    return ddim_update(x, eps, jnp.asarray(coef))


# --- training loss -------------------------------------------------------------------------------------


def _decoded(cfg: ModelConfig, batch: dict[str, Any]) -> tuple[jax.Array, jax.Array]:
    """Ground-truth actions and pad mask of the decoded obs steps: (B, T_c, T_a, 21), (B, T_c, T_a)."""
    tc = cfg.decoded_steps
    return jnp.asarray(batch["actions"], jnp.float32)[:, -tc:], jnp.asarray(batch["pad_mask"], bool)[:, -tc:]


def _part_slices(cfg: ModelConfig) -> list[tuple[str, slice]]:
    out, start = [], 0
    for name, dim in cfg.head_parts:
        out.append((name, slice(start, start + dim)))
        start += dim
    return out


def loss_with_noise(
    cfg: ModelConfig,
    params: Params,
    batch: dict[str, Any],
    noise: dict[str, jax.Array],
    timesteps: dict[str, jax.Array],
    *,
    dropout_key: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The reference loss with given ε (per part (B, T_c, T_a, A_p)) and t (per part (B, T_c) int).

    Per part: x_t = add_noise(gt, ε, t), ε̂ = UNet(x_t, t, concat[cond, upstream GT actions]) (teacher
    forcing, end-of-episode pads of 1.0 included, as the reference); per (b, t_o, t_a) the squared error
    is summed over the 21 dims (weighted by ``cfg.loss_weights`` where given), and
    ``loss = T_a · Σ(err ⊙ mask) / Σ mask``. With ``concat_mlp`` only the
    newest step has a condition, so only its chunk enters (the reference's ``loss_on_latest_obs_only``).
    """
    cond = encode(cfg, params, batch["obs"], key=dropout_key)  # (B, T_c, E)
    actions, mask = _decoded(cfg, batch)
    b, tc, ta, _ = actions.shape
    n = b * tc
    cond = cond.reshape(n, -1)
    maskf = mask.astype(jnp.float32)
    denom = jnp.maximum(jnp.sum(maskf), 1.0)  # an all-padded batch gives 0, not NaN
    upstream: list[jax.Array] = []
    total = jnp.zeros((b, tc, ta), jnp.float32)
    metrics = {}
    weights = cfg.action_loss_weights()
    for name, sl in _part_slices(cfg):
        x0 = actions[..., sl].reshape(n, ta, -1)
        eps = jnp.asarray(noise[name], jnp.float32).reshape(n, ta, -1)
        t = jnp.asarray(timesteps[name]).reshape(n)
        pred = unet_apply(
            cfg, params["heads"][name], add_noise(cfg, x0, eps, t), t, global_cond(cond, upstream)
        )
        sq = jnp.square(pred - eps)
        if cfg.loss_weights:  # the reference's sum otherwise, bit for bit
            sq = sq * jnp.asarray(weights[sl])
        err = jnp.sum(sq, axis=-1).reshape(b, tc, ta)
        metrics[f"mse_{name}"] = ta * jnp.sum(err * maskf) / denom
        total = total + err
        upstream.append(x0)
    value = ta * jnp.sum(total * maskf) / denom
    metrics["diffusion_loss"] = value
    return value, metrics


def loss(
    cfg: ModelConfig, params: Params, batch: dict[str, Any], key: jax.Array, *, train: bool = True
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The DDPM ε-prediction loss of a batch (§2 layout); ``train`` enables the GPT's dropout.

    ε ~ N(0, I) and t ~ U{0, …, T−1} are drawn independently per part (as the reference). Metrics:
    ``diffusion_loss`` and ``mse_<part>`` (the parts' shares, summing to the loss).
    """
    b = jnp.shape(batch["actions"])[0]
    tc, ta = cfg.decoded_steps, cfg.action_horizon
    k_drop, k_eps, k_t = jax.random.split(key, 3)
    # One draw each for all parts (each separate PRNG draw costs compile time); columns are independent.
    eps = jax.random.normal(k_eps, (b, tc, ta, sum(d for _, d in cfg.head_parts)), jnp.float32)
    ts = jax.random.randint(k_t, (len(cfg.head_parts), b, tc), 0, cfg.num_train_timesteps)
    noise = {name: eps[..., sl] for name, sl in _part_slices(cfg)}
    timesteps = {name: ts[i] for i, (name, _) in enumerate(cfg.head_parts)}
    return loss_with_noise(cfg, params, batch, noise, timesteps, dropout_key=k_drop if train else None)


# --- sampling ------------------------------------------------------------------------------------------


class SamplerConstants(NamedTuple):
    """The sampler's parameter-only parts, per head: ``networks.film_parts`` at the S DDIM timesteps (the
    timestep MLP and the timestep half of every FiLM, (S, 1, 2C), and the FiLM kernels' condition rows)."""

    films: dict[str, Params]


def sampler_constants(cfg: ModelConfig, params: Params) -> SamplerConstants:
    """The :class:`SamplerConstants` of ``params``: computed once per checkpoint they save 1–2 ms of a ~20 ms
    batch-1 step on the 2-core CPU (``docs/model.md``); the same functions compute them, only earlier."""
    ts = jnp.asarray(ddim_timesteps(cfg.num_train_timesteps, cfg.num_inference_steps), jnp.float32)
    out = {}
    for name, _ in cfg.head_parts:
        p = params["heads"][name]
        out[name] = film_parts(p, unet_time_features(cfg, p, ts)[:, None, :])
    return SamplerConstants(out)


def denoise(
    cfg: ModelConfig,
    params: Params,
    cond: jax.Array,
    noise: dict[str, jax.Array],
    constants: SamplerConstants | None = None,
) -> jax.Array:
    """The autoregressive DDIM sampler from conditioning vectors (N, E) and initial noise per part
    (N, T_a, A_p): each part runs all DDIM steps in one ``lax.scan``; returns (N, T_a, 21). ``constants``:
    precomputed :func:`sampler_constants` (else computed here)."""
    coefs = jnp.asarray(ddim_coefficients(cfg.num_train_timesteps, cfg.num_inference_steps))
    films_of = (sampler_constants(cfg, params) if constants is None else constants).films
    upstream: list[jax.Array] = []
    for name, _ in cfg.head_parts:
        p = params["heads"][name]
        films = films_from_parts(films_of[name], global_cond(cond, upstream)[None])  # leaves (S, N, 2C)

        def step(x: jax.Array, xs: tuple, p: Params = p) -> tuple[jax.Array, None]:
            film, coef = xs
            return ddim_update(x, unet_body(cfg, p, x, film), coef), None

        x, _ = jax.lax.scan(step, jnp.asarray(noise[name], jnp.float32), (films, coefs))
        upstream.append(x)
    return jnp.concatenate(upstream, axis=-1)


def _noise(cfg: ModelConfig, key: jax.Array, batch: int, steps_back: int) -> dict[str, jax.Array]:
    """Initial noise of every part for the obs step ``steps_back`` before the newest (0 = newest)."""
    x = jax.random.normal(jax.random.fold_in(key, steps_back), (batch, cfg.action_horizon, layout.ACTION_DIM))
    return {name: x[..., sl] for name, sl in _part_slices(cfg)}


def _sample_newest(
    cfg: ModelConfig,
    params: Params,
    tokens: jax.Array,
    key: jax.Array,
    constants: SamplerConstants | None = None,
) -> jax.Array:
    """Actions (B, T_a, 21) for the newest step of a (B, T_o, F, E) token window."""
    cond = condition(cfg, params, tokens, newest_only=True)[:, 0]
    return denoise(cfg, params, cond, _noise(cfg, key, cond.shape[0], 0), constants)


sample_from_tokens = jax.jit(_sample_newest, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def sample(cfg: ModelConfig, params: Params, obs: dict[str, jax.Array], key: jax.Array) -> jax.Array:
    """Normalised actions (B, T_a, 21) for the newest step of ``obs`` (B, T_o, …); one compiled program."""
    return _sample_newest(cfg, params, tokenize(cfg, params, obs), key)


@functools.partial(jax.jit, static_argnums=0)
def sample_all_steps(
    cfg: ModelConfig, params: Params, obs: dict[str, jax.Array], key: jax.Array
) -> jax.Array:
    """Actions (B, T_c, T_a, 21) for every decoded obs step (T_c = T_o; 1 for concat_mlp), as the
    reference's validation; the newest slice equals ``sample`` for the same key."""
    cond = encode(cfg, params, obs)
    b, tc, _ = cond.shape
    noises = [_noise(cfg, key, b, tc - 1 - s) for s in range(tc)]
    noise = {name: jnp.stack([nz[name] for nz in noises], axis=1).reshape(b * tc, cfg.action_horizon, -1)
             for name, _ in cfg.head_parts}  # fmt: skip
    out = denoise(cfg, params, cond.reshape(b * tc, -1), noise)
    return out.reshape(b, tc, cfg.action_horizon, -1)


def l1_metrics(
    cfg: ModelConfig, params: Params, batch: dict[str, Any], key: jax.Array
) -> dict[str, jax.Array]:
    """The reference's validation L1 (spec d) in normalised action space over every decoded step:
    per action key ``T_a · Σ(|pred − gt| summed over the key's dims ⊙ mask) / Σ mask``, and their sum.

    Not jitted itself: it reuses the compiled ``sample_all_steps`` (jitting it would compile a second copy
    of the sampler); the rest is a handful of small ops. Jittable inside a caller's program too."""
    actions, mask = _decoded(cfg, batch)
    return chunk_l1(sample_all_steps(cfg, params, batch["obs"], key), actions, mask)


def chunk_l1(pred: jax.Array, actions: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
    """:func:`l1_metrics`' formula for any predicted chunks ``pred`` (…, T_a, 21) against ``actions`` of
    that shape and ``mask`` (…, T_a): per action key ``l1_<key>`` and their sum ``l1`` (every family's
    validation L1, ``brs_jax.train``)."""
    maskf = jnp.asarray(mask, jnp.float32)
    denom = jnp.maximum(jnp.sum(maskf), 1.0)
    ta = pred.shape[-2]
    out = {}
    for k in layout.ACTION_KEYS:
        sl = layout.ACTION_SLICES[k]
        err = jnp.sum(jnp.abs(pred[..., sl] - actions[..., sl]), axis=-1)
        out[f"l1_{k}"] = ta * jnp.sum(err * maskf) / denom
    out["l1"] = sum(out[f"l1_{k}"] for k in layout.ACTION_KEYS)
    return out
