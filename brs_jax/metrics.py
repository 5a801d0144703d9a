"""What a training run tells its user: a progress bar (loss, steps/s, ETA), TensorBoard event files, a CSV of
every metric and the resolved config as JSON, all in the run's workdir.

In a multi-host run only the primary process logs: the others make a ``MetricsWriter(enabled=False)``,
whose methods do nothing.
"""

from __future__ import annotations

import csv
import io
import os
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tqdm

from brs_jax import config as config_lib

CSV_NAME = "metrics.csv"
CSV_HEADER = ("step", "wall_time", "name", "value")
CONFIG_NAME = "config.json"


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write a small text file via temp file + rename, so a crash never leaves half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_config(workdir: str | Path, cfg: Any) -> Path:
    """Save the resolved experiment config (every field, overrides applied) as ``config.json``."""
    path = Path(workdir) / CONFIG_NAME
    write_text_atomic(path, config_lib.to_json(cfg))
    return path


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of a run's ``metrics.csv`` (long format: one row per (step, metric))."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class MetricsWriter:
    """Progress bar + TensorBoard + CSV for one run.

    Steps count completed optimizer updates (the number a checkpoint is named by). On resume from step ``k``
    the rows and events of steps after ``k`` that the interrupted run had written are dropped, so the logs
    read like one uninterrupted run.
    """

    def __init__(
        self,
        workdir: str | Path,
        *,
        start_step: int,
        total_steps: int,
        enabled: bool = True,
    ) -> None:
        self.enabled = enabled
        self.workdir = Path(workdir)
        self._tb = None
        self._csv = None
        self._bar = None
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        self._csv_path = self.workdir / CSV_NAME
        self._truncate_csv(start_step)
        new = not self._csv_path.exists()
        self._csv_file = open(self._csv_path, "a", newline="")  # noqa: SIM115 - closed in close()
        self._csv = csv.writer(self._csv_file)
        if new:
            self._csv.writerow(CSV_HEADER)
        # purge_step hides events of steps >= start_step + 1 left behind by an interrupted run.
        self._tb = SummaryWriter(str(self.workdir), purge_step=start_step + 1 if start_step else None)
        self._bar = tqdm.tqdm(
            total=total_steps,
            initial=start_step,
            unit="step",
            dynamic_ncols=True,
            file=sys.stderr,
            mininterval=0.5 if sys.stderr.isatty() else 30.0,  # a log file gets a line every 30 s
            smoothing=0.1,
        )

    def _truncate_csv(self, start_step: int) -> None:
        if not self._csv_path.exists():
            return
        rows = read_csv(self._csv_path)
        kept = [r for r in rows if int(r["step"]) <= start_step]
        if len(kept) == len(rows):
            return
        text = io.StringIO()
        w = csv.DictWriter(text, fieldnames=CSV_HEADER)
        w.writeheader()
        w.writerows(kept)
        write_text_atomic(self._csv_path, text.getvalue())

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        """Log scalar metrics of ``step`` to TensorBoard and the CSV."""
        if not self.enabled:
            return
        now = time.time()
        for name, value in metrics.items():
            v = float(value)
            self._tb.add_scalar(name, v, step, walltime=now)
            self._csv.writerow((step, f"{now:.3f}", name, repr(v)))
        self._csv_file.flush()

    def progress(self, step: int, loss: float) -> None:
        """Move the bar to ``step`` and show the latest loss; tqdm supplies steps/s and the ETA."""
        if not self.enabled:
            return
        self._bar.set_postfix(loss=f"{loss:.4g}", refresh=False)
        self._bar.update(step - self._bar.n)

    def message(self, text: str) -> None:
        """A line of text on stderr, above the bar (primary process only)."""
        if self.enabled:
            self._bar.write(text, file=self._bar.fp)

    def close(self) -> None:
        if not self.enabled:
            return
        self._bar.close()
        self._tb.close()
        self._csv_file.close()
        self.enabled = False
