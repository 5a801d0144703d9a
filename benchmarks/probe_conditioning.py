"""Where in the policy does the base command get lost? For a point-cloud bundle and its training data:
ridge-regression R² from the policy's own features to the first action of each window's newest chunk
(vx, vy, wz, normalised), at two places — the observation tokens (prop MLP + PointNet outputs of the
newest step) and the conditioning vector the UNet heads read (the GPT's readout, or the fusion MLP's
output). Fitted on 3/4 of the episodes, scored on the rest; ``early``: only windows whose first lateral
command is not ~0 (the approach's turn). Then the same from the top-k principal components of each: the
UNets' FiLM is linear in the conditioning vector, so a command that lives only in its quietest directions
reaches the heads' gradients faintly, however well a regression recovers it. Last, how often the policy's
own sampled first vy / wz (one DDIM chunk per window) has the demonstration's sign on early windows with
|command| > 0.05 (normalised): 0.5 is chance.

Prints one JSON line. docs/visuomotor.md "Runs 6–10" reads it.

    python benchmarks/probe_conditioning.py --bundle runs/lift_box/bundle --data runs/lift_box/data/lift_box.h5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import diffusion, networks
from brs_jax.checkpoint import load_bundle
from brs_jax.data import DataConfig, TrainLoader

EARLY = 0.1  # |vy| + |wz| (normalised) of the first action above which a window counts as "early"


def features(bundle_path: str, paths: Sequence[str], batches: int) -> dict[str, np.ndarray]:
    """Tokens (n, F·E), conditioning (n, E), targets (n, 3), the sampler's first base command (n, 3) and the
    episode of each of ``batches`` × 64 training windows, with the bundle's own windows and pads."""
    b = load_bundle(bundle_path)
    cfg = b.model_config
    if not isinstance(cfg, networks.ModelConfig) or cfg.obs_modality != "pointcloud":
        raise SystemExit(f"{bundle_path}: not a point-cloud WB-VIMA bundle ({type(cfg).__name__})")
    data = DataConfig(paths=tuple(paths), num_points=cfg.num_points, obs_window=cfg.obs_window,
                      action_horizon=cfg.action_horizon, pcd_pads=cfg.pcd_pads, progress=False)  # fmt: skip
    tok = jax.jit(lambda p, o: networks.tokenize(cfg, p, o))
    cond = jax.jit(lambda p, t: networks.condition(cfg, p, t))
    out: dict[str, list[np.ndarray]] = {"tokens": [], "cond": [], "y": [], "sampled": [], "episode": []}
    with TrainLoader(data, 64) as loader:
        for s in range(batches):
            batch = loader.batch(s)
            obs = {k: jnp.asarray(v, jnp.float32) for k, v in batch["obs"].items()}
            t = tok(b.params, obs)
            out["tokens"].append(np.asarray(t[:, -1]).reshape(len(t), -1))
            out["cond"].append(np.asarray(cond(b.params, t)[:, -1]))
            out["y"].append(batch["actions"][:, -1, 0, 0:3].astype(np.float32))
            # The policy's own chunk (64, T_a, 21); its first base command.
            out["sampled"].append(
                np.asarray(diffusion.sample(cfg, b.params, obs, jax.random.key(s)))[:, 0, 0:3]
            )
            out["episode"].append(loader.window_episode[loader.window_ids(s)])
    return {k: np.concatenate(v) for k, v in out.items()}


def ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray, lam: float) -> np.ndarray:
    """Held-out R² per target column. Features are standardised on the training rows first, so that the
    penalty does not hide a direction for its small scale (the pcd token's spread is 1/7 of the prop's)."""
    x = x.astype(np.float64)
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-8
    x = np.concatenate([(x - mu) / sd, np.ones((len(x), 1))], 1)
    w = np.linalg.solve(x[train].T @ x[train] + lam * np.eye(x.shape[1]), x[train].T @ y[train])
    pred = x[test] @ w
    return 1 - ((pred - y[test]) ** 2).mean(0) / y[test].var(0)


def by_components(
    x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray, ks: Sequence[int], lam: float
) -> dict[str, list[float]]:
    """R² from the top-k principal components of ``x`` (fitted on the training rows), for each k: where in
    the feature's variance the targets live. Value: [share of the variance in those k, R² vx, vy, wz]."""
    xc = x.astype(np.float64) - x[train].mean(0)
    _, sv, vt = np.linalg.svd(xc[train], full_matrices=False)
    share = np.cumsum(sv**2) / np.sum(sv**2)
    out = {}
    for k in ks:
        k = min(k, len(sv))
        r2 = ridge_r2(xc @ vt[:k].T, y, train, test, lam)
        out[str(k)] = [round(float(share[k - 1]), 5), *(round(float(v), 3) for v in r2)]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/probe_conditioning.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True, help="a point-cloud WB-VIMA bundle (python -m brs_jax.export)")
    p.add_argument("--data", required=True, nargs="+", help="its training files")
    p.add_argument("--batches", type=int, default=40, help="training batches of 64 windows to probe")
    p.add_argument("--ridge", type=float, default=1e-6, help="ridge penalty on the standardised features")
    args = p.parse_args(argv)
    f = features(args.bundle, args.data, args.batches)
    early = np.abs(f["y"][:, 1]) + np.abs(f["y"][:, 2]) > EARLY
    held = f["episode"] % 4 == 0
    rows: dict[str, object] = {}
    for subset, sel in (("all", np.ones(len(early), bool)), ("early", early)):
        for place in ("tokens", "cond"):
            r2 = ridge_r2(f[place], f["y"], sel & ~held, sel & held, args.ridge)
            rows[f"{subset}/{place}"] = {k: round(float(v), 3) for k, v in zip(("vx", "vy", "wz"), r2)}
    pcs = {place: by_components(f[place], f["y"], early & ~held, early & held, (4, 8, 16, 32, 64), args.ridge)
           for place in ("tokens", "cond")}  # fmt: skip
    y, got = f["y"][early], f["sampled"][early]
    signs = {k: round(float(np.mean(np.sign(got[big, i]) == np.sign(y[big, i]))), 3)
             for i, k in ((1, "vy"), (2, "wz")) for big in [np.abs(y[:, i]) > 0.05]}  # fmt: skip
    print(json.dumps({"bundle": args.bundle, "windows": len(early), "early_share": round(float(early.mean()), 3),
                      "r2": rows, "early_by_top_k_components": pcs, "early_sampled_sign_agreement": signs,
                      "load_avg_1min": os.getloadavg()[0]}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
