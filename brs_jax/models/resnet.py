"""ResNet-18 image encoder as pure functions, with GroupNorm in place of BatchNorm.

torchvision's ``resnet18`` layout (7×7/2 stem, 3×3/2 max-pool, four stages of two BasicBlocks, global
average pool, classifier), with every BatchNorm replaced by ``GroupNorm(C // 16, C)`` as Chi et al.'s
diffusion policy does (robomimic / diffusion_policy ``replace_bn_with_gn``): no running statistics, so the
model stays a pure function of (params, images) and behaves the same in training and inference. The
classifier is the paper's "512-dimensional output layer" (appendix "Baselines Architectures": the last
classification layer of ResNet-18 replaced for policy learning); ``out_dim=None`` drops it and the pool,
for ACT, which reads the last stage's feature map.

No pretrained weights are reachable from this project's machines, so models train from scratch with
torchvision's init (kaiming-normal fan-out convs, norms 1/0, default Linear). Where a user has torchvision
ResNet-18 weights, :func:`from_torchvision` maps their state_dict (``conv1.weight``,
``layer1.0.conv1.weight``, …, ``fc.*``) onto these params; BatchNorm running statistics are accepted and
dropped (GroupNorm normalises with its own statistics). Params mirror torchvision's module names, so the
mapping is one rule per leaf: conv (out, in, kh, kw) → (kh, kw, in, out), Linear (out, in) → (in, out),
norm weight/bias → scale/bias.

Images are NHWC, uint8 (0–255, divided by 255 as torchvision's ``ToTensor``) or float in [0, 1], any
leading shape; ``imagenet_normalize`` applies torchvision's ImageNet mean/std, which pretrained weights
(and ACT's reference code) expect.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import layout
from brs_jax.convert import ConvertError, strip_prefix
from brs_jax.layers import (
    Params,
    ParamSpec,
    dense,
    group_norm,
    host_rng,
    materialize,
    norm_specs,
    param_shapes,
    torch_dense_specs,
)
from brs_jax.normalize import normalize_image

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# torchvision resnet18 without its classifier (conv + norm affine parameters; BN's buffers not counted).
RESNET18_TRUNK_PARAMS = 11_176_512
_BN_BUFFERS = {"running_mean": 1, "running_var": 1, "num_batches_tracked": 0}  # buffer → ndim


@dataclasses.dataclass(frozen=True)
class ResNetConfig:
    """Static ResNet description; the defaults are ResNet-18 with the paper's 512-d output layer."""

    widths: tuple[int, ...] = (64, 128, 256, 512)  # channels per stage (the stem has widths[0])
    blocks: tuple[int, ...] = (2, 2, 2, 2)  # BasicBlocks per stage
    group_size: int = 16  # GroupNorm(C // group_size, C), diffusion_policy's replace_bn_with_gn
    out_dim: int | None = 512  # output Linear after the average pool; None: feature map only (ACT)
    imagenet_normalize: bool = True

    def __post_init__(self) -> None:
        if not self.widths or len(self.widths) != len(self.blocks):
            raise ValueError(
                f"ResNetConfig.widths={self.widths} and blocks={self.blocks} need the same, non-zero length"
            )
        if min(self.blocks) < 1:
            raise ValueError(f"ResNetConfig.blocks={self.blocks}: every stage needs at least one block")
        for w in self.widths:
            if w < self.group_size or w % self.group_size:
                raise ValueError(
                    f"ResNetConfig.group_size={self.group_size} must divide every width and be ≤ it "
                    f"(widths={self.widths}); GroupNorm needs whole groups"
                )
        if self.out_dim is not None and self.out_dim < 1:
            raise ValueError(f"ResNetConfig.out_dim={self.out_dim}: expected a positive width or None")

    @property
    def feature_dim(self) -> int:
        """Channels of the last stage's feature map."""
        return self.widths[-1]

    @property
    def output_dim(self) -> int:
        """Width of :func:`apply`'s output."""
        return self.feature_dim if self.out_dim is None else self.out_dim


def _stride(stage: int, block: int) -> int:
    return 2 if stage > 0 and block == 0 else 1


def _conv_spec(kh: int, kw: int, c_in: int, c_out: int) -> dict[str, ParamSpec]:
    """Bias-free conv, kernel (kh, kw, in, out), torchvision's kaiming_normal_(mode="fan_out", relu)."""
    return {"kernel": ParamSpec("normal", (kh, kw, c_in, c_out), math.sqrt(2.0 / (c_out * kh * kw)))}


