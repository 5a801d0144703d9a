"""The functional environment base, as in MuJoCo Playground: ``State``, the ``MjxEnv`` base class, the
wrappers that add batching and auto-reset, and ``rollout``.

    from brs_jax import sim
    env = sim.make("wipe_table")                   # a task of the registry (brs_jax.sim.registry)
    state = jax.jit(env.reset)(jax.random.key(0))  # State: data, obs, reward, done, metrics, info
    state = jax.jit(env.step)(state, action21)     # one policy step
    batched = VmapWrapper(env)                     # reset(keys (B,)), step(states, actions (B, ...))

An ``MjxEnv`` works on one environment; batching lives only in the wrappers. This module knows no robot and
no task: the R1 environment (``brs_jax.sim.env_base``) and the tasks (``brs_jax.sim.tasks``) build on it.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

__all__ = ["AutoResetWrapper", "MjxEnv", "State", "VmapWrapper", "Wrapper", "rollout"]


@struct.dataclass
class State:
    """One environment's state (a pytree): the MJX data, the observation dict, the step's reward, whether
    the episode ended, the episode's metrics and everything else the environment carries (``info``)."""

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class MjxEnv(abc.ABC):
    """An environment on MJX: pure ``reset(rng) -> State`` and ``step(state, action) -> State`` (jit them at
    the call site). A subclass compiles its model in ``__init__`` and keeps the host and device copies."""

    config: Any
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh, randomised episode."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """One step with ``action``."""

    @property
    def unwrapped(self) -> MjxEnv:
        return self


class Wrapper:
    """Forwards everything it does not override to the wrapped environment."""

    def __init__(self, env: MjxEnv | Wrapper) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> MjxEnv:
        return self.env.unwrapped


class VmapWrapper(Wrapper):
    """A batch of independent environments: ``reset(keys (B,))``, ``step(states, actions (B, ...))``."""

    def reset(self, rng: jax.Array) -> State:
        return jax.vmap(self.env.reset)(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)


class AutoResetWrapper(Wrapper):
    """Starts a new episode where one ended, from ``info['rng']``. The returned state of that step is the new
    episode's first state with ``done`` True; the finished episode's metrics are in
    ``info['episode_metrics']`` (which always holds the metrics of the latest finished episode, zeros before
    the first)."""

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
    env: MjxEnv | Wrapper,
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
    where ``obs`` is the observation the action was chosen from and ``command`` the environment's
    ``info['command']`` after the step.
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
