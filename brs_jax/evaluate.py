"""Vectorized closed-loop evaluation in the MJX simulator: ``python -m brs_jax.evaluate``.

    python -m brs_jax.evaluate --bundle runs/qs/bundle --task wipe_table --episodes 100 --batch 16 --out runs/qs/eval

A batch of B environments runs a controller for the task's horizon inside **one jitted ``lax.scan`` over
10 Hz control steps**, the environments vmapped (``mjx_env.VmapWrapper``): the policy's sampler, the physics
and the bookkeeping never leave the device between steps. Three controllers share the loop and the
program — the learned policy (``policy``), a no-op baseline (``noop``) and the task's scripted expert
(``expert``) — selected by an index into ``lax.switch``, so the environment step is compiled once for all of
them, and every controller sees exactly the same episodes: episode ``i`` of a run with ``seed`` is
``env.reset(jax.random.key(seed + i))`` (the collector's convention, so the collector's seeds 0, 1, … are
training episodes and the default evaluation seed 100000 is far from them).

How the policy runs (the reference's synchronous loop, ``wbvima_spec.md`` e.4; :class:`ChunkSchedule`):

* one environment step is one 10 Hz policy step (the simulator runs ``layout.ACTION_REPEAT`` = 10 ticks of
  its 100 Hz controllers per step, as ``R1Interface.control`` is called 10 times per action);
* every step's raw observation enters the T_o history (through ``PolicyCore``'s token cache; only the
  T_o − 1 steps before a re-plan are encoded, since older ones never reach the model);
* at a re-plan step the policy samples a chunk of T_a actions from the newest T_o observations and the
  loop executes its actions ``s, s + 1, …, T_a − 1`` (``s = action_execute_start_idx``; only the first
  ``execute_steps`` of them when that is set, to re-plan more often), each for ``action_repeat`` steps,
  then re-plans. Default ``s = 0``, ``action_repeat = 1``: all 8 actions at 10 Hz,
  the reference's synchronous rollout (``R1SyncedRollout``) and the timing of the training data (action i of
  a chunk is the command for i steps after its observation). ``s = 1`` is the reference's asynchronous
  default, which skips the first action to hide inference latency; the simulator has none, so that mode
  only shifts the chunk one step early and is kept for comparisons.

The **no-op** controller holds the current pose: base velocity 0, torso and arm targets = the measured joint
positions, each gripper commanded to its current state (closed when its stroke ≤ 50 mm), normalised with
the environment's ``NormStats`` — i.e. ``normalize_actions`` of the current proprioception with the base
replaced by zero velocity. The **expert** is ``sim.make_expert(env)`` acting every step, as when the
demonstrations were collected.

Per episode the loop records the metrics at its first ``done`` (success or the horizon; later steps do not
count), the number of steps until then, and the joint positions of every step (for videos: frames are
rendered on the host from these, which costs nothing in the loop, where re-simulating would need another
compile). Reports (``eval_stats``): success of the entire task and of every sub-task with Wilson 95 %
intervals, safety counters, episode length; files: ``summary.json``, ``success.png`` (bar plot with the
intervals) and MP4 videos of the first ``--videos`` episodes of every controller (the same seeds, side by
side).

The **vision check** (``--vision-check``, :data:`VIEWS`) runs the same policy on the same episodes twice more,
with what it sees of the scene altered at every step before it reaches the policy (the simulator and the
baselines are untouched): ``shuffled`` gives each environment the point cloud (or goal, for a state-based
model) and the camera images of another environment of the batch — a random non-zero cyclic shift of the
batch, drawn anew each step, so no environment ever sees its own — and ``zeroed`` removes every point (mask
all False: after the shared preprocessing the cloud is all padding, zeros; a goal becomes zeros) and makes
every image black. A policy that uses what it sees loses its success under both; one that succeeds anyway
acts from proprioception alone. For the image models (RGB-DP, ACT) the images are what they see, so the
check is theirs as it is WB-VIMA's: shuffled images come from another episode, zeroed ones are black (the
cloud, which they do not read, is altered too and changes nothing for them).

**Any model family** runs in the same loop (``policy.PolicyCore.from_bundle`` gives the core of the bundle's
family, one compile per evaluator): WB-VIMA, RGB-DP and ACT, whose chunk of ``chunk_size`` actions is
executed to its end as ACT does without temporal aggregation; ``--temporal-ensemble`` (ACT's
``--temporal_agg``) makes each chunk one ensembled action, so the policy acts at every step. An image model
needs the environment to render its cameras at its ``image_size``: the command line adds the bundle's
cameras to the task's ``pointcloud.rgb_cameras`` itself (images cost no extra rays and leave the cloud
bit-identical, so nothing else of the episode changes; :func:`with_bundle_cameras`), while
:meth:`Evaluator.for_bundle` of an environment a caller built checks it (:func:`check_env_observation`) and
names the override to pass, rather than rebuilding that environment behind the caller's back. The image size
is the camera's ray grid (``pointcloud.head_rays`` / ``wrist_rays``): that one must be set to the model's by
the user, since it also changes the point cloud.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from brs_jax import eval_stats, layout, mjx_env, sim
from brs_jax.checkpoint import Bundle, load_bundle
from brs_jax.mjx_env import State
from brs_jax.normalize import NormStats
from brs_jax.policy import Core, PolicyCore
from brs_jax.sim.env_base import SAFETY_METRICS, R1Env

POLICY, NOOP, EXPERT = "policy", "noop", "expert"
CONTROLLERS = (POLICY, NOOP, EXPERT)
NORMAL, SHUFFLED, ZEROED = "normal", "shuffled", "zeroed"
VIEWS = (NORMAL, SHUFFLED, ZEROED)  # what the policy is shown of the scene (the vision check)
VIEW_KEY_SALT = 0x5A1F  # fold_in constant of the shuffle's per-step keys
DEFAULT_SEED = 100_000  # first evaluation episode; the collector's episodes are 0, 1, …
CONTROLLER_KEY_SALT = 0xE7A1  # fold_in constant: controller keys are independent of the environment's
HOOK_EPISODES = 16  # the training callback's default batch (one batch of 16 episodes)


# --- the execution schedule of action chunks ---------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ChunkSchedule:
    """When a chunked policy re-plans, observes and which chunk index it executes at step ``t`` (0-based
    within the episode). Works on Python ints and on traced jax integers alike.

    ``period`` steps per chunk = k · action_repeat, with k = ``execute_steps`` chunk actions executed
    (0: all of ``start_idx … T_a − 1``, k = T_a − start_idx).
    """

    action_horizon: int = layout.ACTION_HORIZON  # T_a
    obs_window: int = layout.OBS_WINDOW  # T_o
    start_idx: int = 0  # action_execute_start_idx
    action_repeat: int = 1  # 10 Hz steps each action is held
    execute_steps: int = 0  # chunk actions executed before re-planning; 0 = all from start_idx on

    def __post_init__(self) -> None:
        if not 0 <= self.start_idx < self.action_horizon:
            raise ValueError(
                f"action_execute_start_idx must be in [0, T_a = {self.action_horizon}), got {self.start_idx}"
            )
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {self.action_repeat}")
        if not 0 <= self.execute_steps <= self.action_horizon - self.start_idx:
            raise ValueError(
                f"execute_steps must be in [0, T_a − start_idx = {self.action_horizon - self.start_idx}] "
                f"(0 = all), got {self.execute_steps}"
            )
        if self.obs_window < 1:
            raise ValueError(f"obs_window must be >= 1, got {self.obs_window}")

    @property
    def period(self) -> int:
        return (self.execute_steps or self.action_horizon - self.start_idx) * self.action_repeat

    def phase(self, t: Any) -> Any:
        return t % self.period

    def replans(self, t: Any) -> Any:
        """True at the steps where a new chunk is sampled (t = 0, period, 2·period, …)."""
        return self.phase(t) == 0

    def index(self, t: Any) -> Any:
        """The chunk index executed at step ``t``."""
        return self.start_idx + self.phase(t) // self.action_repeat

    def observes(self, t: Any) -> Any:
        """True at the steps whose observation must enter the history without sampling: the T_o − 1 steps
        before a re-plan (earlier ones never reach the model)."""
        return (self.phase(t) != 0) & (self.period - self.phase(t) <= self.obs_window - 1)


# --- controllers ---------------------------------------------------------------------------------------------
class Controller(Protocol):
    """What the loop drives: batched (leading axis B) pure functions; ``params`` are the policy's (unused by
    baselines); ``keys`` (B,) are per-episode keys, fixed for the episode."""

    def init(self, params: Any, states: State, keys: jax.Array) -> Any: ...

    def act(
        self, params: Any, t: jax.Array, states: State, cstate: Any, keys: jax.Array
    ) -> tuple[jax.Array, Any]: ...


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyController:
    """A policy core of any family (``policy.PolicyCore.from_bundle``) executing its action chunks on a
    :class:`ChunkSchedule`."""

    core: Core
    schedule: ChunkSchedule

    @classmethod
    def build(
        cls, core: Core, start_idx: int = 0, action_repeat: int = 1, execute_steps: int = 0
    ) -> PolicyController:
        schedule = ChunkSchedule(
            core.action_horizon, core.obs_window, start_idx, action_repeat, execute_steps
        )
        return cls(core, schedule)

    def init(self, params: Any, states: State, keys: jax.Array) -> tuple[Any, jax.Array]:
        b = keys.shape[0]
        chunk = jnp.zeros((b, self.schedule.action_horizon, layout.ACTION_DIM), jnp.float32)
        return self.core.init_state(b), chunk

    def act(
        self, params: Any, t: jax.Array, states: State, cstate: Any, keys: jax.Array
    ) -> tuple[jax.Array, Any]:
        ps, chunk = cstate
        step_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, t)
        sch = self.schedule

        def replan(ps: Any, chunk: jax.Array) -> tuple[Any, jax.Array]:
            new, ps = self.core.act(params, ps, states.obs, step_keys)
            return ps, new.normalized.astype(jnp.float32)

        def observe(ps: Any, chunk: jax.Array) -> tuple[Any, jax.Array]:
            return self.core.observe(params, ps, states.obs, step_keys), chunk

        def keep(ps: Any, chunk: jax.Array) -> tuple[Any, jax.Array]:
            return ps, chunk

        branch = jnp.where(sch.replans(t), 0, jnp.where(sch.observes(t), 1, 2))
        ps, chunk = jax.lax.switch(branch, (replan, observe, keep), ps, chunk)
        action = jax.lax.dynamic_index_in_dim(chunk, sch.index(t), axis=1, keepdims=False)
        return action, (ps, chunk)


RAY_GRID_FIELDS = {"head": "head_rays", "left_wrist": "wrist_rays", "right_wrist": "wrist_rays"}


def with_bundle_cameras(task_config: Any, bundle: Bundle | None) -> Any:
    """``task_config`` with the bundle model's cameras (``model_config.cameras``, none for WB-VIMA) added to
    its ``pointcloud.rgb_cameras``; unchanged when they are there already or the task has no camera sensor
    (then :func:`check_env_observation` says so)."""
    cams = tuple(getattr(bundle.model_config, "cameras", ())) if bundle is not None else ()
    sensor = getattr(task_config, "pointcloud", None)
    if not cams or sensor is None or set(cams) <= set(sensor.rgb_cameras):
        return task_config
    rgb = tuple(c for c in layout.CAMERAS if c in sensor.rgb_cameras or c in cams)
    return dataclasses.replace(task_config, pointcloud=dataclasses.replace(sensor, rgb_cameras=rgb))


def check_env_observation(env: R1Env, core: Core) -> None:
    """Raise a ``ValueError`` naming the task override to pass unless ``env``'s observation holds every key
    the policy reads (``core.obs_spec().required``) and each camera image has the model's size."""
    spec = core.obs_spec()
    obs = jax.eval_shape(env.reset, jax.random.key(0)).obs  # shapes only: nothing runs
    rendered = tuple(c for c in layout.CAMERAS if layout.rgb_key(c) in obs)
    for key in spec.required:
        if key in obs:
            continue
        camera = key.removeprefix("rgb/")
        if camera in layout.CAMERAS:
            wanted = tuple(c for c in layout.CAMERAS if c in rendered or c in spec.cameras)
            raise ValueError(
                f"the bundle's {core.family} model reads the {camera!r} camera's images ({key}); the "
                f"{env.name} task config renders {list(rendered) or 'none'}: pass the task override "
                f"pointcloud.rgb_cameras='{wanted}' (python -m brs_jax.evaluate adds it itself)"
            )
        raise ValueError(
            f"the bundle's {core.family} model reads {key!r}, which the {env.name} environment does not "
            f"observe (it has {sorted(obs)}); evaluate it on a task that provides it"
        )
    for camera in spec.cameras:
        key = layout.rgb_key(camera)
        got = tuple(obs[key].shape[:2])
        if spec.image_size is not None and got != tuple(spec.image_size):
            h, w = spec.image_size
            raise ValueError(
                f"the {env.name} environment's {key} images are {got} (H, W), the bundle's {core.family} "
                f"model reads {tuple(spec.image_size)}: pass the task override "
                f"pointcloud.{RAY_GRID_FIELDS[camera]}='({w}, {h})' (the camera's ray grid, width × height; "
                "it also sets that camera's share of the point cloud)"
            )


