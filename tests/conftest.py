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
