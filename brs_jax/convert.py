"""Reference ``WBVIMAPolicy`` state_dict ↔ brs-jax params, so existing BRS checkpoints run here.

Every key and shape of the reference (``wbvima_spec.md`` f and Appendix A) maps to one leaf of the params
tree with one of four layout rules: torch ``nn.Linear`` weights (out, in) are transposed to (in, out); HF
``Conv1D`` weights of the GPT are already (in, out) and copied, as are embeddings and norms; ``Conv1d``
weights (out, in, k) become (k, in, out); ``ConvTranspose1d`` weights (in, out, k) become (k, in, out). The
round trip is exact (a transpose moves bits, it does not change them).

Buffers are handled deliberately: ``transformer.lm.position_ids`` (persistent, int64 arange) is accepted
when it is the arange and written back on export; the ``transformer.lm.h.<i>.attn.bias`` causal masks that
older transformers versions stored are accepted when they are the lower-triangular mask (the model here
applies the same mask) and dropped. A missing, unexpected or mis-shaped key raises :class:`ConvertError`
naming every such key with both shapes.

The core works on plain dicts of numpy arrays. ``load_state_dict`` reads ``.npz`` without torch and
Lightning ``.ckpt`` / ``.pth`` files when torch is installed (``pip install 'brs-jax[torch]'``); the
``policy.`` prefix of Lightning checkpoints is stripped. Bundles (params + config + normalisation) are
``brs_jax.checkpoint``'s business; ``python -m brs_jax.convert --help`` inspects and re-saves state dicts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from brs_jax.atomic import atomic_path
from brs_jax.layers import Params, param_shapes
from brs_jax.networks import ModelConfig, param_specs

LIGHTNING_PREFIX = "policy."
_GPT = "transformer.lm"
_BLOCK_TORCH = {  # torch sub-key of a GPT block → (params name, leaf, layout rule)
    "attn.c_attn.weight": ("attn_qkv", "kernel", "copy"),
    "attn.c_attn.bias": ("attn_qkv", "bias", "copy"),
    "attn.c_proj.weight": ("attn_out", "kernel", "copy"),
    "attn.c_proj.bias": ("attn_out", "bias", "copy"),
    "ln_1.weight": ("ln_1", "scale", "copy"),
    "ln_1.bias": ("ln_1", "bias", "copy"),
    "mlp.c_fc.weight": ("mlp_fc", "kernel", "copy"),
    "mlp.c_fc.bias": ("mlp_fc", "bias", "copy"),
    "mlp.c_proj.weight": ("mlp_out", "kernel", "copy"),
    "mlp.c_proj.bias": ("mlp_out", "bias", "copy"),
    "mlp.gated_layer.weight": ("mlp_gate", "kernel", "linear"),
    "ln_2.weight": ("ln_2", "scale", "copy"),
    "ln_2.bias": ("ln_2", "bias", "copy"),
}


class ConvertError(ValueError):
    """A state dict that does not match the expected reference layout."""


@dataclasses.dataclass(frozen=True)
class _Entry:
    key: str  # torch state_dict key (without the Lightning prefix)
    path: tuple[str, ...]  # leaf path in the params tree
    rule: str  # "copy" | "linear" | "conv" | "conv_transpose"


def _to_torch_array(rule: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    if rule == "conv":
        return np.ascontiguousarray(np.transpose(x, (2, 1, 0)))  # (k, in, out) → (out, in, k)
    if rule == "conv_transpose":
        return np.ascontiguousarray(np.transpose(x, (1, 2, 0)))  # (k, in, out) → (in, out, k)
    if rule == "linear":
        return np.ascontiguousarray(x.T)
    return x


def _from_torch_array(rule: str, x: np.ndarray) -> np.ndarray:
    if rule == "conv":
        return np.ascontiguousarray(np.transpose(x, (2, 1, 0)))  # (out, in, k) → (k, in, out)
    if rule == "conv_transpose":
        return np.ascontiguousarray(np.transpose(x, (2, 0, 1)))  # (in, out, k) → (k, in, out)
    if rule == "linear":
        return np.ascontiguousarray(x.T)
    return x


def _check_reference_variant(cfg: ModelConfig) -> None:
    if (cfg.obs_modality, cfg.obs_fusion, cfg.action_decoding) != (
        "pointcloud",
        "attention",
        "autoregressive",
    ):
        raise ConvertError(
            "only the reference WB-VIMA architecture (obs_modality='pointcloud', obs_fusion='attention', "
            "action_decoding='autoregressive') has a torch state_dict layout; got "
            f"{cfg.obs_modality!r}, {cfg.obs_fusion!r}, {cfg.action_decoding!r}"
        )


def _res_entries(prefix: str, path: tuple[str, ...], block: Mapping[str, Any]) -> list[_Entry]:
    out = []
    for i in range(2):
        out += [
            _Entry(f"{prefix}.blocks.{i}.block.0.weight", (*path, f"conv_{i}", "kernel"), "conv"),
            _Entry(f"{prefix}.blocks.{i}.block.0.bias", (*path, f"conv_{i}", "bias"), "copy"),
            _Entry(f"{prefix}.blocks.{i}.block.1.weight", (*path, f"norm_{i}", "scale"), "copy"),
            _Entry(f"{prefix}.blocks.{i}.block.1.bias", (*path, f"norm_{i}", "bias"), "copy"),
        ]
    out += [
        _Entry(f"{prefix}.cond_encoder.1.weight", (*path, "film", "kernel"), "linear"),
        _Entry(f"{prefix}.cond_encoder.1.bias", (*path, "film", "bias"), "copy"),
    ]
    if "residual" in block:
        out += [
            _Entry(f"{prefix}.residual_conv.weight", (*path, "residual", "kernel"), "conv"),
            _Entry(f"{prefix}.residual_conv.bias", (*path, "residual", "bias"), "copy"),
        ]
    return out


def _unet_entries(prefix: str, path: tuple[str, ...], unet: Mapping[str, Any]) -> list[_Entry]:
    # Registration order of diffusion_policy's ConditionalUnet1D: mid, step encoder, up, down, final.
    out = []
    for j in range(2):
        out += _res_entries(f"{prefix}.mid_modules.{j}", (*path, "mid", f"res_{j}"), unet["mid"][f"res_{j}"])
    for j, torch_idx in enumerate((1, 3)):
        for leaf, rule in (("weight", "linear"), ("bias", "copy")):
            out.append(
                _Entry(
                    f"{prefix}.diffusion_step_encoder.{torch_idx}.{leaf}",
                    (*path, "time_mlp", f"linear_{j}", "kernel" if leaf == "weight" else "bias"),
                    rule,
                )
            )
    for kind, sample_name, conv_rule in (
        ("up", "upsample", "conv_transpose"),
        ("down", "downsample", "conv"),
    ):
        levels = sorted((k for k in unet if k.startswith(f"{kind}_")), key=lambda s: int(s.split("_")[1]))
        for level in levels:
            i = int(level.split("_")[1])
            for j in range(2):
                out += _res_entries(
                    f"{prefix}.{kind}_modules.{i}.{j}", (*path, level, f"res_{j}"), unet[level][f"res_{j}"]
                )
            if sample_name in unet[level]:
                out += [
                    _Entry(f"{prefix}.{kind}_modules.{i}.2.conv.weight", (*path, level, sample_name, "kernel"), conv_rule),
                    _Entry(f"{prefix}.{kind}_modules.{i}.2.conv.bias", (*path, level, sample_name, "bias"), "copy"),
                ]  # fmt: skip
    out += [
        _Entry(f"{prefix}.final_conv.0.block.0.weight", (*path, "final", "conv", "kernel"), "conv"),
        _Entry(f"{prefix}.final_conv.0.block.0.bias", (*path, "final", "conv", "bias"), "copy"),
        _Entry(f"{prefix}.final_conv.0.block.1.weight", (*path, "final", "norm", "scale"), "copy"),
        _Entry(f"{prefix}.final_conv.0.block.1.bias", (*path, "final", "norm", "bias"), "copy"),
        _Entry(f"{prefix}.final_conv.1.weight", (*path, "out", "kernel"), "conv"),
        _Entry(f"{prefix}.final_conv.1.bias", (*path, "out", "bias"), "copy"),
    ]
    return out


def _mlp_entries(prefix: str, path: tuple[str, ...], n_layers: int) -> list[_Entry]:
    out = []
    for i in range(n_layers):  # build_mlp puts Linear, norm placeholder, activation: Linears at 0, 3, 6, …
        out += [
            _Entry(f"{prefix}.{3 * i}.weight", (*path, f"linear_{i}", "kernel"), "linear"),
            _Entry(f"{prefix}.{3 * i}.bias", (*path, f"linear_{i}", "bias"), "copy"),
        ]
    return out


def _template(cfg: ModelConfig) -> Params:
    """Every param's shape, as a tree of ShapeDtypeStructs (no compute)."""
    return jax.tree.map(
        lambda s: jax.ShapeDtypeStruct(s, np.float32),
        param_shapes(param_specs(cfg)),
        is_leaf=lambda x: isinstance(x, tuple),
    )