def noop_action(norm_stats: NormStats, obs: Mapping[str, jax.Array]) -> jax.Array:
    """The no-op baseline's normalised action (..., 21): zero base velocity, torso/arm targets at the
    measured joint positions, grippers commanded to their current open/closed state."""
    parts = {
        "mobile_base": jnp.zeros_like(obs["odom/base_velocity"]),
        "torso": obs["qpos/torso"],
        "left_arm": obs["qpos/left_arm"][..., :6],
        "left_gripper": obs["qpos/left_gripper"],
        "right_arm": obs["qpos/right_arm"][..., :6],
        "right_gripper": obs["qpos/right_gripper"],
    }
    return norm_stats.normalize_actions(parts)


@dataclasses.dataclass(frozen=True, eq=False)
class NoopController:
    """Holds the current pose (:func:`noop_action`)."""

    norm_stats: NormStats

    def init(self, params: Any, states: State, keys: jax.Array) -> tuple:
        return ()

    def act(
        self, params: Any, t: jax.Array, states: State, cstate: Any, keys: jax.Array
    ) -> tuple[jax.Array, Any]:
        return noop_action(self.norm_stats, states.obs), cstate


@dataclasses.dataclass(frozen=True, eq=False)
class ExpertController:
    """The task's scripted expert (``sim.experts``), vmapped, acting every step."""

    expert: Any  # experts.Expert

    @classmethod
    def build(cls, env: R1Env) -> ExpertController:
        return cls(sim.make_expert(env))

    def init(self, params: Any, states: State, keys: jax.Array) -> Any:
        return jax.vmap(self.expert.init)(states)

    def act(
        self, params: Any, t: jax.Array, states: State, cstate: Any, keys: jax.Array
    ) -> tuple[jax.Array, Any]:
        step_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, t)
        return jax.vmap(self.expert.act)(states, cstate, step_keys)


