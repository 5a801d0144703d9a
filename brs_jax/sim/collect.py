"""Scripted-expert demonstrations in the BRS training HDF5 layout: ``python -m brs_jax.sim.collect``.

    python -m brs_jax.sim.collect --task wipe_table --episodes 200 --out data/wipe_table.h5

Batches of environments run the task's expert (``experts.py``, looked up in ``registry.py``; jitted expert and environment steps, the
same programs the tests and the renderer use); each episode is cut at its first ``done`` (success, or the
horizon) and written with ``brs_jax.data.write_training_file``: the keys of ``brs_jax.data.keys`` (what the reference trainer reads),
robot units (gripper strokes 0-100 mm, actions as the commands R1Interface would publish), the point cloud
as the Jetson node publishes it (or ``obs/goal`` for a state-based task), the camera images of a task
with ``pointcloud.rgb_cameras`` (``obs/rgb/<camera>/img`` (T, H, W, 3) uint8, as the reference recorder), and the task's ``TaskSpec`` as JSON in
the root attribute ``brs_jax_task_spec``, so ``brs_jax.data`` derives the same normalisation as the simulator.
Only successful episodes are kept unless ``--keep-failures``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import config, layout, mjx_env, r1_kinematics
from brs_jax.mjx_env import State
from brs_jax.sim import controllers, registry
from brs_jax.sim.env_base import R1Env

# Action keys DART noise goes to by default: everything but the grippers (their strokes are binary commands).
NOISE_PARTS: tuple[str, ...] = tuple(k for k in layout.ACTION_KEYS if not k.endswith("_gripper"))


@dataclasses.dataclass
class Rollouts:
    """Host copies of a batch of expert episodes, time-major: arrays (T, B, ...)."""

    obs: dict[str, np.ndarray]
    command: dict[str, np.ndarray]  # base_velocity (T,B,3), upper (T,B,16), gripper_stroke (T,B,2)
    link_poses: dict[str, np.ndarray]  # (T, B, 7) position + quaternion (x, y, z, w), base-COM frame
    joint_velocity: np.ndarray  # (T, B, 16)
    done: np.ndarray  # (T, B) bool, after the step
    metrics: dict[str, np.ndarray]  # (T, B), after the step
    seeds: np.ndarray  # (B,)

    def lengths(self) -> np.ndarray:
        """Steps of each episode: up to and including its first done (the horizon if never)."""
        t = self.done.shape[0]
        first = np.where(self.done.any(0), self.done.argmax(0) + 1, t)
        return first.astype(int)


def _link_poses(env: R1Env, site_xpos: np.ndarray, site_xmat: np.ndarray) -> dict[str, np.ndarray]:
    """Gripping points and head point of a batch (host arrays) in the base-COM frame, as the reference's
    ``obs/link_poses``: (B, 7) position + quaternion (x, y, z, w)."""
    from brs_jax.sim import r1

    p_base = site_xpos[:, env.site["base_link"]]
    r_base = site_xmat[:, env.site["base_link"]].reshape(-1, 3, 3)
    out = {}
    for key, site in (("left_eef", r1.GRIPPING_POINTS["left"]), ("right_eef", r1.GRIPPING_POINTS["right"]),
                      ("head", "head_point")):  # fmt: skip
        sid = env.site[site]
        pos = np.einsum("bij,bi->bj", r_base, site_xpos[:, sid] - p_base) - r1.base_com_offset()
        rot = np.einsum("bji,bjk->bik", r_base, site_xmat[:, sid].reshape(-1, 3, 3))
        out[key] = np.concatenate([pos, r1_kinematics.mat_to_quat_xyzw(rot)], axis=-1).astype(np.float32)
    return out


@dataclasses.dataclass(frozen=True)
class ExpertRunner:
    """The jitted pieces of a batched expert rollout, built once and shared (tests, collection, videos):
    ``reset(keys)``, ``init(states)``, ``act(states, expert_states, keys)``, ``step(states, actions)`` and
    ``label(states, actions)``, the robot command an action becomes in a state (``R1Env.command``, what
    ``step`` applies)."""

    env: R1Env
    reset: Callable
    init: Callable
    act: Callable
    step: Callable
    label: Callable

    @classmethod
    def build(cls, env: R1Env) -> ExpertRunner:
        benv = mjx_env.VmapWrapper(env)
        expert = registry.make_expert(env)

        return cls(
            env,
            jax.jit(benv.reset),
            jax.jit(jax.vmap(expert.init)),
            jax.jit(jax.vmap(expert.act)),
            jax.jit(benv.step),
            jax.jit(jax.vmap(env.command)),
        )

    def run(
        self,
        seeds: np.ndarray,
        max_steps: int | None = None,
        on_step: Callable[[int], None] | None = None,
        keep_states: bool = False,
        action_noise: float = 0.0,
        noise_parts: Sequence[str] = NOISE_PARTS,
    ) -> tuple[Rollouts, list[State]]:
        """Expert episodes from ``seeds`` (one environment each), until all are done or ``max_steps``.
        With ``keep_states`` also returns the host copy of every state (for videos).

        ``action_noise`` σ > 0 collects recovery data (DART, Laskey et al. 2017): the robot executes the
        expert's normalised action plus N(0, σ²) on the dimensions of ``noise_parts`` (action keys; default
        all but the grippers), clipped to [-1, 1], while the recorded command is the expert's own, clean
        one; the expert sees where the noise took the robot and corrects from there."""
        if action_noise < 0:
            raise ValueError(f"action_noise must be >= 0, got {action_noise}")
        env = self.env
        max_steps = max_steps or env.episode_steps
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
        states = self.reset(keys)
        expert_states = self.init(states)
        key = jax.random.key(int(seeds[0]) ^ 0x5EED)
        noise_key = jax.random.key(int(seeds[0]) ^ 0xDA27)
        noisy = np.zeros(layout.ACTION_DIM, np.float32)
        for part in noise_parts:
            if part not in layout.ACTION_SLICES:
                raise ValueError(
                    f"--noise-parts: unknown action key {part!r}; use names of {layout.ACTION_KEYS}"
                )
            noisy[layout.ACTION_SLICES[part]] = 1.0
        recs, kept = [], []
        done = np.zeros(len(seeds), bool)
        for i in range(max_steps):
            action, expert_states = self.act(
                states, expert_states, jax.random.split(jax.random.fold_in(key, i), len(seeds))
            )
            if action_noise > 0:
                eps = jax.random.normal(jax.random.fold_in(noise_key, i), action.shape) * (
                    action_noise * noisy
                )
                nxt = self.step(states, jnp.clip(action + eps, -1.0, 1.0))
                command = self.label(states, action)
            else:
                nxt = self.step(states, action)
                command = nxt.info["command"]
            data = states.data
            host = jax.device_get({
                "obs": states.obs, "site": (data.site_xpos, data.site_xmat), "qvel": data.qvel,
                "nxt": (command, nxt.done, nxt.metrics),
            })  # fmt: skip
            command, step_done, metrics = host["nxt"]
            recs.append({
                "obs": host["obs"],
                "link_poses": _link_poses(env, *host["site"]),
                "joint_velocity": host["qvel"][:, env.upper_dadr],
                "command": {"base_velocity": command.base_velocity, "upper": command.upper,
                            "gripper_stroke": command.gripper_stroke},
                "done": step_done,
                "metrics": metrics,
            })  # fmt: skip
            if keep_states:
                kept.append(jax.device_get(nxt))
            states = nxt
            done |= step_done
            if on_step is not None:
                on_step(len(seeds))
            if done.all():
                break
        cat = jax.tree.map(lambda *xs: np.stack(xs, axis=0), *recs)
        ro = Rollouts(
            obs=cat["obs"], command=cat["command"], link_poses=cat["link_poses"], joint_velocity=cat["joint_velocity"],
            done=cat["done"], metrics=cat["metrics"], seeds=np.asarray(seeds),
        )  # fmt: skip
        return ro, kept


def training_episode(ro: Rollouts, b: int, n: int) -> dict[str, np.ndarray]:
    """Episode ``b`` of a batch, its first ``n`` steps, as ``{training-file key: array}``."""
    from brs_jax.data import keys

    o = {k: v[:n, b] for k, v in ro.obs.items()}
    upper = np.clip(ro.command["upper"][:n, b], controllers.UPPER_LOW, controllers.UPPER_HIGH)
    qvel = ro.joint_velocity[:n, b]
    ep = {
        keys.joint_state("torso"): o["qpos/torso"].astype(np.float64),
        keys.joint_state("left_arm"): o["qpos/left_arm"].astype(np.float64),
        keys.joint_state("right_arm"): o["qpos/right_arm"].astype(np.float64),
        keys.joint_state("torso", "joint_velocity"): qvel[:, 0:4].astype(np.float64),
        keys.joint_state("left_arm", "joint_velocity"): qvel[:, 4:10].astype(np.float64),
        keys.joint_state("right_arm", "joint_velocity"): qvel[:, 10:16].astype(np.float64),
        keys.gripper_state("left_gripper"): o["qpos/left_gripper"].astype(np.float64),
        keys.gripper_state("right_gripper"): o["qpos/right_gripper"].astype(np.float64),
        keys.ODOM_BASE_VELOCITY: o["odom/base_velocity"].astype(np.float32),
        keys.ACTION["mobile_base"]: ro.command["base_velocity"][:n, b].astype(np.float64),
        keys.ACTION["torso"]: upper[:, 0:4].astype(np.float64),
        keys.ACTION["left_arm"]: upper[:, 4:10].astype(np.float64),
        keys.ACTION["right_arm"]: upper[:, 10:16].astype(np.float64),
        keys.ACTION["left_gripper"]: ro.command["gripper_stroke"][:n, b, 0].astype(np.float64),
        keys.ACTION["right_gripper"]: ro.command["gripper_stroke"][:n, b, 1].astype(np.float64),
    }
    for name, pose in ro.link_poses.items():
        ep[f"{keys.LINK_POSES_PREFIX}{name}"] = pose[:n, b].astype(np.float32)
    if layout.GOAL in o:
        ep[keys.GOAL] = o[layout.GOAL].astype(np.float32)
    if layout.POINTCLOUD_XYZ in o:
        ep[keys.PCD_XYZ] = o[layout.POINTCLOUD_XYZ].astype(np.float32)
        ep[keys.PCD_RGB] = o[layout.POINTCLOUD_RGB].astype(np.uint8)
        ep[keys.PCD_MASK] = o[layout.POINTCLOUD_MASK].astype(bool)
    for cam in layout.CAMERAS:  # the task's opt-in camera images, in the reference recorder's layout
        if layout.rgb_key(cam) in o:
            ep[keys.rgb_image(cam)] = o[layout.rgb_key(cam)].astype(np.uint8)
    return ep


@dataclasses.dataclass
class CollectResult:
    path: str
    episodes: int
    attempted: int
    successes: int
    steps: int
    seconds: float

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.attempted, 1)


def select_episodes(
    ro: Rollouts, keep_failures: bool = False, limit: int | None = None
) -> tuple[list[dict[str, np.ndarray]], list[dict[str, Any]], int]:
    """The batch's episodes to keep (successful ones, or all), their demo attributes, and the number of
    successes among all of the batch's episodes."""
    from brs_jax.data import keys

    episodes, attrs, successes = [], [], 0
    for b, n in enumerate(ro.lengths()):
        ok = bool(ro.metrics["success"][n - 1, b] > 0)
        successes += ok
        if (ok or keep_failures) and (limit is None or len(episodes) < limit):
            episodes.append(training_episode(ro, b, n))
            metrics = {k: float(v[n - 1, b]) for k, v in ro.metrics.items()}
            attrs.append({
                keys.ATTR_COLLECTED_TIME: datetime.datetime.now().strftime("%Y-%m-%d-%H-%M-%S"),
                keys.ATTR_HORIZON: int(n),
                keys.ATTR_RECORDING_FREQ: float(layout.POLICY_HZ),
                "brs_jax_sim_seed": int(ro.seeds[b]),
                "brs_jax_sim_metrics": json.dumps(metrics, sort_keys=True),
            })  # fmt: skip
    return episodes, attrs, successes