def param_specs(cfg: ResNetConfig) -> dict[str, Any]:
    """Spec tree of every parameter, named after torchvision's modules (``bn*`` hold GroupNorm affines)."""
    w0 = cfg.widths[0]
    specs: dict[str, Any] = {"conv1": _conv_spec(7, 7, 3, w0), "bn1": norm_specs(w0)}
    c_in = w0
    for i, (w, n) in enumerate(zip(cfg.widths, cfg.blocks)):
        stage = {}
        for j in range(n):
            block = {
                "conv1": _conv_spec(3, 3, c_in, w),
                "bn1": norm_specs(w),
                "conv2": _conv_spec(3, 3, w, w),
                "bn2": norm_specs(w),
            }
            if _stride(i, j) != 1 or c_in != w:
                block["downsample"] = {"0": _conv_spec(1, 1, c_in, w), "1": norm_specs(w)}
            stage[str(j)] = block
            c_in = w
        specs[f"layer{i + 1}"] = stage
    if cfg.out_dim is not None:
        specs["fc"] = torch_dense_specs(cfg.feature_dim, cfg.out_dim)
    return specs


@functools.partial(jax.jit, static_argnums=0)
def init(cfg: ResNetConfig, key: jax.Array) -> Params:
    """Fresh params (torchvision's init); deterministic in ``key``."""
    return materialize(param_specs(cfg), key)


def fake_image_obs(
    cameras: tuple[str, ...],
    image_size: tuple[int, int],
    steps: int,
    prop_dim: int,
    batch_size: int,
    key: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """Random image observations (tests, benchmarks): normalised ``prop`` (B, T, prop_dim) and uint8
    images per camera, deterministic in ``key`` (host-side numpy, as ``networks.fake_obs``)."""
    rng = host_rng(key)
    lead = (batch_size, steps)
    obs = {"prop": jnp.asarray(rng.uniform(-1.0, 1.0, (*lead, prop_dim)), jnp.float32)}
    for cam in cameras:
        obs[layout.image_key(cam)] = jnp.asarray(
            rng.integers(0, 256, (*lead, *image_size, 3), dtype=np.uint8)
        )
    return obs


def _conv(p: Params, x: jax.Array, stride: int, padding: int) -> jax.Array:
    pad = ((padding, padding), (padding, padding))
    dims = ("NHWC", "HWIO", "NHWC")
    return jax.lax.conv_general_dilated(x, p["kernel"], (stride, stride), pad, dimension_numbers=dims)


def _norm(cfg: ResNetConfig, p: Params, x: jax.Array) -> jax.Array:
    n, h, w, c = x.shape
    return group_norm(p, x.reshape(n, h * w, c), c // cfg.group_size).reshape(n, h, w, c)


def _block(cfg: ResNetConfig, p: Params, x: jax.Array, stride: int) -> jax.Array:
    h = jax.nn.relu(_norm(cfg, p["bn1"], _conv(p["conv1"], x, stride, 1)))
    h = _norm(cfg, p["bn2"], _conv(p["conv2"], h, 1, 1))
    if "downsample" in p:
        x = _norm(cfg, p["downsample"]["1"], _conv(p["downsample"]["0"], x, stride, 0))
    return jax.nn.relu(h + x)


def feature_map(cfg: ResNetConfig, params: Params, images: jax.Array) -> jax.Array:
    """Images (..., H, W, 3) → the last stage's features (..., ⌈H/32⌉, ⌈W/32⌉, feature_dim) for
    ResNet-18 (each stride-2 layer maps a length L to ⌊(L − 1)/2⌋ + 1)."""
    x = jnp.asarray(normalize_image(images))
    lead, (h, w, c) = x.shape[:-3], x.shape[-3:]
    if c != 3:
        raise ValueError(f"images: expected (..., H, W, 3) RGB, got shape {x.shape}")
    x = x.reshape(-1, h, w, 3)
    if cfg.imagenet_normalize:
        x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
    x = jax.nn.relu(_norm(cfg, params["bn1"], _conv(params["conv1"], x, 2, 3)))
    x = jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))
    )
    for i, n in enumerate(cfg.blocks):
        for j in range(n):
            x = _block(cfg, params[f"layer{i + 1}"][str(j)], x, _stride(i, j))
    return x.reshape(*lead, *x.shape[1:])


def apply(cfg: ResNetConfig, params: Params, images: jax.Array) -> jax.Array:
    """Images (..., H, W, 3) → (..., output_dim): global average pool, then the output Linear if any."""
    pooled = jnp.mean(feature_map(cfg, params, images), axis=(-3, -2))
    return dense(params["fc"], pooled) if cfg.out_dim is not None else pooled


# --- torchvision state_dict → params ------------------------------------------------------------------

_LEAF_TORCH = {"kernel": "weight", "scale": "weight", "bias": "bias"}