# --- the vision check's views of the scene ---------------------------------------------------------------------
def scene_keys(obs: Mapping[str, jax.Array]) -> tuple[str, ...]:
    """The observation keys that carry the scene (point cloud or goal, camera images), as opposed to
    proprioception."""
    cloud = tuple(
        k for k in (layout.POINTCLOUD_XYZ, layout.POINTCLOUD_RGB, layout.POINTCLOUD_MASK) if k in obs
    )
    images = tuple(layout.rgb_key(c) for c in layout.CAMERAS if layout.rgb_key(c) in obs)
    return cloud + ((layout.GOAL,) if layout.GOAL in obs else ()) + images


def view_obs(obs: Mapping[str, jax.Array], view: jax.Array, key: jax.Array) -> dict[str, jax.Array]:
    """Batched raw observations (leading axis B) as the vision check shows them: ``view`` indexes
    :data:`VIEWS` (a traced int32). ``shuffled``: the scene keys of environment ``(i + k) mod B`` with one
    random ``k`` in [1, B) from ``key``; ``zeroed``: no points (mask False, xyz and rgb 0), a zero goal and
    black images."""
    obs = dict(obs)
    keys = scene_keys(obs)
    b = next(iter(obs.values())).shape[0]
    shift = jax.random.randint(key, (), 1, max(b, 2))
    perm = (jnp.arange(b) + shift) % b

    def normal(o: dict) -> dict:
        return o

    def shuffled(o: dict) -> dict:
        return {**o, **{k: o[k][perm] for k in keys}}

    def zeroed(o: dict) -> dict:
        out = {**o, **{k: jnp.zeros_like(o[k]) for k in keys}}
        if layout.POINTCLOUD_XYZ in o:
            out[layout.POINTCLOUD_MASK] = jnp.zeros(o[layout.POINTCLOUD_XYZ].shape[:-1], bool)
        return out

    if layout.POINTCLOUD_XYZ in obs and layout.POINTCLOUD_MASK not in obs:
        obs[layout.POINTCLOUD_MASK] = jnp.ones(obs[layout.POINTCLOUD_XYZ].shape[:-1], bool)
    return jax.lax.switch(view, (normal, shuffled, zeroed), obs)


