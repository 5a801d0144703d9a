"""What a training run tells its user: a progress bar (loss, steps/s, ETA), TensorBoard event files, a CSV of
every metric and the resolved config as JSON, all in the run's workdir.

In a multi-host run only the primary process logs: the others make a ``MetricsWriter(enabled=False)``,
whose methods do nothing.
"""

from __future__ import annotations

import csv
import io
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tqdm

from brs_jax import config as config_lib
from brs_jax.atomic import write_text_atomic

CSV_NAME = "metrics.csv"
CSV_HEADER = ("step", "wall_time", "name", "value")
CONFIG_NAME = "config.json"


def write_config(workdir: str | Path, cfg: Any) -> Path:
    """Save the resolved experiment config (every field, overrides applied) as ``config.json``."""
    path = Path(workdir) / CONFIG_NAME
    write_text_atomic(path, config_lib.to_json(cfg))
    return path


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of a run's ``metrics.csv`` (long format: one row per (step, metric))."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _csv_text(rows: list[list[str]]) -> str:
    text = io.StringIO()
    w = csv.writer(text)
    w.writerow(CSV_HEADER)
    w.writerows(rows)
    return text.getvalue()


def _valid_row(row: list[str]) -> bool:
    if len(row) != len(CSV_HEADER) or not row[2]:
        return False
    try:
        int(row[0]), float(row[1]), float(row[3])
    except ValueError:
        return False
    return True


# Metrics a checkpoint holds (its validation metrics), by step: (wall time of the save, {name: value}).
SavedMetrics = Mapping[int, tuple[float, Mapping[str, float]]]


def repair_csv(path: str | Path, start_step: int, saved: SavedMetrics | None = None) -> str:
    """Make ``path`` a well-formed ``metrics.csv`` holding only the rows of steps ≤ ``start_step`` (the
    checkpoint a run resumes from), whatever a killed run left: no file or a 0-byte one (killed before the
    first row), a missing header, a half-written last line, unreadable lines. Rows of ``saved`` (the
    checkpoints' metrics) that the file lacks are put back. Rewritten atomically, and only when something
    changes; returns what was repaired ("" if nothing)."""
    path = Path(path)
    existed = path.exists()
    text = path.read_bytes().decode("utf-8", errors="replace") if existed else ""
    lines = text.splitlines()
    header = lines[:1] == [",".join(CSV_HEADER)]
    body = lines[1:] if header else lines
    # A last line without its newline was cut short by a kill, and so may its value be.
    partial = body[-1:] if text and not text.endswith("\n") else []
    rows = list(csv.reader(body[: len(body) - len(partial)]))
    valid = [r for r in rows if _valid_row(r)]
    kept = [r for r in valid if int(r[0]) <= start_step]
    have = {(int(r[0]), r[2]) for r in kept}
    restored = [[str(step), f"{t:.3f}", name, repr(float(v))]
                for step, (t, metrics) in sorted((saved or {}).items()) if step <= start_step
                for name, v in metrics.items() if (step, name) not in have]  # fmt: skip
    done = []
    if existed and not header:
        done.append("added the missing header" + (" to the empty file" if not text else ""))
    if partial or len(valid) < len(rows):
        done.append(f"dropped {len(partial) + len(rows) - len(valid)} unreadable or half-written line(s)")
    if len(kept) < len(valid):
        done.append(f"dropped {len(valid) - len(kept)} row(s) after step {start_step}")
    if restored:
        done.append(f"restored {len(restored)} row(s) from the checkpoints")
    if done or not existed:
        merged = sorted(kept + restored, key=lambda r: int(r[0]))  # stable: a step's rows keep their order
        write_text_atomic(path, _csv_text(merged))
    return "; ".join(done)


class MetricsWriter:
    """Progress bar + TensorBoard + CSV for one run.

    Steps count completed optimizer updates (the number a checkpoint is named by). On resume from step ``k``
    the rows and events of steps after ``k`` that the interrupted run had written are dropped, so the logs
    read like one uninterrupted run; a CSV a kill left damaged is repaired (:func:`repair_csv`), with the
    checkpoints' ``saved_metrics`` put back where its rows were lost.
    """

    def __init__(
        self,
        workdir: str | Path,
        *,
        start_step: int,
        total_steps: int,
        enabled: bool = True,
        saved_metrics: SavedMetrics | None = None,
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
        # The header is on disk before anything can be appended: a run killed at any moment (even while its
        # first step compiles) leaves a file a resume reads.
        repaired = repair_csv(self._csv_path, start_step, saved_metrics)
        self._csv_file = open(self._csv_path, "a", newline="")  # noqa: SIM115 - closed in close()
        self._csv = csv.writer(self._csv_file)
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
        if repaired:
            self.message(f"{self._csv_path}: {repaired}")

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
