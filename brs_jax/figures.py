"""Figures for reports (evaluation bars, the ablation plot, point-cloud and action views): matplotlib on the
headless Agg backend, written atomically so that a reader never sees half a PNG."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from brs_jax.atomic import atomic_path


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (imported lazily: most of brs-jax never plots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, *, dpi: float = 100, tight: bool = True) -> Path:
    """Write ``fig`` as a PNG to ``path`` (parents created) atomically (``brs_jax.atomic``), then close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
    finally:
        pyplot().close(fig)
    return path