def view_label(name: str, view: str) -> str:
    """The report name of controller ``name`` under ``view`` (``policy``, ``policy-shuffled``, ...)."""
    return name if view == NORMAL else f"{name}-{view}"


def vision_check_summary(reports: Mapping[str, Mapping[str, Any]], name: str = POLICY) -> dict[str, Any]:
    """Entire-task success of ``name`` under each view and the share of it each altered view removes
    (``cut`` 1.0 = down to nothing; None where the normal run had no success to cut)."""
    rate = {v: reports[view_label(name, v)]["entire_task_success"] for v in VIEWS}
    base = rate[NORMAL]
    cut = {v: (None if base == 0 else round(1.0 - rate[v] / base, 4)) for v in (SHUFFLED, ZEROED)}
    return {"success": rate, "cut": cut}


# --- results ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Rollouts:
    """Host results of one controller on ``len(seeds)`` episodes.

    ``episodes``: per-episode arrays (N,) — ``success``, the sub-task flags and safety counters at the first
    ``done``, ``length`` (steps until and including it). ``frames``: for the first ``videos`` episodes, their
    trajectories (positions of every step for :func:`render_episode`, executed actions, simulated time).
    """

    controller: str
    seeds: np.ndarray
    episodes: dict[str, np.ndarray]
    frames: list[dict[str, Any]]
    sub_tasks: tuple[str, ...]
    seconds: float

    def summary(self) -> dict[str, Any]:
        """``eval_stats.summarize`` of the episodes, plus the seeds and the wall time."""
        rep = eval_stats.summarize(self.episodes, self.sub_tasks, SAFETY_METRICS)
        rep["seeds"] = [int(self.seeds[0]), int(self.seeds[-1])]
        rep["seconds"] = round(self.seconds, 2)
        rep["per_episode"] = {k: np.asarray(v).tolist() for k, v in self.episodes.items()}
        return rep