def _torch_layout(shape: tuple[int, ...]) -> tuple[int, ...]:
    if len(shape) == 4:  # conv (kh, kw, in, out) → (out, in, kh, kw)
        return (shape[3], shape[2], shape[0], shape[1])
    if len(shape) == 2:  # Linear (in, out) → (out, in)
        return (shape[1], shape[0])
    return shape


def _from_torch(x: np.ndarray) -> np.ndarray:
    if x.ndim == 4:
        return np.ascontiguousarray(np.transpose(x, (2, 3, 1, 0)))
    if x.ndim == 2:
        return np.ascontiguousarray(x.T)
    return x


def _entries(cfg: ResNetConfig) -> dict[str, tuple[tuple[str, ...], tuple[int, ...]]]:
    """torchvision key → (params path, torch shape)."""
    shapes = param_shapes(param_specs(cfg))
    out = {}
    for path, shape in jax.tree_util.tree_flatten_with_path(shapes, is_leaf=lambda x: isinstance(x, tuple))[
        0
    ]:
        names = tuple(k.key for k in path)
        out[".".join((*names[:-1], _LEAF_TORCH[names[-1]]))] = (names, _torch_layout(shape))
    return out


def torchvision_shapes(cfg: ResNetConfig) -> dict[str, tuple[int, ...]]:
    """Key → torch shape of every parameter a state_dict must hold for ``cfg`` (BatchNorm buffers are
    accepted beside them, see :func:`from_torchvision`)."""
    return {k: shape for k, (_, shape) in _entries(cfg).items()}


def from_torchvision(
    cfg: ResNetConfig,
    state_dict: Mapping[str, Any],
    *,
    classifier: Literal["load", "replace"] = "load",
    params: Params | None = None,
    prefix: str = "",
) -> Params:
    """A torchvision ResNet state_dict (numpy arrays, e.g. from ``convert.load_state_dict``) → params.

    ``prefix`` is stripped from the keys that carry it (e.g. ``"backbone."``). BatchNorm layouts
    (``bn1.running_mean``, ``…running_var``, ``…num_batches_tracked``) are accepted and the buffers dropped;
    a GroupNorm model's state_dict loads the same way. ``classifier="load"`` loads ``fc.*`` into the output
    Linear (shapes must match ``cfg.out_dim``); ``"replace"`` ignores the state_dict's ``fc.*`` (e.g.
    ImageNet's 1000-way head, which the paper replaces) and keeps ``params["fc"]`` (a fresh :func:`init`,
    required then when ``cfg`` has an output layer). Raises :class:`~brs_jax.convert.ConvertError` listing
    every missing, unexpected or mis-shaped key with the expected and the given shape.
    """
    if classifier not in ("load", "replace"):
        raise ValueError(f"classifier={classifier!r}: expected 'load' or 'replace'")
    sd = dict(strip_prefix(state_dict, prefix))
    entries = _entries(cfg)
    problems: list[str] = []
    if classifier == "replace":
        for k in [k for k in sd if k.split(".")[0] == "fc"]:
            del sd[k]
        entries = {k: v for k, v in entries.items() if not k.startswith("fc.")}
        if cfg.out_dim is not None and (params is None or "fc" not in params):
            raise ValueError("from_torchvision(classifier='replace') needs params holding the new 'fc'")
    norms = {k.rsplit(".", 1)[0]: shape for k, (path, shape) in entries.items() if path[-1] == "scale"}
    out: dict[str, Any] = {}
    for key, (path, want) in entries.items():
        if key not in sd:
            problems.append(f"missing key {key!r} (expected shape {want})")
            continue
        try:
            arr = np.asarray(sd.pop(key), np.float32)
        except (TypeError, ValueError) as err:
            problems.append(f"key {key!r}: not a numeric array ({err})")
            continue
        if arr.shape != want:
            problems.append(f"key {key!r}: expected shape {want}, got {arr.shape}")
            continue
        node = out
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = jnp.asarray(_from_torch(arr))
    for module, shape in norms.items():
        for buf, ndim in _BN_BUFFERS.items():
            key = f"{module}.{buf}"
            if key in sd:
                got = np.shape(sd.pop(key))
                if got != shape[:ndim]:
                    problems.append(f"key {key!r}: expected shape {shape[:ndim]}, got {got}")
    problems += [f"unexpected key {k!r} (shape {np.shape(v)})" for k, v in sd.items()]
    if problems:
        hint = (
            "\n(the classifier does not fit: classifier='replace' keeps a fresh output layer instead)"
            if any("'fc." in p for p in problems)
            else ""
        )
        raise ConvertError(
            f"state dict does not match a torchvision ResNet for {cfg} ({len(problems)} problem(s)):\n  "
            + "\n  ".join(problems)
            + hint
        )
    if classifier == "replace" and cfg.out_dim is not None:
        out["fc"] = params["fc"]
    return out
