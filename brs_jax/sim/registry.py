"""The simulated tasks by name: their environment class and their scripted expert (as Playground's registry).

    from brs_jax import sim
    env = sim.make("put_box_on_shelf")             # or make(name, default_config(name) with changes)
    expert = sim.make_expert(env)                  # init(state), act(state, expert_state, key)

Both columns are imported on first use, so listing the tasks (``sorted(TASKS)`` for a CLI's choices) costs
nothing. A new task is one module under ``sim/tasks/`` and one row here.
"""

from __future__ import annotations

import dataclasses
import importlib
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from brs_jax.sim.env_base import R1Env
    from brs_jax.sim.experts import Expert


@dataclasses.dataclass(frozen=True)
class TaskEntry:
    """Where a task's pieces live, as ``"module:attribute"``."""

    env: str  # the R1Env subclass
    expert: str  # its expert builder, ``(env) -> Expert``


TASKS: types.MappingProxyType[str, TaskEntry] = types.MappingProxyType(
    {
        "wipe_table": TaskEntry(
            "brs_jax.sim.tasks.wipe_table:WipeTable", "brs_jax.sim.experts:wipe_table_expert"
        ),
        # lift_box runs the box expert's first five phases, approaching along the line of sight; the episode
        # ends once the box is up.
        "lift_box": TaskEntry("brs_jax.sim.tasks.lift_box:LiftBox", "brs_jax.sim.experts:lift_box_expert"),
        "put_box_on_shelf": TaskEntry(
            "brs_jax.sim.tasks.put_box_on_shelf:PutBoxOnShelf", "brs_jax.sim.experts:put_box_on_shelf_expert"
        ),
    }
)


def _entry(task_name: str) -> TaskEntry:
    if task_name not in TASKS:
        raise KeyError(f"unknown task {task_name!r}; available: {sorted(TASKS)}")
    return TASKS[task_name]


def _load(where: str) -> Any:
    module, attr = where.split(":")
    return getattr(importlib.import_module(module), attr)


def _task_class(task_name: str) -> type[R1Env]:
    return _load(_entry(task_name).env)


def default_config(task_name: str) -> Any:
    """The task's default config (a frozen dataclass; override fields with ``brs_jax.config``)."""
    return _task_class(task_name).default_config()


def make(task_name: str, config: Any = None) -> R1Env:
    """Build a task's environment (compiles its MJCF and puts it on the device)."""
    cls = _task_class(task_name)
    if config is not None and not isinstance(config, cls.config_class):
        raise TypeError(
            f"make({task_name!r}): config must be a {cls.config_class.__name__}, got {type(config).__name__}; "
            f"start from default_config({task_name!r})"
        )
    return cls(config)


def make_expert(env: Any) -> Expert:
    """The scripted expert of ``env``'s task (``env`` an environment of ``make`` or a wrapper of one)."""
    env = env.unwrapped
    if env.name not in TASKS:
        raise KeyError(f"no expert for task {env.name!r}; available: {sorted(TASKS)}")
    return _load(TASKS[env.name].expert)(env)