# --- the evaluator -----------------------------------------------------------------------------------------------
class Evaluator:
    """Compiled closed-loop rollouts of several controllers on one task at one batch size.

    ``run(name, params, episodes, seed)`` evaluates controller ``name`` on episodes ``seed … seed +
    episodes − 1`` in batches of ``batch_size``; the program compiles on the first call and is reused for
    every controller and every ``params`` of the same structure (e.g. all checkpoints of one run).
    """

    def __init__(
        self,
        env: R1Env,
        controllers: Mapping[str, Controller],
        batch_size: int,
        *,
        max_steps: int | None = None,
        compiler_options: Mapping[str, Any] | None = None,
    ) -> None:
        if not controllers:
            raise ValueError("Evaluator needs at least one controller")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.env = getattr(env, "unwrapped", env)
        self.controllers = dict(controllers)
        self.names = tuple(self.controllers)
        self.batch_size = batch_size
        self.max_steps = int(max_steps or self.env.episode_steps)
        self.sub_tasks = tuple(self.env.sub_tasks)
        self.compiler_options = dict(compiler_options or {})
        self._program = jax.jit(self._rollout)
        self._compiled: Any = None
        self._param_shapes: Any = None
        self.compile_seconds: float | None = None
        self.compiles = 0

    @classmethod
    def for_bundle(
        cls,
        env: R1Env,
        bundle: Bundle | None,
        batch_size: int,
        *,
        baselines: Sequence[str] = (NOOP, EXPERT),
        start_idx: int = 0,
        action_repeat: int = 1,
        execute_steps: int = 0,
        max_steps: int | None = None,
        compiler_options: Mapping[str, Any] | None = None,
        temporal_ensemble: bool = False,
    ) -> Evaluator:
        """The policy of ``bundle`` (if any, any model family) plus the named baselines, after checking that
        the bundle normalises as the environment does and that the environment observes what the model
        reads (:func:`check_env_observation`). ``temporal_ensemble``: ACT's, see the module docstring."""
        env = getattr(env, "unwrapped", env)
        controllers: dict[str, Controller] = {}
        if bundle is not None:
            bundle.norm_stats.check_compatible(
                env.norm_stats, f"the bundle's normalisation and the {env.name} environment's"
            )
            core = PolicyCore.from_bundle(bundle, temporal_ensemble=temporal_ensemble)
            check_env_observation(env, core)
            controllers[POLICY] = PolicyController.build(core, start_idx, action_repeat, execute_steps)
        for name in baselines:
            if name == NOOP:
                controllers[NOOP] = NoopController(env.norm_stats)
            elif name == EXPERT:
                controllers[EXPERT] = ExpertController.build(env)
            else:
                raise ValueError(f"unknown baseline {name!r}; choose from {NOOP!r}, {EXPERT!r}")
        return cls(env, controllers, batch_size, max_steps=max_steps, compiler_options=compiler_options)

    # --- the jitted loop ------------------------------------------------------------------------------
    def _rollout(
        self, params: Any, seeds: jax.Array, which: jax.Array, view: jax.Array
    ) -> tuple[dict, dict, dict]:
        env, b = self.env, self.batch_size
        benv = mjx_env.VmapWrapper(env)
        env_keys = jax.vmap(jax.random.key)(seeds)
        ctrl_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(env_keys, CONTROLLER_KEY_SALT)
        view_key = jax.random.fold_in(env_keys[0], VIEW_KEY_SALT)
        states = benv.reset(env_keys)
        ctrls = [self.controllers[n] for n in self.names]
        cstates = tuple(c.init(params, states, ctrl_keys) for c in ctrls)
        zeros = jnp.zeros((b,), jnp.float32)
        metrics0 = {k: zeros for k in states.metrics}
        carry = (states, cstates, jnp.ones((b,), bool), metrics0, jnp.zeros((b,), jnp.int32))

        def record(s: State, action: jax.Array) -> dict[str, jax.Array]:
            d = s.data
            return {
                "qpos": d.qpos,
                "mocap_pos": d.mocap_pos,
                "mocap_quat": d.mocap_quat,
                "time": d.time,
                "action": action,
            }

        def branch(i: int) -> Callable:
            def run(t: jax.Array, s: State, cs: tuple) -> tuple[jax.Array, tuple]:
                action, ci = ctrls[i].act(params, t, s, cs[i], ctrl_keys)
                return action.astype(jnp.float32), (*cs[:i], ci, *cs[i + 1 :])

            return run

        branches = [branch(i) for i in range(len(ctrls))]

        def live(c: tuple, t: jax.Array) -> tuple[tuple, dict]:
            s, cs, alive, metrics, length = c
            seen = s.replace(obs=view_obs(s.obs, view, jax.random.fold_in(view_key, t)))
            action, cs = jax.lax.switch(which, branches, t, seen, cs)
            nxt = benv.step(s, action)
            metrics = {k: jnp.where(alive, nxt.metrics[k], metrics[k]) for k in metrics}
            length = length + alive.astype(jnp.int32)
            alive = alive & ~nxt.done
            return (nxt, cs, alive, metrics, length), record(nxt, action)

        def idle(c: tuple, t: jax.Array) -> tuple[tuple, dict]:
            return c, record(c[0], jnp.zeros((b, layout.ACTION_DIM), jnp.float32))

        def body(c: tuple, t: jax.Array) -> tuple[tuple, dict]:
            # Once every episode of the batch has ended the remaining steps cost nothing.
            return jax.lax.cond(jnp.any(c[2]), live, idle, c, t)

        (_, _, _, metrics, length), traj = jax.lax.scan(body, carry, jnp.arange(self.max_steps))
        episodes = {**metrics, "length": length}
        first = {
            "qpos": states.data.qpos,
            "mocap_pos": states.data.mocap_pos,
            "mocap_quat": states.data.mocap_quat,
            "task": states.info["task"],
            "template": jax.tree.map(lambda x: x[0], states.data),
        }
        return episodes, traj, first

    def compile(self, params: Any = None) -> float:
        """Compile the rollout program for ``params``' structure now (else the first run does); returns the
        seconds it took (0 if it was compiled before)."""
        if self._compiled is not None:
            return 0.0
        if params is None and any(isinstance(c, PolicyController) for c in self.controllers.values()):
            raise ValueError(
                "this evaluator has a policy: compile it (or run it first) with the policy's params"
            )
        t0 = time.perf_counter()
        seeds = jax.ShapeDtypeStruct((self.batch_size,), jnp.uint32)
        scalar = jax.ShapeDtypeStruct((), jnp.int32)
        lowered = self._program.lower(params, seeds, scalar, scalar)
        self._compiled = lowered.compile(compiler_options=self.compiler_options or None)
        self._param_shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), params)
        self.compile_seconds = time.perf_counter() - t0
        self.compiles += 1
        return self.compile_seconds

    def run(
        self,
        name: str,
        params: Any = None,
        episodes: int = 100,
        seed: int = DEFAULT_SEED,
        *,
        view: str = NORMAL,
        videos: int = 0,
        progress: bool = False,
    ) -> Rollouts:
        """Evaluate controller ``name`` on episodes ``seed … seed + episodes − 1`` shown the scene as ``view``
        (:data:`VIEWS`); keep the positions of the first ``videos`` episodes for rendering."""
        if name not in self.controllers:
            raise KeyError(f"no controller {name!r} in this evaluator; it has {list(self.names)}")
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; choose from {list(VIEWS)}")
        if view == SHUFFLED and self.batch_size < 2:
            raise ValueError("the shuffled view swaps clouds between environments: it needs a batch of >= 2")
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        if name == POLICY and params is None:
            raise ValueError("evaluating the policy needs its params (bundle.params)")
        self.compile(params)
        if params is None and self._param_shapes is not None:
            # The program takes the policy's params; a baseline never reads them.
            params = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), self._param_shapes)
        which = self.names.index(name)
        b = self.batch_size
        n_batches = -(-episodes // b)
        seeds = np.arange(seed, seed + n_batches * b, dtype=np.int64)
        if seeds[-1] >= 2**32:
            raise ValueError(f"seeds {seed}…{seeds[-1]} do not fit in uint32")
        from tqdm import tqdm

        label = view_label(name, view)
        bar = tqdm(total=episodes, desc=f"eval {label}", unit="ep", disable=not progress, file=sys.stderr)
        t0 = time.perf_counter()
        per_batch, frames = [], []
        for i in range(n_batches):
            chunk = seeds[i * b : (i + 1) * b]
            out = jax.device_get(
                self._compiled(
                    params,
                    jnp.asarray(chunk, jnp.uint32),
                    jnp.asarray(which, jnp.int32),
                    jnp.asarray(VIEWS.index(view), jnp.int32),
                )
            )
            episodes_i, traj, first = out
            per_batch.append(episodes_i)
            for j in range(b):
                if len(frames) < videos and i * b + j < episodes:
                    frames.append(
                        _episode_frames(traj, first, j, int(episodes_i["length"][j]), int(chunk[j]))
                    )
            done_eps = min((i + 1) * b, episodes) - i * b
            bar.update(done_eps)
            rate = ((i + 1) * b * self.max_steps) / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix_str(f"≤{rate:.0f} env-steps/s")
        bar.close()
        cat = {k: np.concatenate([p[k] for p in per_batch])[:episodes] for k in per_batch[0]}
        return Rollouts(label, seeds[:episodes], cat, frames, self.sub_tasks, time.perf_counter() - t0)


def _episode_frames(traj: dict, first: dict, j: int, length: int, seed: int) -> dict[str, Any]:
    """Episode ``j`` of a batch on the host: positions of its reset state and of each step until it ended
    (``length + 1`` rows), and the ``action`` executed and the simulated ``time`` after each step."""
    keys = ("qpos", "mocap_pos", "mocap_quat")
    steps = {k: np.concatenate([first[k][j][None], traj[k][:length, j]]) for k in keys}
    return {
        **steps,
        "action": traj["action"][:length, j],
        "time": traj["time"][:length, j],
        "task": jax.tree.map(lambda x: x[j], first["task"]),
        "template": first["template"],
        "seed": seed,
        "length": length,
    }


# --- outputs -------------------------------------------------------------------------------------------------------
def render_episode(env: R1Env, frames: Mapping[str, Any], path: str | Path, renderer: Any = None) -> Path:
    """Write an MP4/GIF of a recorded episode (``Rollouts.frames`` entry) with the simulator's renderer."""
    from brs_jax.sim import render

    own = renderer is None
    renderer = renderer or render.EpisodeRenderer(env, 320, 240)
    pictures = []
    template = frames["template"]
    for t in range(len(frames["qpos"])):
        data = template.replace(
            qpos=frames["qpos"][t], mocap_pos=frames["mocap_pos"][t], mocap_quat=frames["mocap_quat"][t]
        )
        state = State(data, {}, np.float32(0), np.bool_(False), {}, {"task": frames["task"]})
        pictures.append(renderer.frame(state))
    if own:
        renderer.close()
    return render.write_video(pictures, path)


def plot_success(reports: Mapping[str, Mapping[str, Any]], path: str | Path, title: str = "") -> Path:
    """Grouped bars: the entire task and each sub-task per controller, with Wilson 95 % intervals."""
    from brs_jax.figures import pyplot, save_figure

    plt = pyplot()

    names = list(reports)
    first = reports[names[0]]
    labels = ["entire task", *first["sub_tasks"]]
    x = np.arange(len(labels))
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(labels), 3.6))
    for i, name in enumerate(names):
        rep = reports[name]
        rates = [rep["entire_task"], *(rep["sub_tasks"][k] for k in first["sub_tasks"])]
        p = np.array([r["rate"] for r in rates])
        lo = np.array([r["ci95"][0] for r in rates])
        hi = np.array([r["ci95"][1] for r in rates])
        ax.bar(x + (i - (len(names) - 1) / 2) * width, p, width, yerr=[p - lo, hi - p], capsize=3, label=name)
    ax.set_xticks(x, labels)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95 % Wilson CI)")
    ax.set_title(title or f"{first['episodes']} episodes")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path, dpi=100)


