"""The batched MJX simulator of the Galaxea R1: model, controllers, tasks, experts, point clouds, collection,
rendering. Environments are built by name with ``make`` (``registry.py``); they build on the env base
``brs_jax.mjx_env``."""

import contextlib
import os
import sys

# Offscreen rendering without a display (render.py); must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

# mujoco.mjx prints a notice to stdout when the optional Warp backend is absent; keep stdout for results
# (the collector's and the benchmark's JSON lines).
with contextlib.redirect_stdout(sys.stderr):
    from mujoco import mjx  # noqa: F401

from brs_jax.sim.registry import TASKS, default_config, make, make_expert

__all__ = ["TASKS", "default_config", "make", "make_expert"]