def write_demos(
    env: R1Env,
    path: str | os.PathLike,
    episodes: Sequence[dict[str, np.ndarray]],
    demo_attrs: Sequence[dict[str, Any]],
    success_rate: float,
    action_noise: float = 0.0,
    noise_parts: Sequence[str] = NOISE_PARTS,
) -> None:
    """A BRS training file with the task's ``TaskSpec`` (``brs_jax_task_spec``), the sim config and the
    collection's action noise (``brs_jax_action_noise``, 0 = the expert's own actions executed; on the
    action keys ``brs_jax_noise_parts``)."""
    from brs_jax.data import keys, task_spec_to_json, write_training_file

    file_attrs = {
        keys.ATTR_TASK_SPEC: task_spec_to_json(env.task_spec),
        "brs_jax_sim_task": env.name,
        "brs_jax_sim_config": config.to_json(env.config),
        "brs_jax_sim_success_rate": float(success_rate),
        "brs_jax_action_noise": float(action_noise),
        "brs_jax_noise_parts": ",".join(noise_parts) if action_noise > 0 else "",
    }
    write_training_file(path, list(episodes), file_attrs=file_attrs, demo_attrs=list(demo_attrs))


def collect(
    env: R1Env,
    num_episodes: int,
    out: str | os.PathLike,
    *,
    batch_size: int = 16,
    seed: int = 0,
    keep_failures: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
    runner: ExpertRunner | None = None,
    action_noise: float = 0.0,
    noise_parts: Sequence[str] = NOISE_PARTS,
) -> CollectResult:
    """Run the expert until ``num_episodes`` episodes are kept, then write them to ``out`` (atomic);
    ``action_noise`` > 0 executes noisy actions and records the expert's (:meth:`ExpertRunner.run`)."""
    if num_episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {num_episodes}")
    runner = runner or ExpertRunner.build(env)
    max_attempts = max_attempts or 2 * num_episodes + batch_size
    kept: list[dict[str, np.ndarray]] = []
    demo_attrs: list[dict[str, Any]] = []
    attempted = successes = 0
    bar = _progress_bar(num_episodes, env.name, progress)
    t0 = time.perf_counter()
    next_seed = seed
    # Stop as soon as the attempts left cannot make up the episodes still missing (a failing expert, e.g.
    # under too much --action-noise, would otherwise run through every attempt first).
    while len(kept) < num_episodes and len(kept) + max_attempts - attempted >= num_episodes:
        seeds = np.arange(next_seed, next_seed + batch_size)
        next_seed += batch_size
        ro, _ = runner.run(seeds, on_step=bar.add_steps, action_noise=action_noise, noise_parts=noise_parts)
        episodes, attrs, ok = select_episodes(ro, keep_failures, num_episodes - len(kept))
        kept += episodes
        demo_attrs += attrs
        attempted += len(seeds)
        successes += ok
        bar.episodes_done(len(episodes), success=f"{successes}/{attempted}")
    bar.close()
    if len(kept) < num_episodes:
        raise RuntimeError(
            f"{env.name}: {len(kept)} of {num_episodes} episodes succeeded in {attempted} attempts (success "
            f"rate {successes / max(attempted, 1):.0%}), and the {max_attempts - attempted} attempts left of "
            f"--max-attempts {max_attempts} cannot make up the rest; pass --keep-failures to keep failed ones"
            + (f", or lower --action-noise ({action_noise})" if action_noise > 0 else "")
        )
    write_demos(env, out, kept, demo_attrs, successes / max(attempted, 1), action_noise, noise_parts)
    steps = sum(len(next(iter(ep.values()))) for ep in kept)
    return CollectResult(os.fspath(out), len(kept), attempted, successes, steps, time.perf_counter() - t0)


