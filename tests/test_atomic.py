"""The atomic-write helper every file writer uses: whole or nothing, permissions, overwrite, no jax."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from brs_jax.atomic import FILE_MODE, atomic_open, atomic_path, write_text_atomic


def _listing(directory) -> list[str]:
    return sorted(os.listdir(directory))


def test_a_failure_mid_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    path = tmp_path / "out.json"
    write_text_atomic(path, "old")
    with pytest.raises(RuntimeError, match="disk full"), atomic_open(path) as f:
        f.write("half of the new")
        f.flush()
        raise RuntimeError("disk full")
    assert path.read_text() == "old"
    assert _listing(tmp_path) == ["out.json"]


def test_a_failure_before_the_first_write_creates_nothing(tmp_path):
    path = tmp_path / "sub" / "new.bin"
    with pytest.raises(KeyboardInterrupt), atomic_path(path) as tmp:
        assert os.path.dirname(tmp) == str(tmp_path / "sub")  # beside the target: the rename is atomic
        raise KeyboardInterrupt
    assert _listing(tmp_path / "sub") == []


def test_the_new_content_appears_whole_and_only_when_the_block_ends(tmp_path):
    path = tmp_path / "data.bin"
    write_text_atomic(path, "old")
    with atomic_open(path, "wb") as f:
        f.write(b"new content")
        f.flush()
        assert path.read_text() == "old"  # a reader meanwhile sees the old file
    assert path.read_bytes() == b"new content"
    assert _listing(tmp_path) == ["data.bin"]


def test_new_and_replaced_files_are_readable_by_others(tmp_path):
    path = tmp_path / "calibration.json"
    write_text_atomic(path, "{}")
    assert os.stat(path).st_mode & 0o777 == FILE_MODE == 0o644
    os.chmod(path, 0o600)
    write_text_atomic(path, '{"a": 1}')
    assert os.stat(path).st_mode & 0o777 == 0o644
    assert path.read_text() == '{"a": 1}'


def test_overwrite_through_a_path_written_by_another_library(tmp_path):
    path = tmp_path / "arrays.npz"
    for value in (1.0, 2.0):
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, x=np.full(3, value))
        assert np.load(path)["x"].tolist() == [value] * 3
    assert _listing(tmp_path) == ["arrays.npz"]


def test_only_write_modes_are_accepted(tmp_path):
    with (
        pytest.raises(ValueError, match="mode must be 'w' or 'wb', got 'a'"),
        atomic_open(tmp_path / "x", "a"),
    ):
        pass
    assert _listing(tmp_path) == []


def test_importing_it_imports_no_jax():
    code = "import sys, brs_jax.atomic; print('jax' in sys.modules, 'numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
