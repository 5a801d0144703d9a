"""Statistics of closed-loop evaluations: success rates with Wilson 95 % intervals, safety and length
summaries of per-episode results, and the text table the evaluator and the quick start print.

Pure numpy (no jax), so reports can be recomputed from a saved ``episodes`` record anywhere.

Why Wilson: with 16–100 episodes and rates near 0 or 1 (a no-op policy, an expert), the normal
approximation's interval leaves [0, 1] or collapses to a point; Wilson's score interval does neither and keeps
close to the nominal 95 % coverage at these sizes (Brown, Cai & DasGupta 2001).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / n`` (default: 95 %)."""
    if n <= 0:
        raise ValueError(f"wilson_interval needs n > 0 episodes, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes={successes} outside [0, n={n}]")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # Clamp rounding only: the exact interval is inside [0, 1] and contains p.
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def rate(flags: Sequence[bool] | np.ndarray) -> dict[str, Any]:
    """``{"rate", "ci95": [lo, hi], "count", "episodes"}`` of a boolean per-episode outcome."""
    flags = np.asarray(flags, bool)
    k, n = int(flags.sum()), int(flags.size)
    lo, hi = wilson_interval(k, n)
    return {"rate": k / n, "ci95": [lo, hi], "count": k, "episodes": n}


def summarize(
    episodes: Mapping[str, np.ndarray], sub_tasks: Sequence[str], safety: Sequence[str]
) -> dict[str, Any]:
    """The report of one controller from per-episode arrays (each (N,)): ``success``, every sub-task flag
    and safety counter (values at the episode's end), ``length`` (policy steps until done).

    Returns ``entire_task_success`` (rate), ``entire_task`` (rate with its interval), ``sub_tasks`` (name →
    rate with interval), ``sub_task_success`` (name → rate), ``safety`` (name → mean violating steps per
    episode and the episodes with any, with interval), ``episode_length`` (mean, median, min, max) and
    ``episodes`` (N).
    """
    n = len(np.asarray(episodes["success"]))
    if n == 0:
        raise ValueError("summarize needs at least one episode")
    entire = rate(np.asarray(episodes["success"]) > 0)
    subs = {k: rate(np.asarray(episodes[k]) > 0) for k in sub_tasks}
    safe = {}
    for k in safety:
        counts = np.asarray(episodes[k], np.float64)
        safe[k] = {"mean_steps": float(counts.mean()), "episodes_with_any": rate(counts > 0)}
    length = np.asarray(episodes["length"], np.float64)
    return {
        "episodes": n,
        "entire_task_success": entire["rate"],
        "entire_task": entire,
        "sub_task_success": {k: v["rate"] for k, v in subs.items()},
        "sub_tasks": subs,
        "safety": safe,
        "episode_length": {
            "mean": float(length.mean()),
            "median": float(np.median(length)),
            "min": int(length.min()),
            "max": int(length.max()),
        },
    }


def _pct(r: Mapping[str, Any]) -> str:
    lo, hi = r["ci95"]
    return f"{100 * r['rate']:5.1f}% [{100 * lo:4.1f}, {100 * hi:5.1f}]"


def format_table(reports: Mapping[str, Mapping[str, Any]]) -> str:
    """A fixed-width table: one column per controller (``summarize`` reports), rows for the entire task,
    each sub-task (rate and 95 % interval), the safety counters and the episode length."""
    names = list(reports)
    first = reports[names[0]]
    rows: list[tuple[str, list[str]]] = [("episodes", [str(reports[c]["episodes"]) for c in names])]
    rows.append(("entire task", [_pct(reports[c]["entire_task"]) for c in names]))
    for k in first["sub_tasks"]:
        rows.append((f"  {k}", [_pct(reports[c]["sub_tasks"][k]) for c in names]))
    for k in first["safety"]:
        rows.append(
            (
                f"{k} (steps/ep, % eps)",
                [
                    f"{reports[c]['safety'][k]['mean_steps']:5.2f}, "
                    f"{100 * reports[c]['safety'][k]['episodes_with_any']['rate']:3.0f}%"
                    for c in names
                ],
            )
        )
    rows.append(("episode length (mean)", [f"{reports[c]['episode_length']['mean']:.1f}" for c in names]))
    width0 = max(len(r[0]) for r in rows)
    widths = [max(len(c), *(len(r[1][i]) for r in rows)) for i, c in enumerate(names)]
    line = lambda label, cells: "  ".join(  # noqa: E731
        [label.ljust(width0), *(cell.rjust(w) for cell, w in zip(cells, widths))]
    )
    out = [line("", names), line("-" * width0, ["-" * w for w in widths])]
    out += [line(label, cells) for label, cells in rows]
    return "\n".join(out)
