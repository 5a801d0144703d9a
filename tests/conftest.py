"""Test-wide setup: CPU only, persistent compilation cache, deterministic numpy seeds per test."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np
import pytest

from brs_jax.compile_cache import enable_compilation_cache

enable_compilation_cache()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


# --- simulated tasks: a test module sets ``TASK = "<name>"`` and gets these, built once per module -----------
@pytest.fixture(scope="module")
def env(request: pytest.FixtureRequest):
    from brs_jax import sim

    return sim.make(request.module.TASK)


@pytest.fixture(scope="module")
def single(env):
    """Batch 1: the unbatched environment, jitted."""
    import jax

    return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def runner(env):
    """The task's scripted expert, batched and jitted (``brs_jax.sim.collect``)."""
    from brs_jax.sim import collect

    return collect.ExpertRunner.build(env)
