"""The policy-head interface: one set of pure functions per model family, picked by the config's type.

Training, evaluation and the server need the same five things of every family, whatever it decodes with
(the DDIM sampler of WB-VIMA and RGB-DP, ACT's single forward pass):

* ``init(cfg, key) -> params``
* ``loss(cfg, params, batch, key, *, train=True) -> (scalar, metrics)`` (``docs/architecture.md`` §2 batch)
* ``act(cfg, params, obs, key) -> (B, T_a, 21)`` normalised actions for the newest step of ``obs``
  (jitted, ``cfg`` static; ACT's chunk has ``chunk_size`` actions and ignores the key)
* ``fake_obs(cfg, B, key)`` / ``fake_batch(cfg, B, key)`` test inputs
* ``weight_decay_mask(params)`` the optax mask of the family's decayed parameters

so the callers dispatch once, ``policy_head(cfg)``, and no family's special case reaches the sampler.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from brs_jax import diffusion, networks
from brs_jax.models import act, rgb_dp

# Any family's config: the type names the family (``policy_head``); bundles store it with ``family``.
PolicyConfig = networks.ModelConfig | rgb_dp.RGBDPConfig | act.ACTConfig


@dataclasses.dataclass(frozen=True)
class PolicyHead:
    """A model family's functions (module docstring)."""

    family: str
    init: Callable[..., Any]
    loss: Callable[..., Any]
    act: Callable[..., Any]
    fake_obs: Callable[..., Any]
    fake_batch: Callable[..., Any]
    weight_decay_mask: Callable[..., Any]


HEADS: dict[type, PolicyHead] = {
    networks.ModelConfig: PolicyHead(
        "wbvima",
        networks.init,
        diffusion.loss,
        diffusion.sample,
        networks.fake_obs,
        networks.fake_batch,
        networks.weight_decay_mask,
    ),
    rgb_dp.RGBDPConfig: PolicyHead(
        "rgb_dp",
        rgb_dp.init,
        rgb_dp.loss,
        rgb_dp.sample,
        rgb_dp.fake_obs,
        rgb_dp.fake_batch,
        rgb_dp.weight_decay_mask,
    ),
    act.ACTConfig: PolicyHead(
        "act", act.init, act.loss, act.act, act.fake_obs, act.fake_batch, act.weight_decay_mask
    ),
}


def policy_head(cfg: Any) -> PolicyHead:
    """The functions of ``cfg``'s family (``ModelConfig`` → WB-VIMA and its variants, ``RGBDPConfig``,
    ``ACTConfig``)."""
    head = HEADS.get(type(cfg))
    if head is None:
        known = ", ".join(t.__name__ for t in HEADS)
        raise TypeError(f"no policy head for a {type(cfg).__name__} config; expected one of {known}")
    return head


def config_class(family: str) -> type:
    """The config type of a family name (``PolicyHead.family``), e.g. to restore a config stored as JSON
    next to its family."""
    for cls, head in HEADS.items():
        if head.family == family:
            return cls
    raise ValueError(f"unknown model family {family!r}; expected one of {[h.family for h in HEADS.values()]}")