def write_outputs(
    env: R1Env,
    results: Mapping[str, Rollouts],
    out: str | Path,
    *,
    extra: Mapping[str, Any] | None = None,
    title: str = "",
) -> dict[str, Any]:
    """``OUT/summary.json`` ({controller: report}), ``OUT/success.png`` and the videos of every controller's
    recorded episodes (``OUT/videos/<controller>_seed<S>_<success|failure>.mp4``); returns the reports."""
    from brs_jax.atomic import write_text_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reports = {}
    for name, ro in results.items():
        rep = ro.summary()
        rep["task"] = env.name
        if extra:
            rep.update(extra)
        videos = []
        for fr in ro.frames:
            ep = int(fr["seed"] - ro.seeds[0])
            outcome = "success" if ro.episodes["success"][ep] > 0 else "failure"
            path = render_episode(env, fr, out / "videos" / f"{name}_seed{fr['seed']}_{outcome}.mp4")
            videos.append(str(path.relative_to(out)))
        rep["videos"] = videos
        reports[name] = rep
    write_text_atomic(out / "summary.json", json.dumps(reports, indent=1))
    plot_success(reports, out / "success.png", title=title)
    return reports


def evaluate(
    env: R1Env,
    bundle: Bundle | None,
    *,
    episodes: int = 100,
    batch_size: int = 16,
    seed: int = DEFAULT_SEED,
    controllers: Sequence[str] = CONTROLLERS,
    start_idx: int = 0,
    action_repeat: int = 1,
    execute_steps: int = 0,
    max_steps: int | None = None,
    videos: int = 0,
    progress: bool = False,
    evaluator: Evaluator | None = None,
    vision_check: bool = False,
) -> dict[str, Rollouts]:
    """Evaluate ``controllers`` (a subset of ``policy``, ``noop``, ``expert``) on the same episodes.
    Pass ``evaluator`` to reuse a compiled one (e.g. for every seed of one model). ``vision_check`` adds the
    policy under the ``shuffled`` and ``zeroed`` views (``policy-shuffled``, ``policy-zeroed``)."""
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        raise ValueError(f"unknown controllers {unknown}; choose from {list(CONTROLLERS)}")
    if POLICY in controllers and bundle is None:
        raise ValueError("evaluating the policy needs a bundle")
    if evaluator is None:
        evaluator = Evaluator.for_bundle(
            env,
            bundle if POLICY in controllers else None,
            batch_size,
            baselines=[c for c in controllers if c != POLICY],
            start_idx=start_idx,
            action_repeat=action_repeat,
            execute_steps=execute_steps,
            max_steps=max_steps,
        )
    if vision_check and POLICY not in controllers:
        raise ValueError("the vision check evaluates the policy: keep 'policy' in the controllers")
    params = None if bundle is None else bundle.params
    results = {}
    for name in controllers:
        for view in VIEWS if vision_check and name == POLICY else (NORMAL,):
            ro = evaluator.run(name, params, episodes, seed, view=view, videos=videos, progress=progress)
            results[ro.controller] = ro
    return results


