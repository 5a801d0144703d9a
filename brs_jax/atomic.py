"""Atomic file writes: a reader, and a crash, see the old file or the complete new one, never half of one.

Every writer of brs-jax that replaces a file (configs and metrics, normalisation statistics, HDF5 datasets,
calibrations, state dicts, figures) goes through :func:`atomic_path`: the content is written to a temp file
in the target's directory (the same file system, so the rename is atomic), the file is fsynced, renamed
onto the target with ``os.replace`` and the directory is fsynced so that the rename survives a power cut;
an exception leaves the old file as it was and removes the temp file. New files are ``0o644`` (readable by
others, as a normally created file; ``mkstemp`` alone would make them ``0o600``).

Standard library only: the data and hardware layers use it without importing jax.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from typing import IO

FILE_MODE = 0o644


def temp_path_beside(path: str | os.PathLike) -> str:
    """A new, empty temp file (mode :data:`FILE_MODE`) in the directory of ``path``, named after it."""
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(
        dir=os.path.dirname(os.path.abspath(path)), prefix=f".{os.path.basename(path)}.", suffix=".tmp"
    )
    os.close(fd)
    os.chmod(tmp, FILE_MODE)
    return tmp


def _fsync_directory(directory: str) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temp path beside ``path`` (parents created) for the caller to write; when the block ends
    normally the temp file becomes ``path``, when it raises ``path`` is untouched and the temp file gone."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = temp_path_beside(path)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_directory(directory)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """:func:`atomic_path` with the temp file opened in ``mode`` (``"w"`` or ``"wb"``)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open({os.fspath(path)!r}): mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        yield f


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` with ``text`` atomically."""
    with atomic_open(path) as f:
        f.write(text)
