"""Functional environments of the simulated R1 (MuJoCo Playground style): the task registry, ``make``, and
the wrappers that add batching and auto-reset.

    env = make("wipe_table")                      # or make("put_box_on_shelf", config)
    state = jax.jit(env.reset)(jax.random.key(0))  # State: data, obs, reward, done, metrics, info
    state = jax.jit(env.step)(state, action21)     # one 10 Hz policy step, normalised action
    batched = VmapWrapper(env)                     # reset(keys (B,)), step(states, actions (B, 21))

Every environment carries ``task_spec`` (a ``layout.TaskSpec``) and ``norm_stats``
(``NormStats.reference(task_spec)``), so a policy trained on its demonstrations normalises as the data did.
Batching lives only in the wrappers; an ``Env`` works on one environment.
"""

from __future__ import annotations

import importlib
import types
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from brs_jax.sim.env_base import R1Env, State

Env = R1Env

# name -> "module:Class"; imported on first use so that listing tasks costs nothing.
TASKS: types.MappingProxyType[str, str] = types.MappingProxyType(
    {
        "wipe_table": "brs_jax.sim.tasks.wipe_table:WipeTable",
        "lift_box": "brs_jax.sim.tasks.lift_box:LiftBox",
        "put_box_on_shelf": "brs_jax.sim.tasks.put_box_on_shelf:PutBoxOnShelf",
    }
)

__all__ = ["TASKS", "AutoResetWrapper", "Env", "State", "VmapWrapper", "default_config", "make", "rollout"]


def _task_class(task_name: str) -> type[R1Env]:
    if task_name not in TASKS:
        raise KeyError(f"unknown task {task_name!r}; available: {sorted(TASKS)}")
    module, cls = TASKS[task_name].split(":")
    return getattr(importlib.import_module(module), cls)


def default_config(task_name: str) -> Any:
    """The task's default config (a frozen dataclass; override fields with ``brs_jax.config``)."""
    return _task_class(task_name).config_class()


def make(task_name: str, config: Any = None) -> R1Env:
    """Build a task's environment (compiles its MJCF and puts it on the device)."""
    cls = _task_class(task_name)
    if config is not None and not isinstance(config, cls.config_class):
        raise TypeError(
            f"make({task_name!r}): config must be a {cls.config_class.__name__}, got {type(config).__name__}; "
            f"start from default_config({task_name!r})"
        )
    return cls(config)


class Wrapper:
    """Forwards everything it does not override to the wrapped environment."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> R1Env:
        return self.env.unwrapped if isinstance(self.env, Wrapper) else self.env


class VmapWrapper(Wrapper):
    """A batch of independent environments: ``reset(keys (B,))``, ``step(states, actions (B, 21))``."""

    def reset(self, rng: jax.Array) -> State:
        return jax.vmap(self.env.reset)(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)


class AutoResetWrapper(Wrapper):
    """Starts a new episode where one ended. The returned state of that step is the new episode's first
    state with ``done`` True; the finished episode's metrics are in ``info['episode_metrics']`` (which always
    holds the metrics of the latest finished episode, zeros before the first)."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return state.replace(info={**state.info, "episode_metrics": state.metrics})

    def step(self, state: State, action: jax.Array) -> State:
        episode_metrics = state.info["episode_metrics"]
        inner = state.replace(info={k: v for k, v in state.info.items() if k != "episode_metrics"})
        nxt = self.env.step(inner, action)
        fresh = self.env.reset(nxt.info["rng"])

        def pick(a: jax.Array, b: jax.Array) -> jax.Array:
            done = jnp.reshape(nxt.done, nxt.done.shape + (1,) * (a.ndim - nxt.done.ndim))
            return jnp.where(done, a, b)

        out = jax.tree.map(pick, fresh, nxt)
        episode_metrics = jax.tree.map(pick, nxt.metrics, episode_metrics)
        return out.replace(done=nxt.done, info={**out.info, "episode_metrics": episode_metrics})


def rollout(
    env: Any,
    policy: Callable[[State, Any, jax.Array], tuple[jax.Array, Any]],
    policy_state: Any,
    state: State,
    num_steps: int,
    rng: jax.Array,
) -> tuple[State, Any, dict[str, Any]]:
    """Run ``num_steps`` policy steps inside one ``lax.scan`` (jit it at the call site).

    ``policy(state, policy_state, key) -> (action, policy_state)``; works for one or a batch of
    environments as long as ``env`` and ``policy`` agree. Returns the final state, the final policy state and
    the per-step trajectory ``{"obs", "action", "command", "done", "metrics", "reward"}`` stacked on axis 0,
    where ``obs`` is the observation the action was chosen from.
    """

    def body(carry: tuple, key: jax.Array) -> tuple[tuple, dict[str, Any]]:
        s, ps = carry
        action, ps = policy(s, ps, key)
        nxt = env.step(s, action)
        out = {
            "obs": s.obs,
            "action": action,
            "command": nxt.info["command"],
            "done": nxt.done,
            "metrics": nxt.metrics,
            "reward": nxt.reward,
        }
        return (nxt, ps), out

    keys = jax.random.split(rng, num_steps)
    (state, policy_state), traj = jax.lax.scan(body, (state, policy_state), keys)
    return state, policy_state, traj