# --- the training callback ---------------------------------------------------------------------------------------
def sim_task_of_data(paths: Sequence[str]) -> tuple[str, dict[str, Any] | None]:
    """The simulated task (and its config as a dict) that ``brs_jax.sim.collect`` wrote into the first data
    file's root attributes."""
    from brs_jax.data import expand_paths, read_attrs

    files, _ = expand_paths(paths)
    if not files:
        raise ValueError(f"no data files in {list(paths)}")
    attrs = read_attrs(files[0])
    task = attrs.get("brs_jax_sim_task")
    if task is None:
        raise ValueError(
            f"{files[0]} has no brs_jax_sim_task attribute (not written by brs_jax.sim.collect); "
            "name the task: make_training_hook(task=...)"
        )
    cfg = attrs.get("brs_jax_sim_config")
    return str(task), (json.loads(cfg) if cfg is not None else None)


def make_env_for_data(paths: Sequence[str]) -> R1Env:
    """The environment the demonstrations in ``paths`` were collected in (task and config from the file)."""
    from brs_jax import config as config_lib

    task, cfg = sim_task_of_data(paths)
    cls = type(sim.default_config(task))
    return sim.make(task, config_lib.from_dict(cls, cfg) if cfg is not None else None)


def make_training_hook(
    *,
    task: str | None = None,
    episodes: int = HOOK_EPISODES,
    batch_size: int | None = None,
    seed: int = DEFAULT_SEED,
    start_idx: int = 0,
    max_steps: int | None = None,
    evaluator: Evaluator | None = None,
) -> Callable[[Any, Path], Callable[[int, Bundle], dict[str, float]]]:
    """A hook factory for ``eval.hooks`` or ``train(..., hooks=[factory(cfg, workdir)])``.

    Every call evaluates the current policy on the same ``episodes`` episodes (``seed`` …, batch
    ``batch_size``, default = ``episodes``) and returns ``success``, each sub-task's rate,
    ``episode_length`` and the mean safety counts per episode. The rollout program compiles on the first
    call and is reused by the later ones (the params are an argument of the compiled program). The task and
    its config are those the training data was collected with (``brs_jax_sim_task``/``brs_jax_sim_config``
    of the first data file) unless ``task`` is given; ``evaluator`` reuses an already compiled one that has
    a ``policy`` controller of this model.
    """

    def factory(cfg: Any, workdir: Path) -> Callable[[int, Bundle], dict[str, float]]:
        held = {"evaluator": evaluator}

        def hook(step: int, bundle: Bundle) -> dict[str, float]:
            if held["evaluator"] is None:
                env = sim.make(task) if task is not None else make_env_for_data(cfg.data.paths)
                held["evaluator"] = Evaluator.for_bundle(
                    env,
                    bundle,
                    batch_size or episodes,
                    baselines=(),
                    start_idx=start_idx,
                    max_steps=max_steps,
                )
            rep = held["evaluator"].run(POLICY, bundle.params, episodes, seed).summary()
            out = {"success": rep["entire_task_success"], **rep["sub_task_success"]}
            out["episode_length"] = rep["episode_length"]["mean"]
            return out | {k: v["mean_steps"] for k, v in rep["safety"].items()}

        return hook

    return factory


