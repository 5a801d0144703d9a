"""Can a policy see it? A learnability probe: the recipe's PointNet plus a linear head, trained supervised
(MSE, AdamW) to predict the expert's base command (vx, vy, wz) from one step's cloud of a demonstration
file; held-out R² per command on the last 10 % of the episodes. No diffusion, no proprioception, no
history: what the cloud alone tells about where to drive and turn.

Prints one JSON line (the file, the widths, R² per command at each evaluation, the machine's load).

    python benchmarks/probe_pointcloud.py --data runs/lift_box/data/lift_box.h5 [--episodes 256] [--width 64]

docs/visuomotor.md "Run 5" reads it: for the box-axis expert the turn rate was not learnable from the cloud
(R² 0.02–0.18 at widths 64–256) while the line-of-sight expert's was (0.93).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import optax

from brs_jax import layout, networks, pointcloud_ops
from brs_jax.data import read_attrs
from brs_jax.data.h5io import demo_names
from brs_jax.data.taskspec import resolve_task_spec
from brs_jax.pointnet import pointnet_apply


def load_clouds(
    path: str, episodes: int, steps: Sequence[int] | None, targets: str = "base", pads: str = "zero"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised clouds (n, N, 3) xyz in [-1, 1] and rgb in [0, 1] (pads zero) at ``steps`` of the first
    ``episodes`` demos (``None``: every third step of each), and the targets: ``base`` the base commands
    (n, 3) scaled to [-1, 1] by the task's limits, ``all`` every action (n, 21) scaled to [-1, 1] by the
    data's min/max (base first)."""
    spec = resolve_task_spec([path], "")
    limit = np.asarray(spec.mobile_base_vel_action_max, np.float32)
    xs, cs, acts = [], [], []
    with h5py.File(path, "r") as f:
        for name in demo_names(f)[:episodes]:
            g = f[name]
            length = g["action/mobile_base"].shape[0]
            t = list(range(0, length, 3)) if steps is None else [s for s in steps if s < length]
            xyz, rgb = pointcloud_ops.normalize_pointcloud_np(
                g["obs/point_cloud/fused/xyz"][t], g["obs/point_cloud/fused/rgb"][t],
                g["obs/point_cloud/fused/padding_mask"][t], spec.pcd_xyz_min, spec.pcd_xyz_max,
            )  # fmt: skip
            if pads == "repeat":  # ModelConfig.pcd_pads="repeat": pad slots copy the frame's real points
                mask = jnp.asarray(g["obs/point_cloud/fused/padding_mask"][t], bool)
                xyz, rgb, _ = (np.asarray(a) for a in pointcloud_ops.repeat_real_points(xyz, rgb, mask))
            xs.append(xyz)
            cs.append(rgb)
            keys = layout.ACTION_KEYS if targets == "all" else ("mobile_base",)
            acts.append((np.concatenate([g[f"action/{k}"][:].reshape(length, -1) for k in keys], 1), t))
    if targets == "all":  # scaled by the min/max over every step of the demos, not only the probed ones
        every = np.concatenate([a for a, _ in acts])
        low, span = every.min(0), np.maximum(every.max(0) - every.min(0), 1e-6)
        ys = [(a[t] - low) / span * 2 - 1 for a, t in acts]
    else:
        ys = [a[t] / limit for a, t in acts]
    return tuple(np.concatenate(v).astype(np.float32) for v in (xs, cs, ys))  # type: ignore[return-value]