def _entries(cfg: ModelConfig, template: Params) -> list[_Entry]:
    """Every parameter of the reference state_dict in its order (Appendix A), position_ids excluded."""
    _check_reference_variant(cfg)
    out = _mlp_entries(
        "obs_tokenizer._extractors.proprioception.layers", ("prop_mlp",), len(template["prop_mlp"])
    )
    out += _mlp_entries(
        "obs_tokenizer._extractors.pointcloud.pointnet._mlp", ("pointnet",), len(template["pointnet"])
    )
    out.append(_Entry(f"{_GPT}.positions_embed.weight", ("transformer", "pos_embed"), "copy"))
    for i in range(cfg.n_layer):
        for sub, (name, leaf, rule) in _BLOCK_TORCH.items():
            out.append(_Entry(f"{_GPT}.h.{i}.{sub}", ("transformer", f"block_{i}", name, leaf), rule))
    for name, _ in cfg.head_parts:
        out += _unet_entries(f"action_decoder.models.{name}", ("heads", name), template["heads"][name])
    return out


def _leaf(tree: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    for p in path:
        tree = tree[p]
    return tree


def _torch_shape(rule: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    if rule == "linear":
        return tuple(reversed(shape))
    if rule == "conv":
        return (shape[2], shape[1], shape[0])
    if rule == "conv_transpose":
        return (shape[1], shape[2], shape[0])
    return tuple(shape)


def expected_torch_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Key → shape of the reference state_dict for ``cfg``, in the reference's order (buffer included)."""
    template = _template(cfg)
    out: dict[str, tuple[int, ...]] = {}
    for e in _entries(cfg, template):
        if e.key == f"{_GPT}.positions_embed.weight":
            out[f"{_GPT}.position_ids"] = (cfg.n_positions,)
        out[e.key] = _torch_shape(e.rule, tuple(_leaf(template, e.path).shape))
    return out


def strip_prefix(state_dict: Mapping[str, Any], prefix: str = LIGHTNING_PREFIX) -> dict[str, Any]:
    """Drop ``prefix`` from the keys that carry it (Lightning saves ``policy.<key>``)."""
    return {(k[len(prefix) :] if prefix and k.startswith(prefix) else k): v for k, v in state_dict.items()}


def _check_buffers(cfg: ModelConfig, sd: dict[str, np.ndarray], problems: list[str]) -> None:
    key = f"{_GPT}.position_ids"
    if key in sd:
        ids = np.asarray(sd.pop(key))
        if ids.shape != (cfg.n_positions,):
            problems.append(f"key {key!r}: expected shape {(cfg.n_positions,)}, got {ids.shape}")
        elif not np.array_equal(ids, np.arange(cfg.n_positions)):
            problems.append(f"key {key!r}: expected arange({cfg.n_positions}), got other values")
    for i in range(cfg.n_layer):
        key = f"{_GPT}.h.{i}.attn.bias"  # persistent in older transformers; the model applies the same mask
        if key in sd:
            mask = np.asarray(sd.pop(key))
            n = cfg.n_positions
            if mask.shape != (1, 1, n, n):
                problems.append(f"key {key!r}: expected shape {(1, 1, n, n)}, got {mask.shape}")
            elif not np.array_equal(mask.reshape(n, n) != 0, np.tril(np.ones((n, n), bool))):
                problems.append(f"key {key!r}: not the causal lower-triangular mask this model applies")


def from_torch_state_dict(
    cfg: ModelConfig, state_dict: Mapping[str, Any], *, prefix: str = LIGHTNING_PREFIX
) -> Params:
    """Reference state_dict (numpy arrays or anything ``np.asarray`` takes) → params for ``cfg``.

    Raises :class:`ConvertError` listing every missing, unexpected or mis-shaped key with both shapes.
    """
    template = _template(cfg)
    entries = _entries(cfg, template)
    sd = strip_prefix(state_dict, prefix)
    problems: list[str] = []
    _check_buffers(cfg, sd, problems)
    params: dict[str, Any] = {}
    for e in entries:
        want = _torch_shape(e.rule, tuple(_leaf(template, e.path).shape))
        if e.key not in sd:
            problems.append(f"missing key {e.key!r} (expected shape {want})")
            continue
        arr = np.asarray(sd.pop(e.key))
        if tuple(arr.shape) != want:
            problems.append(f"key {e.key!r}: expected shape {want}, got {tuple(arr.shape)}")
            continue
        node = params
        for p in e.path[:-1]:
            node = node.setdefault(p, {})
        node[e.path[-1]] = _from_torch_array(e.rule, arr.astype(np.float32, copy=False))
    problems += [f"unexpected key {k!r} (shape {tuple(np.shape(v))})" for k, v in sd.items()]
    if problems:
        raise ConvertError(
            f"state dict does not match the reference WBVIMAPolicy for this ModelConfig "
            f"({len(problems)} problem(s)):\n  " + "\n  ".join(problems)
        )
    return params


def to_torch_state_dict(cfg: ModelConfig, params: Params, *, prefix: str = "") -> dict[str, np.ndarray]:
    """Params → the reference state_dict (numpy, reference key order, ``position_ids`` included), loadable
    with ``policy.load_state_dict(..., strict=True)`` after ``torch.from_numpy``."""
    template = _template(cfg)
    out: dict[str, np.ndarray] = {}
    problems = []
    for e in _entries(cfg, template):
        if e.key == f"{_GPT}.positions_embed.weight":
            out[prefix + f"{_GPT}.position_ids"] = np.arange(cfg.n_positions, dtype=np.int64)
        want = tuple(_leaf(template, e.path).shape)
        try:
            arr = np.asarray(_leaf(params, e.path))
        except (KeyError, TypeError):
            problems.append(f"params lack {'/'.join(e.path)} (expected shape {want})")
            continue
        if arr.shape != want:
            problems.append(f"params {'/'.join(e.path)}: expected shape {want}, got {arr.shape}")
            continue
        out[prefix + e.key] = _to_torch_array(e.rule, arr)
    if problems:
        raise ConvertError("params do not match the ModelConfig:\n  " + "\n  ".join(problems))
    return out


def infer_model_config(state_dict: Mapping[str, Any], **overrides: Any) -> ModelConfig:
    """The ModelConfig a reference state_dict was built with, read from its shapes.

    ``n_head``, ``unet_n_groups`` and ``dropout`` leave no trace in the shapes: they keep the released
    defaults unless given in ``overrides``.
    """
    sd = strip_prefix(state_dict)

    def shape(key: str) -> tuple[int, ...]:
        if key not in sd:
            raise ConvertError(f"cannot infer the config: missing key {key!r}")
        return tuple(np.shape(sd[key]))

    def count(prefix: str, step: int = 1) -> int:
        n = 0
        while f"{prefix}.{n * step}.weight" in sd:
            n += 1
        return n

    prop = "obs_tokenizer._extractors.proprioception.layers"
    pcd = "obs_tokenizer._extractors.pointcloud.pointnet._mlp"
    n_pos, embed = shape(f"{_GPT}.positions_embed.weight")
    n_layer = 0
    while f"{_GPT}.h.{n_layer}.attn.c_attn.weight" in sd:
        n_layer += 1
    unet = "action_decoder.models.torso"
    down, i = [], 0
    while f"{unet}.down_modules.{i}.0.blocks.0.block.0.weight" in sd:
        down.append(shape(f"{unet}.down_modules.{i}.0.blocks.0.block.0.weight")[0])
        i += 1
    kernel = shape(f"{unet}.down_modules.0.0.blocks.0.block.0.weight")[2]
    dsed = shape(f"{unet}.diffusion_step_encoder.1.weight")[1]
    torso_cond = shape(f"{unet}.mid_modules.0.cond_encoder.1.weight")[1]
    horizon, rem = divmod(torso_cond - dsed - embed, 3)  # torso is conditioned on the base chunk (T_a × 3)
    if rem or horizon <= 0:
        raise ConvertError(f"cannot infer action_horizon from {unet} cond width {torso_cond}")
    values: dict[str, Any] = {
        "prop_dim": shape(f"{prop}.0.weight")[1],
        "prop_hidden_dim": shape(f"{prop}.0.weight")[0],
        "prop_hidden_depth": count(prop, 3) - 1,
        "use_color": shape(f"{pcd}.0.weight")[1] == 6,
        "pointnet_hidden_dim": shape(f"{pcd}.0.weight")[0],
        "pointnet_hidden_depth": count(pcd, 3) - 1,
        "embed_dim": embed,
        "n_positions": n_pos,
        "n_layer": n_layer,
        "diffusion_step_embed_dim": dsed,
        "unet_down_dims": tuple(down),
        "unet_kernel_size": kernel,
        "action_horizon": horizon,
    }
    values.update(overrides)
    return ModelConfig(**values)


# --- files ---------------------------------------------------------------------------------------------


def _import_torch(path: Path) -> Any:
    try:
        import torch
    except ImportError as e:
        raise ConvertError(
            f"{path}: reading a PyTorch checkpoint needs torch (pip install 'brs-jax[torch]'); or, where torch "
            'is installed, save its tensors as .npz: python -c "import sys, numpy, torch; '
            "c = torch.load(sys.argv[1], map_location='cpu'); c = c.get('state_dict', c); "
            'numpy.savez(sys.argv[2], **{k: v.numpy() for k, v in c.items()})" IN.ckpt OUT.npz'
        ) from e
    return torch


def load_state_dict(path: str | os.PathLike, *, trust_pickle: bool = False) -> dict[str, np.ndarray]:
    """Read a state dict: ``.npz`` (no torch needed) or a torch ``.ckpt``/``.pth``/``.pt`` (Lightning
    checkpoints: their ``state_dict``). Keys are returned as stored (``policy.`` prefix included).

    Torch files are opened with ``weights_only=True``; Lightning checkpoints that pickle other objects
    need ``trust_pickle=True`` (only for files you trust: unpickling can run code).
    """
    path = Path(path)
    if not path.is_file():
        raise ConvertError(f"{path}: no such file")
    if path.suffix == ".npz":
        return _numeric(path, _load_npz(path))
    if path.suffix not in (".ckpt", ".pth", ".pt"):
        raise ConvertError(f"{path}: unknown state-dict format {path.suffix!r}; use .npz, .ckpt, .pth or .pt")
    torch = _import_torch(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as e:
        hint = (
            "" if trust_pickle else " (if you trust the file, retry with trust_pickle=True / --trust-pickle)"
        )
        raise ConvertError(f"{path}: cannot read the torch checkpoint: {e}{hint}") from e
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise ConvertError(f"{path}: expected a state dict (a mapping of tensors), got {type(obj).__name__}")
    return _numeric(
        path, {k: v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v) for k, v in obj.items()}
    )


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz``, never unpickling; anything unreadable is a :class:`ConvertError`."""
    try:
        f = np.load(path, allow_pickle=False)
    except ValueError:  # numpy's answer to a pickle and to bytes it cannot recognise
        raise ConvertError(
            f"{path}: not an .npz archive (neither a zip of arrays nor .npy: numpy could only unpickle it, "
            "which is never done here since unpickling can run code); save the tensors with numpy.savez"
        ) from None
    except Exception as e:  # a damaged zip (BadZipFile, zlib.error, EOFError, OSError, ...)
        raise ConvertError(f"{path}: cannot read the .npz archive ({type(e).__name__}: {e})") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ConvertError(f"{path}: expected an .npz archive of named arrays, got a single .npy array")
    out = {}
    with f:
        for k in f.files:
            try:
                out[k] = f[k]
            except ValueError as e:  # an object array: it would need unpickling
                raise ConvertError(f"{path}: array {k!r} cannot be loaded without unpickling ({e})") from None
            except Exception as e:  # a damaged member
                raise ConvertError(f"{path}: array {k!r} is unreadable ({type(e).__name__}: {e})") from None
    return out


def _numeric(path: Path, state_dict: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``state_dict`` if every value is a numeric array, else a :class:`ConvertError` naming the key."""
    for k, v in state_dict.items():
        if not isinstance(k, str) or v.dtype.kind not in "biuf":
            raise ConvertError(
                f"{path}: {k!r} holds {v.dtype} values; a state dict holds numeric tensors only"
            )
    return state_dict


def save_state_dict(path: str | os.PathLike, state_dict: Mapping[str, np.ndarray]) -> None:
    """Write a state dict atomically: ``.npz``, or ``.pth`` (torch tensors; needs torch)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if path.suffix == ".npz":
            with open(tmp, "wb") as f:
                np.savez(f, **{k: np.asarray(v) for k, v in state_dict.items()})
        elif path.suffix in (".pth", ".pt"):
            torch = _import_torch(path)
            torch.save({k: torch.from_numpy(np.array(v)) for k, v in state_dict.items()}, tmp)
        else:
            raise ConvertError(f"{path}: unknown state-dict format {path.suffix!r}; use .npz, .pth or .pt")


# --- command line --------------------------------------------------------------------------------------


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m brs_jax.convert",
        description="Inspect and convert reference WB-VIMA (BRS) state dicts. Bundles for brs-jax "
        "inference are made by brs_jax.checkpoint / brs_jax.export from the params this module loads.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p_inspect = sub.add_parser(
        "inspect", help="validate a state dict and print the inferred ModelConfig as JSON"
    )
    p_inspect.add_argument("path", help="a .ckpt/.pth/.pt (needs torch) or .npz state dict")
    p_npz = sub.add_parser("to-npz", help="validate a state dict and re-save it as a torch-free .npz")
    p_npz.add_argument("path", help="the input state dict (.ckpt/.pth/.pt needs torch, or .npz)")
    p_npz.add_argument("out", help="the output .npz (keys without the 'policy.' prefix)")
    for p in (p_inspect, p_npz):
        p.add_argument(
            "--trust-pickle",
            action="store_true",
            help="allow full unpickling of torch checkpoints that hold more than tensors (trusted files only)",
        )
    args = parser.parse_args(argv)
    try:
        sd = strip_prefix(load_state_dict(args.path, trust_pickle=args.trust_pickle))
        cfg = infer_model_config(sd)
        params = from_torch_state_dict(cfg, sd)
        if args.command == "to-npz":
            save_state_dict(args.out, to_torch_state_dict(cfg, params))
            print(f"wrote {args.out}")
        else:
            from brs_jax.config import to_dict
            from brs_jax.networks import count_params

            print(json.dumps({"n_params": count_params(params), "model_config": to_dict(cfg)}, indent=1))
    except ConvertError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_main())