def training_hook(cfg: Any, workdir: Path) -> Callable[[int, Bundle], dict[str, float]]:
    """``eval.hooks=("brs_jax.evaluate:training_hook",)``: :func:`make_training_hook` with its defaults
    (16 episodes in one batch, the training data's task)."""
    return make_training_hook()(cfg, workdir)


# --- command line ---------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.evaluate",
        description=(
            "Closed-loop evaluation of an exported policy in the batched MJX simulator, beside a no-op "
            "policy and the scripted expert on the same episodes. Writes summary.json, success.png and "
            "videos to --out and prints a table."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "example:\n"
            "  python -m brs_jax.evaluate --bundle runs/qs/bundle --task wipe_table --episodes 100 --batch 16\n\n"
            "Episode i uses seed S + i (the collector's convention; its demonstrations use 0, 1, ...)."
        ),
    )
    p.add_argument("--bundle", help="inference bundle (python -m brs_jax.export); needed for 'policy'")
    p.add_argument("--task", required=True, choices=sorted(sim.TASKS), help="simulated task")
    p.add_argument("--episodes", type=int, default=100, help="episodes per controller (default 100)")
    p.add_argument("--batch", type=int, default=16, help="environments simulated together (default 16)")
    p.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help=f"first episode seed (default {DEFAULT_SEED})"
    )
    p.add_argument(
        "--videos", type=int, default=2, help="episodes per controller rendered to MP4 (default 2)"
    )
    p.add_argument("--out", default="eval", help="output directory (default ./eval)")
    p.add_argument(
        "--controllers",
        default=",".join(CONTROLLERS),
        help="comma-separated subset of policy,noop,expert (default: all three)",
    )
    p.add_argument(
        "--action-execute-start-idx",
        type=int,
        default=0,
        help="first chunk index executed after each re-plan (default 0: all T_a actions, the synchronous loop)",
    )
    p.add_argument(
        "--action-repeat", type=int, default=1, help="10 Hz steps each chunk action is held (default 1)"
    )
    p.add_argument(
        "--execute-steps",
        type=int,
        default=0,
        help="chunk actions executed before each re-plan (default 0: all from the start index on)",
    )
    p.add_argument(
        "--max-steps", type=int, default=None, help="steps per episode (default: the task's horizon)"
    )
    p.add_argument(
        "--vision-check",
        action="store_true",
        help="also run the policy with every environment's point cloud (or goal) and camera images swapped "
        "for another environment's at every step (policy-shuffled) and with an empty cloud and black images "
        "(policy-zeroed); needs --batch >= 2",
    )
    p.add_argument(
        "--temporal-ensemble",
        action="store_true",
        help="ACT bundles only: act at every step with the temporal ensemble of the chunks predicted for it "
        "(ACT's --temporal_agg) instead of executing each chunk to its end",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument(
        "overrides", nargs="*", metavar="path=value", help="task config overrides, as for brs_jax.sim.collect"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from absl import logging as absl_logging

    from brs_jax import config as config_lib
    from brs_jax.compile_cache import enable_compilation_cache

    absl_logging.set_verbosity(absl_logging.ERROR)
    enable_compilation_cache()
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    try:
        if POLICY in controllers and not args.bundle:
            raise ValueError(
                "--bundle is required to evaluate the policy (or drop 'policy' from --controllers)"
            )
        bundle = load_bundle(args.bundle) if args.bundle and POLICY in controllers else None
        task_config = config_lib.apply_overrides(sim.default_config(args.task), args.overrides)
        env = sim.make(args.task, with_bundle_cameras(task_config, bundle))
        evaluator = Evaluator.for_bundle(
            env, bundle, args.batch, baselines=[c for c in controllers if c != POLICY],
            start_idx=args.action_execute_start_idx, action_repeat=args.action_repeat,
            execute_steps=args.execute_steps, max_steps=args.max_steps,
            temporal_ensemble=args.temporal_ensemble,
        )  # fmt: skip
        print(f"compiling the rollout program (batch {args.batch}) ...", file=sys.stderr)
        evaluator.compile(None if bundle is None else bundle.params)
        print(f"compiled in {evaluator.compile_seconds:.0f} s", file=sys.stderr)
        results = evaluate(
            env, bundle, episodes=args.episodes, seed=args.seed, controllers=controllers, videos=args.videos,
            progress=not args.no_progress, evaluator=evaluator, vision_check=args.vision_check,
        )  # fmt: skip
    except (ValueError, KeyError, config_lib.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    extra = {"execution": {"action_execute_start_idx": args.action_execute_start_idx,
                           "action_repeat": args.action_repeat, "execute_steps": args.execute_steps,
                           "max_steps": evaluator.max_steps, "temporal_ensemble": args.temporal_ensemble},
             "bundle": args.bundle}  # fmt: skip
    reports = write_outputs(env, results, args.out, extra=extra, title=f"{args.task}, seeds {args.seed}+")
    print(eval_stats.format_table(reports))
    if args.vision_check:
        vc = vision_check_summary(reports)
        print(
            "vision check: entire-task success "
            + ", ".join(f"{v} {100 * r:.1f}%" for v, r in vc["success"].items())
            + "; share of the success removed: "
            + ", ".join(f"{v} {'n/a' if c is None else f'{100 * c:.0f}%'}" for v, c in vc["cut"].items())
        )
    print(
        f"wrote {Path(args.out) / 'summary.json'}, success.png and {sum(len(r['videos']) for r in reports.values())} videos"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
