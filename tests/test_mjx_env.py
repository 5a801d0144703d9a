"""``brs_jax.mjx_env``, the env base, on a toy environment (a point mass on a slider): it imports no simulator
module, ``VmapWrapper`` is the per-environment step batched, ``AutoResetWrapper`` starts a new episode where
one ended and keeps the finished episode's metrics, and ``rollout`` is the step loop in one scan."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from brs_jax import mjx_env
from brs_jax.mjx_env import State

SLIDER = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <geom type="sphere" size="0.1" mass="1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator><motor joint="x" gear="1"/></actuator>
</mujoco>
"""


class Slider(mjx_env.MjxEnv):
    """Episodes of ``horizon`` steps from a random start; the reward is the position."""

    horizon = 3

    def __init__(self) -> None:
        self.config = None
        self.mj_model = mujoco.MjModel.from_xml_string(SLIDER)
        self.mjx_model = mjx.put_model(self.mj_model)

    def reset(self, rng: jax.Array) -> State:
        rng, k = jax.random.split(rng)
        data = mjx.make_data(self.mjx_model).replace(
            qpos=jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0)
        )
        zero = jnp.zeros((), jnp.float32)
        info = {"rng": rng, "step": jnp.zeros((), jnp.int32), "command": jnp.zeros(1)}
        return State(data, {"x": data.qpos}, zero, jnp.zeros((), bool), {"pushes": zero}, info)

    def step(self, state: State, action: jax.Array) -> State:
        data = mjx.step(self.mjx_model, state.data.replace(ctrl=action))
        step = state.info["step"] + 1
        metrics = {"pushes": state.metrics["pushes"] + (jnp.abs(action[0]) > 0)}
        info = {
            **state.info,
            "rng": jax.random.fold_in(state.info["rng"], step),
            "step": step,
            "command": action,
        }
        return State(data, {"x": data.qpos}, data.qpos[0], step >= self.horizon, metrics, info)


@pytest.fixture(scope="module")
def env() -> Slider:
    return Slider()


def _push(state: State, policy_state: Any, key: jax.Array) -> tuple[jax.Array, Any]:
    return jnp.ones(state.data.ctrl.shape) * policy_state, policy_state + 1.0


def test_importing_the_env_base_imports_no_simulator_module():
    code = "import sys, brs_jax.mjx_env; print(sorted(m for m in sys.modules if m.startswith('brs_jax.sim')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # mujoco.mjx may print a notice about its optional Warp backend first.
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


def test_the_base_class_wants_reset_and_step():
    class Half(mjx_env.MjxEnv):
        def reset(self, rng: jax.Array) -> State:
            raise AssertionError

    with pytest.raises(TypeError, match="step"):
        Half()


def test_vmap_wrapper_is_the_environment_step_batched(env):
    batched = mjx_env.VmapWrapper(env)
    assert batched.unwrapped is env and mjx_env.VmapWrapper(batched).unwrapped is env
    keys = jax.random.split(jax.random.key(0), 3)
    states = batched.reset(keys)
    actions = jnp.array([[0.0], [1.0], [-2.0]])
    nxt = batched.step(states, actions)
    assert nxt.data.qpos.shape == (3, 1) and nxt.done.shape == (3,)
    for b in range(3):
        one = env.step(env.reset(keys[b]), actions[b])
        np.testing.assert_allclose(nxt.data.qpos[b], one.data.qpos, rtol=1e-6)
        assert float(nxt.metrics["pushes"][b]) == float(one.metrics["pushes"])


def test_auto_reset_starts_a_new_episode_and_keeps_the_finished_metrics(env):
    auto = mjx_env.AutoResetWrapper(mjx_env.VmapWrapper(env))
    state = auto.reset(jax.random.split(jax.random.key(1), 2))
    assert np.all(np.asarray(state.info["episode_metrics"]["pushes"]) == 0)
    actions = jnp.array([[1.0], [0.0]])
    for _ in range(env.horizon - 1):
        state = auto.step(state, actions)
        assert not np.any(np.asarray(state.done))
    before = state
    state = auto.step(state, actions)
    assert np.all(np.asarray(state.done))
    # The new episode's first state, from the rng the last step left ...
    inner = before.replace(info={k: v for k, v in before.info.items() if k != "episode_metrics"})
    fresh = jax.vmap(env.reset)(jax.vmap(env.step)(inner, actions).info["rng"])
    np.testing.assert_array_equal(state.data.qpos, fresh.data.qpos)
    np.testing.assert_array_equal(state.info["step"], [0, 0])
    np.testing.assert_array_equal(state.metrics["pushes"], [0, 0])
    # ... and the finished episode's metrics.
    np.testing.assert_array_equal(state.info["episode_metrics"]["pushes"], [env.horizon, 0])


def test_rollout_is_the_step_loop_in_one_scan(env):
    state0 = env.reset(jax.random.key(2))
    final, pushes, traj = jax.jit(mjx_env.rollout, static_argnums=(0, 1, 4))(
        env, _push, 0.5, state0, 2, jax.random.key(3)
    )
    s, manual = state0, []
    for i in range(2):
        action, _ = _push(s, 0.5 + i, None)
        manual.append((s.obs["x"], action))
        s = env.step(s, action)
    assert float(pushes) == 2.5
    np.testing.assert_allclose(final.data.qpos, s.data.qpos, rtol=1e-6)
    np.testing.assert_allclose(traj["obs"]["x"], np.stack([m[0] for m in manual]), rtol=1e-6)
    np.testing.assert_array_equal(traj["action"], np.stack([m[1] for m in manual]))
    np.testing.assert_array_equal(traj["command"], traj["action"])
    np.testing.assert_array_equal(traj["done"], [False, False])
    assert traj["reward"].shape == (2,) and traj["metrics"]["pushes"].tolist() == [1.0, 2.0]