class _progress_bar:
    """tqdm over kept episodes, showing environment steps/s."""

    def __init__(self, total: int, task: str, enabled: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=f"collect {task}", unit="ep", disable=not enabled, file=sys.stderr)
        self.t0 = time.perf_counter()
        self.env_steps = 0

    def add_steps(self, n: int) -> None:
        self.env_steps += n
        rate = self.env_steps / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.set_postfix_str(f"{rate:.0f} env-steps/s", refresh=True)

    def episodes_done(self, n: int, **postfix: str) -> None:
        rate = self.env_steps / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.set_postfix(**postfix, env_steps_per_s=f"{rate:.0f}")
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()


def evaluate_expert(
    env: R1Env, num_episodes: int, *, batch_size: int = 16, seed: int = 0, runner: ExpertRunner | None = None
) -> dict[str, Any]:
    """Success and sub-task rates of the expert over ``num_episodes`` randomised episodes (nothing written)."""
    runner = runner or ExpertRunner.build(env)
    finals: list[dict[str, float]] = []
    lengths: list[int] = []
    t0 = time.perf_counter()
    for start in range(seed, seed + num_episodes, batch_size):
        seeds = np.arange(start, min(start + batch_size, seed + num_episodes))
        ro, _ = runner.run(seeds)
        for b, n in enumerate(ro.lengths()):
            finals.append({k: float(v[n - 1, b]) for k, v in ro.metrics.items()})
            lengths.append(int(n))
    keys_ = sorted(finals[0])
    return {
        "task": env.name,
        "episodes": len(finals),
        "success_rate": float(np.mean([f["success"] > 0 for f in finals])),
        "rates": {k: float(np.mean([f[k] > 0 for f in finals])) for k in keys_},
        "mean_counts": {k: float(np.mean([f[k] for f in finals])) for k in keys_},
        "mean_length": float(np.mean(lengths)),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.sim.collect",
        description="Collect scripted-expert demonstrations of a simulated task as a BRS training HDF5 file.",
    )
    p.add_argument("--task", required=True, choices=sorted(registry.TASKS), help="simulated task")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes to write")
    p.add_argument("--out", help="output .h5 file (written atomically); required unless --evaluate-only")
    p.add_argument(
        "--evaluate-only", action="store_true",
        help="only run the expert and print its success and sub-task rates as JSON (writes nothing)",
    )  # fmt: skip
    p.add_argument("--batch-size", type=int, default=16, help="environments simulated together")
    p.add_argument("--seed", type=int, default=0, help="first episode seed (episode i uses seed + i)")
    p.add_argument("--keep-failures", action="store_true", help="also write episodes the expert failed")
    p.add_argument(
        "--max-attempts", type=int, default=None, help="give up after this many episodes (default 2N+B)"
    )
    p.add_argument(
        "--action-noise", type=float, default=0.0,
        help="recovery data: execute the expert's normalised action + N(0, sigma^2) (grippers excepted) and "
        "record the expert's clean action (DART); default 0",
    )  # fmt: skip
    p.add_argument(
        "--noise-parts", default=",".join(NOISE_PARTS),
        help="comma-separated action keys the --action-noise goes to (default: all but the grippers), e.g. "
        "mobile_base for drift of the base alone",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "overrides", nargs="*", metavar="path=value",
        help="task config overrides, e.g. episode_steps=40 physics.timestep=0.01",
    )  # fmt: skip
    args = p.parse_args(argv)
    from brs_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    cfg = config.apply_overrides(registry.default_config(args.task), args.overrides)
    env = registry.make(args.task, cfg)
    if args.evaluate_only:
        print(json.dumps(evaluate_expert(env, args.episodes, batch_size=args.batch_size, seed=args.seed)))
        return 0
    if not args.out:
        p.error("--out is required (or pass --evaluate-only)")
    res = collect(
        env, args.episodes, args.out, batch_size=args.batch_size, seed=args.seed,
        keep_failures=args.keep_failures, max_attempts=args.max_attempts, progress=not args.no_progress,
        action_noise=args.action_noise, noise_parts=tuple(k for k in args.noise_parts.split(",") if k),
    )  # fmt: skip
    print(
        f"wrote {res.path}: {res.episodes} episodes, {res.steps} steps; expert success {res.successes}/"
        f"{res.attempted} ({res.success_rate:.1%}); {res.seconds:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
