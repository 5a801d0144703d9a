"""RGB-DP: the image diffusion policy of the paper's main comparison, as pure functions.

The paper's appendix ("Baselines Architectures"): "RGB-DP is similar to DP3 but uses a pre-trained ResNet-18
as the vision encoder. The last classification layer is replaced with a 512-dimensional output layer".
DP3 there = the proprioception MLP, a fusion MLP with two hidden layers of 512 over the concatenated
features, and one UNet denoising the flattened 21-DoF action chunk. So per observation step: one ResNet-18
(``resnet.py``: GroupNorm as Chi et al., 512-d output layer) per camera — separate weights per camera, as
diffusion_policy's default (``share_rgb_model=False``) — and the proprio MLP; the T_o steps' features are
concatenated, the fusion MLP gives the condition of the newest step, and a flat conditional UNet-1D
(``networks.unet_*``) is trained with the DDPM loss and sampled with DDIM (``diffusion.add_noise``,
``diffusion.denoise``), exactly as brs-jax's DP3 variant (``ModelConfig(obs_fusion="concat_mlp",
action_decoding="flat")``): the loss covers the newest step's chunk only.

The appendix names no camera; the default is the R1's three ZED cameras, the ones the point cloud of
WB-VIMA and DP3 is fused from. Pretrained weights are not reachable here: the encoders train from scratch
(``resnet.from_torchvision`` loads torchvision weights where a user has them).

Observations (``docs/architecture.md`` §2 plus images): ``prop`` (B, T_o, 21) normalised, and per camera
``image/<camera>`` (B, T_o, H, W, 3), uint8 or float in [0, 1] (``image_key``). Batches add ``actions``
(B, T_o, T_a, 21) and ``pad_mask`` (B, T_o, T_a) as for WB-VIMA.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from brs_jax import diffusion, layers, layout, networks
from brs_jax.layers import Params
from brs_jax.layout import image_key
from brs_jax.models import resnet
from brs_jax.models.resnet import ResNetConfig
from brs_jax.networks import ModelConfig
from brs_jax.normalize import normalize_image


@dataclasses.dataclass(frozen=True)
class RGBDPConfig:
    """Static RGB-DP description: the paper's appendix, with brs-jax's DP3 values (the released code's
    proprio MLP depth 2 and UNet kernel 5 / 8 groups / step embedding 128, ``configs/wbvima.py``) where it
    says "same as DP3"."""

    cameras: tuple[str, ...] = layout.CAMERAS
    image_size: tuple[int, int] = (224, 224)  # (H, W) of fake_obs; the encoders take any size ≥ 32
    obs_window: int = layout.OBS_WINDOW  # T_o
    action_horizon: int = layout.ACTION_HORIZON  # T_a
    prop_dim: int = layout.PROP_DIM
    # Proprio parts not read (layout.prop_keep), as ModelConfig.prop_exclude.
    prop_exclude: tuple[str, ...] = ()
    # ResNet-18, GroupNorm, the paper's 512-d output layer
    resnet: ResNetConfig = dataclasses.field(default_factory=ResNetConfig)
    prop_hidden_dim: int = 256
    prop_hidden_depth: int = 2
    prop_out_dim: int = 256
    fusion_hidden_dims: tuple[int, ...] = (512, 512)
    cond_dim: int = 256  # the fusion MLP's output: the UNet's global condition
    diffusion_step_embed_dim: int = 128
    unet_down_dims: tuple[int, ...] = (64, 128)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    num_train_timesteps: int = 100
    num_inference_steps: int = 16

    def __post_init__(self) -> None:
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"RGBDPConfig.cameras={self.cameras}: expected distinct camera names")
        if self.resnet.out_dim is None:
            raise ValueError("RGBDPConfig.resnet.out_dim is None: RGB-DP needs the ResNet's output layer")
        layout.prop_keep(self.prop_exclude, "RGBDPConfig.prop_exclude")
        if min(self.image_size) < 1 or self.obs_window < 1:
            raise ValueError(f"RGBDPConfig: image_size={self.image_size}, obs_window={self.obs_window}")
        _ = self.diffusion  # ModelConfig validates the UNet and scheduler fields

    @property
    def diffusion(self) -> ModelConfig:
        """The flat-decoding ``ModelConfig`` whose UNet and scheduler fields are this config's: what
        ``networks.unet_*`` and ``diffusion.denoise`` / ``sampler_constants`` read."""
        return ModelConfig(
            obs_window=self.obs_window,
            action_horizon=self.action_horizon,
            prop_dim=self.prop_dim,
            obs_modality="goal",  # no PointNet; only the shape fields and the UNet are read from it
            obs_fusion="concat_mlp",
            action_decoding="flat",
            embed_dim=self.cond_dim,
            diffusion_step_embed_dim=self.diffusion_step_embed_dim,
            unet_down_dims=self.unet_down_dims,
            unet_kernel_size=self.unet_kernel_size,
            unet_n_groups=self.unet_n_groups,
            num_train_timesteps=self.num_train_timesteps,
            num_inference_steps=self.num_inference_steps,
        )

    @property
    def step_feature_dim(self) -> int:
        """Features of one observation step: proprio MLP output and one ResNet output per camera."""
        return self.prop_out_dim + len(self.cameras) * self.resnet.output_dim


def param_specs(cfg: RGBDPConfig) -> dict[str, Any]:
    prop = [cfg.prop_dim] + [cfg.prop_hidden_dim] * cfg.prop_hidden_depth + [cfg.prop_out_dim]
    fusion = [cfg.obs_window * cfg.step_feature_dim, *cfg.fusion_hidden_dims, cfg.cond_dim]
    return {
        "encoders": {cam: resnet.param_specs(cfg.resnet) for cam in cfg.cameras},
        "prop_mlp": layers.mlp_specs(prop, math.sqrt(2.0)),
        "fusion_mlp": layers.mlp_specs(fusion, math.sqrt(2.0)),
        "heads": {"flat": networks.unet_specs(cfg.diffusion, layout.ACTION_DIM, cfg.cond_dim)},
    }


@functools.partial(jax.jit, static_argnums=0)
def init(cfg: RGBDPConfig, key: jax.Array) -> Params:
    """Fresh params: torchvision's ResNet init, the proprio/fusion MLPs' orthogonal √2, the UNet's torch
    defaults (as brs-jax's DP3)."""
    return layers.materialize(param_specs(cfg), key)


def _images(cfg: RGBDPConfig, obs: dict[str, Any], cam: str) -> jax.Array:
    key = image_key(cam)
    if key not in obs:
        raise KeyError(
            f"observation key {key!r} missing (RGBDPConfig.cameras={cfg.cameras}; got {sorted(obs)})"
        )
    return normalize_image(obs[key], key)


def encode(cfg: RGBDPConfig, params: Params, obs: dict[str, Any]) -> jax.Array:
    """Observations (B, T_o, …) → the UNet's global condition (B, cond_dim) for the newest step."""
    prop = jnp.asarray(obs["prop"], jnp.float32)
    b, t = prop.shape[:2]
    if t != cfg.obs_window:
        raise ValueError(f"obs['prop'] has {t} steps; RGBDPConfig.obs_window={cfg.obs_window}")
    if cfg.prop_exclude:
        prop = prop * layout.prop_keep(cfg.prop_exclude, "RGBDPConfig.prop_exclude")
    feats = [layers.mlp_apply(params["prop_mlp"], prop, output_activation=True)]
    for cam in cfg.cameras:
        feats.append(resnet.apply(cfg.resnet, params["encoders"][cam], _images(cfg, obs, cam)))
    fused = jnp.concatenate(feats, axis=-1).reshape(b, t * cfg.step_feature_dim)
    return layers.mlp_apply(params["fusion_mlp"], fused, output_activation=False)


def loss_with_noise(
    cfg: RGBDPConfig, params: Params, batch: dict[str, Any], noise: jax.Array, timesteps: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """DDPM ε-prediction loss of the newest step's chunk with given ε (B, T_a, 21) and t (B,) int:
    ``T_a · Σ(Σ_21 (ε̂ − ε)² ⊙ mask) / Σ mask``, the normalisation of ``diffusion.loss_with_noise``."""
    dcfg = cfg.diffusion
    cond = encode(cfg, params, batch["obs"])
    x0 = jnp.asarray(batch["actions"], jnp.float32)[:, -1]
    maskf = jnp.asarray(batch["pad_mask"], bool)[:, -1].astype(jnp.float32)
    x_t = diffusion.add_noise(dcfg, x0, noise, timesteps)
    pred = networks.unet_apply(dcfg, params["heads"]["flat"], x_t, timesteps, cond)
    err = jnp.sum(jnp.square(pred - noise), axis=-1)
    value = cfg.action_horizon * jnp.sum(err * maskf) / jnp.maximum(jnp.sum(maskf), 1.0)
    return value, {"diffusion_loss": value}


def loss(
    cfg: RGBDPConfig, params: Params, batch: dict[str, Any], key: jax.Array, *, train: bool = True
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss with ε ~ N(0, I) and t ~ U{0, …, T−1}; ``train`` is accepted for the policy-head
    interface (RGB-DP has no dropout)."""
    del train
    b = jnp.shape(batch["actions"])[0]
    k_eps, k_t = jax.random.split(key)
    eps = jax.random.normal(k_eps, (b, cfg.action_horizon, layout.ACTION_DIM), jnp.float32)
    t = jax.random.randint(k_t, (b,), 0, cfg.num_train_timesteps)
    return loss_with_noise(cfg, params, batch, eps, t)


@functools.partial(jax.jit, static_argnums=0)
def sample(cfg: RGBDPConfig, params: Params, obs: dict[str, Any], key: jax.Array) -> jax.Array:
    """Normalised actions (B, T_a, 21) of the newest step: the DDIM sampler of ``diffusion.denoise``; one
    program."""
    cond = encode(cfg, params, obs)
    x = jax.random.normal(key, (cond.shape[0], cfg.action_horizon, layout.ACTION_DIM), jnp.float32)
    return diffusion.denoise(cfg.diffusion, params, cond, {"flat": x})


def weight_decay_mask(params: Params) -> Params:
    """No decayed parameter, as brs-jax's DP3 (the reference decays only the GPT, which RGB-DP lacks)."""
    return jax.tree.map(lambda _: False, params)


def fake_obs(cfg: RGBDPConfig, batch_size: int, key: jax.Array | None = None) -> dict[str, jax.Array]:
    """Random observations (tests, benchmarks), deterministic in ``key``: uint8 images, normalised prop."""
    return resnet.fake_image_obs(cfg.cameras, cfg.image_size, cfg.obs_window, cfg.prop_dim, batch_size, key)


def fake_batch(cfg: RGBDPConfig, batch_size: int, key: jax.Array | None = None) -> dict[str, Any]:
    """A random training batch: ``networks.fake_batch``'s actions and pad mask, these observations."""
    batch = networks.fake_batch(cfg.diffusion, batch_size, key)
    return {**batch, "obs": fake_obs(cfg, batch_size, key)}
