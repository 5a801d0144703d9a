"""Figures for reports (evaluation bars, the ablation plot, point-cloud and action views): matplotlib on the
headless Agg backend, written atomically so that a reader never sees half a PNG."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (imported lazily: most of brs-jax never plots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, *, dpi: float = 100, tight: bool = True) -> Path:
    """Write ``fig`` as a PNG to ``path`` (parents created) through a temp file and a rename, then close it."""
    from brs_jax.data.h5io import temp_path_beside

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_beside(str(path))
    try:
        fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
        os.replace(tmp, path)
    finally:
        pyplot().close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
