"""Where does the base stop? For a ``lift_box`` bundle and the scripted expert on the same held-out
episodes: the base pose when the squat begins (torso joint 1 past 0.5 rad) against the pose the expert
grasps from (``pick_distance`` behind the box's centre, facing it as ``BoxExpertConfig.pick_facing`` says),
in the robot's frame: ahead (x), aside (y) and yaw errors, split by whether the hands reached the box.

Prints one JSON line per controller. docs/visuomotor.md "Run 5" reads it.

    python benchmarks/placement_lift_box.py --bundle runs/lift_box/bundle [--episodes 50] [--facing box_axis]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

import numpy as np

from brs_jax import sim
from brs_jax.checkpoint import load_bundle
from brs_jax.evaluate import DEFAULT_SEED, Evaluator
from brs_jax.sim.experts import BoxExpertConfig

SQUAT_TORSO1 = 0.5  # rad of torso joint 1: the squat has begun


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def placement_errors(env: object, frames: list[dict], pick_distance: float, facing: str) -> np.ndarray:
    """(episodes, 4): the squat's first step, and the x, y (m) and yaw (rad) errors to the pick pose."""
    rows = []
    for fr in frames:
        q = fr["qpos"]  # (length + 1, nq)
        torso1 = q[:, env.upper_qadr[0]]
        started = np.flatnonzero(torso1 > SQUAT_TORSO1)
        t = int(started[0]) if len(started) else len(q) - 1
        px, py, pyaw = q[t, env.base_qadr]
        box = q[t, env.box_qadr : env.box_qadr + 7]
        face = np.arctan2(box[1] - py, box[0] - px) if facing == "line_of_sight" else _yaw(box[3:])
        tx, ty = box[0] - pick_distance * np.cos(face), box[1] - pick_distance * np.sin(face)
        c, s = np.cos(pyaw), np.sin(pyaw)
        rows.append([t, c * (tx - px) + s * (ty - py), -s * (tx - px) + c * (ty - py),
                     np.arctan2(np.sin(face - pyaw), np.cos(face - pyaw))])  # fmt: skip
    return np.asarray(rows)


def summarize(err: np.ndarray, reached: np.ndarray) -> dict[str, dict[str, float]]:
    out = {}
    for label, sel in (("all", np.ones(len(err), bool)), ("reached", reached), ("missed", ~reached)):
        if sel.any():
            e = err[sel]
            out[label] = {"episodes": int(sel.sum()), "squat_step": round(float(e[:, 0].mean()), 1),
                          **{f"abs_{k}": round(float(np.abs(e[:, i + 1]).mean()), 3)
                             for i, k in enumerate(("x", "y", "yaw"))},
                          "mean_x": round(float(e[:, 1].mean()), 3)}  # fmt: skip
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/placement_lift_box.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True, help="an exported lift_box bundle")
    p.add_argument("--episodes", type=int, default=50, help="held-out episodes (one batch)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="first episode seed")
    p.add_argument(
        "--facing", choices=("box_axis", "line_of_sight"), default="line_of_sight",
        help="the pick pose the errors are measured to (the expert's pick_facing the bundle was trained on)",
    )  # fmt: skip
    args = p.parse_args(argv)
    from brs_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    env = sim.make("lift_box")
    bundle = load_bundle(args.bundle)
    ev = Evaluator.for_bundle(env, bundle, args.episodes, baselines=("expert",))
    for name in ("policy", "expert"):
        ro = ev.run(name, bundle.params, args.episodes, args.seed, videos=args.episodes)
        err = placement_errors(env, ro.frames, BoxExpertConfig.pick_distance, args.facing)
        reached = np.asarray(ro.episodes["reached"], bool)
        print(json.dumps({"controller": name, "bundle": args.bundle, "facing": args.facing,
                          "seeds": [args.seed, args.seed + args.episodes - 1],
                          "success": float(np.mean(ro.episodes["success"])), **summarize(err, reached),
                          "load_avg_1min": os.getloadavg()[0]}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