def probe(
    xyz: np.ndarray, rgb: np.ndarray, y: np.ndarray, *, width: int, depth: int, steps: int, seed: int = 0
) -> list[dict[str, float]]:
    """Train the probe on the first 90 % of the rows (episode order), R² on the rest at 5 points."""
    cfg = networks.ModelConfig(
        obs_modality="pointcloud",
        pointnet_hidden_dim=width,
        pointnet_hidden_depth=depth,
        embed_dim=64,
        n_head=4,
    )
    params = {
        "pn": networks.init(cfg, jax.random.key(seed))["pointnet"],
        "w": jnp.zeros((cfg.embed_dim, y.shape[1])),
        "b": jnp.zeros(y.shape[1]),
    }

    def predict(p: dict, x: jax.Array, c: jax.Array) -> jax.Array:
        h = pointnet_apply(p["pn"], jnp.concatenate([x, c], -1), sparse_backward=True)
        return jax.nn.gelu(h) @ p["w"] + p["b"]

    opt = optax.adamw(1e-3, weight_decay=1e-4)
    state = opt.init(params)

    @jax.jit
    def step(p: dict, s: optax.OptState, x: jax.Array, c: jax.Array, t: jax.Array) -> tuple:
        loss, g = jax.value_and_grad(lambda q: jnp.mean((predict(q, x, c) - t) ** 2))(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    n_train = int(len(y) * 0.9)
    rng = np.random.default_rng(seed)
    predict_jit = jax.jit(predict)
    out = []
    for i in range(steps + 1):
        idx = rng.integers(0, n_train, 64)
        params, state, _ = step(params, state, xyz[idx], rgb[idx], y[idx])
        if i % max(steps // 4, 1) == 0:
            pred = np.concatenate(
                [
                    np.asarray(predict_jit(params, xyz[j : j + 256], rgb[j : j + 256]))
                    for j in range(n_train, len(y), 256)
                ]
            )
            held = y[n_train:]
            r2 = 1 - ((pred - held) ** 2).mean(0) / held.var(0)
            row = {"step": i, **{k: round(float(v), 3) for k, v in zip(("vx", "vy", "wz"), r2)}}
            if len(r2) > 3:
                row["arms_mean"] = round(float(r2[layout.ACTION_SLICES["left_arm"].start :].mean()), 3)
            out.append(row)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/probe_pointcloud.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a demonstration file of brs_jax.sim.collect (with clouds)")
    p.add_argument("--episodes", type=int, default=256, help="first N demos of the file")
    p.add_argument(
        "--steps-of-episode", default="0:25:3", help="start:stop:stride of the steps used per demo"
    )
    p.add_argument("--width", type=int, default=64, help="PointNet hidden width (the recipe's: 64)")
    p.add_argument("--depth", type=int, default=2, help="PointNet hidden layers (the recipe's: 2)")
    p.add_argument("--train-steps", type=int, default=2000, help="AdamW steps at batch 64")
    p.add_argument(
        "--targets", choices=("base", "all"), default="base",
        help="base: the base command on steps --steps-of-episode; all: every action dimension on every third "
        "step (what the policy's PointNet must serve)",
    )  # fmt: skip
    p.add_argument("--pads", choices=pointcloud_ops.PAD_MODES, default="zero", help="ModelConfig.pcd_pads")
    args = p.parse_args(argv)
    attrs = read_attrs(args.data)
    if "brs_jax_sim_task" not in attrs:
        print(f"{args.data}: not a brs_jax.sim.collect file (no brs_jax_sim_task attribute)", file=sys.stderr)
        return 2
    start, stop, stride = (int(v) for v in args.steps_of_episode.split(":"))
    t0 = time.perf_counter()
    steps = range(start, stop, stride) if args.targets == "base" else None
    xyz, rgb, y = load_clouds(args.data, args.episodes, steps, args.targets, args.pads)
    curve = probe(xyz, rgb, y, width=args.width, depth=args.depth, steps=args.train_steps)
    print(json.dumps({
        "data": args.data, "task": attrs["brs_jax_sim_task"], "targets": args.targets, "pads": args.pads, "rows": len(y), "width": args.width,
        "depth": args.depth, "held_out_r2": curve, "seconds": round(time.perf_counter() - t0, 1),
        "load_avg_1min": os.getloadavg()[0],
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
