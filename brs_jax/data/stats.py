"""Normalisation statistics of a dataset: the reference normalisation of its task (``NormStats.reference``) with
``observed`` filled with per-key data statistics, in one pass over the low-dimensional fields (point clouds are
never read). The trainer saves the result with every checkpoint.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from brs_jax import layout
from brs_jax.data.h5io import DataError, expand_paths, list_episodes
from brs_jax.data.lowdim import LowDim, read_lowdim
from brs_jax.normalize import NormStats


@dataclasses.dataclass
class _Moments:
    """Running count/mean/M2 (Chan et al.'s parallel update, stable in float64) and min/max per column."""

    count: int = 0
    mean: np.ndarray | None = None
    m2: np.ndarray | None = None
    low: np.ndarray | None = None
    high: np.ndarray | None = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(len(x), -1)
        if len(x) == 0:
            return
        n, mean = len(x), x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        if self.count == 0:
            self.count, self.mean, self.m2, self.low, self.high = n, mean, m2, x.min(0), x.max(0)
            return
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + m2 + delta**2 * self.count * n / total
        self.count = total
        self.low, self.high = np.minimum(self.low, x.min(0)), np.maximum(self.high, x.max(0))

    def summary(self) -> dict[str, Any]:
        return {
            "shape": [len(self.mean)],
            "count": self.count,
            "min": self.low.tolist(),
            "max": self.high.tolist(),
            "mean": self.mean.tolist(),
            "std": np.sqrt(self.m2 / self.count).tolist(),
        }


def observed_stats(episodes: Iterable[LowDim]) -> dict[str, dict[str, Any]]:
    """Per-key statistics in robot units: ``prop/<PROP_KEY>``, ``action/<ACTION_KEY>`` and ``goal``."""
    moments: dict[str, _Moments] = {}
    for ep in episodes:
        for k in layout.PROP_KEYS:
            moments.setdefault(f"prop/{k}", _Moments()).add(ep.prop[k])
        for k in layout.ACTION_KEYS:
            moments.setdefault(f"action/{k}", _Moments()).add(ep.action[k])
        if ep.goal is not None:
            moments.setdefault("goal", _Moments()).add(ep.goal)
    return {k: m.summary() for k, m in moments.items() if m.count}


def check_goal_width(stats: NormStats, goal_width: int | None, where: str) -> None:
    """The data's goal (or its absence) must match the goal normalisation of the task."""
    if goal_width is None:
        return
    if stats.goal is None:
        raise DataError(
            f"{where}: the data has {goal_width}-d 'obs/goal' but the task spec has no goal range "
            "(TaskSpec.goal_low/goal_high); use a task spec with a goal range"
        )
    if stats.goal.width != goal_width:
        raise DataError(
            f"{where}: 'obs/goal' is {goal_width}-d but the task's goal range is {stats.goal.width}-d"
        )


def norm_stats_from_lowdim(
    episodes: Sequence[LowDim], task_spec: layout.TaskSpec, *, source: str = "", where: str = "dataset"
) -> NormStats:
    stats = NormStats.reference(task_spec, source=source)
    widths = {None if ep.goal is None else int(ep.goal.shape[1]) for ep in episodes}
    for w in widths:
        check_goal_width(stats, w, where)
    return stats.replace(observed=observed_stats(episodes))


def compute_norm_stats(paths: Sequence[str], task_spec: layout.TaskSpec) -> NormStats:
    """``NormStats.reference(task_spec)`` with ``observed`` filled from every episode of ``paths`` (files,
    directories or globs; both layouts)."""
    files, _ = expand_paths(paths)
    if not files:
        raise DataError(f"no data files in {list(paths)}")
    refs = [ref for f in files for ref in list_episodes(f)]
    episodes = [read_lowdim(ref) for ref in refs]
    source = f"brs_jax.data.compute_norm_stats: {len(files)} file(s), {len(refs)} episode(s), " + (
        f"{sum(ep.length for ep in episodes)} steps"
    )
    return norm_stats_from_lowdim(episodes, task_spec, source=source, where=files[0])
