"""Reading and (atomically) writing BRS HDF5 files in the reference layouts.

An *episode* is a flat dict ``{path inside the episode group: array}``, e.g.
``{"obs/joint_state/left_arm/joint_position": (T, 6), "action/mobile_base": (T, 3), ...}``; every array has
the episode length T as its leading dimension. The same dict is written as a ``demo_i`` group of a training
file or as the root of a recording, so the two layouts share one episode representation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import h5py
import numpy as np

from brs_jax.atomic import atomic_path
from brs_jax.data import keys

Episode = dict[str, np.ndarray]


class DataError(ValueError):
    """Bad or unreadable data: the message names the file, the key, what was expected and what was found."""


class DataReadError(DataError):
    """h5py could not read an object of a file (a corrupt object header, a damaged chunk): names the file,
    the episode (the ``demo_*`` group, "" for a recording) and the key that failed."""

    def __init__(self, file: str, episode: str, key: str, cause: BaseException) -> None:
        self.file, self.episode, self.key, self.cause = file, episode, key, cause
        where = f"{file}:{episode}" if episode else file
        super().__init__(
            f"{where} [{key or '/'}]: unreadable ({type(cause).__name__}: {cause}); the file is corrupt: "
            "copy or record it again, or leave it out of data.paths"
        )


# What h5py raises for damaged files, depending on where the damage is: KeyError (opening an object),
# RuntimeError (iterating a group), OSError (reading data), ValueError/TypeError (a garbled datatype).
_H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)


def _locate(name: str) -> tuple[str, str]:
    """An object's absolute HDF5 name → (episode: its ``demo_*`` group or "" for a recording, key in it)."""
    parts = name.strip("/").split("/")
    if parts[0].startswith(keys.DEMO_PREFIX):
        return parts[0], "/".join(parts[1:])
    return "", "/".join(parts)


@contextlib.contextmanager
def reading(file: str, episode: str = "", key: str = "") -> Iterator[None]:
    """Turn h5py's errors inside the block into a :class:`DataReadError` naming file, episode and key."""
    try:
        yield
    except DataError:
        raise
    except _H5_ERRORS as e:
        raise DataReadError(file, episode, key, e) from e


def read_object(group: h5py.Group, key: str) -> h5py.Group | h5py.Dataset:
    """``group[key]``, or a :class:`DataReadError` naming the file, the episode and the key."""
    with reading(group.file.filename, *_locate(f"{group.name}/{key}")):
        return group[key]


def read_values(group: h5py.Group, key: str) -> np.ndarray:
    """All of dataset ``group[key]`` as numpy, or a :class:`DataReadError` naming file, episode and key."""
    d = read_object(group, key)
    with reading(group.file.filename, *_locate(d.name)):
        return d[()]


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lives: a ``demo_i`` group of a training file, or a whole recording (``group == ""``)."""

    path: str
    group: str
    layout: str
    length: int

    @property
    def name(self) -> str:
        return f"{self.path}:{self.group}" if self.group else self.path


# --- writing ------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_h5(path: str | os.PathLike) -> Iterator[h5py.File]:
    """An ``h5py.File`` opened on a temp file beside ``path`` and renamed onto it when the block ends
    (``brs_jax.atomic.atomic_path``), so readers (and a crash) only ever see the old file or the complete new
    one."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        yield f


def _check_episode(episode: Mapping[str, Any], where: str) -> None:
    if not episode:
        raise DataError(f"{where}: an episode needs at least one array, got an empty dict")
    lengths = {}
    for k, v in episode.items():
        a = np.asarray(v)
        if a.ndim == 0:
            raise DataError(f"{where}: {k!r} must have the episode length as its first axis, got a scalar")
        lengths[k] = a.shape[0]
    if len(set(lengths.values())) > 1:
        raise DataError(f"{where}: arrays disagree on the episode length T (first axis): {lengths}")


def _write_attrs(obj: h5py.HLObject, attrs: Mapping[str, Any] | None) -> None:
    for k, v in (attrs or {}).items():
        if isinstance(v, list | tuple) and v and all(isinstance(s, str) for s in v):
            v = np.array(v, dtype=h5py.string_dtype())
        obj.attrs[k] = v


def _write_episode(group: h5py.Group, episode: Mapping[str, Any]) -> None:
    for k, v in episode.items():
        group.create_dataset(k, data=np.asarray(v))


def write_training_file(
    path: str | os.PathLike,
    episodes: Sequence[Mapping[str, Any]],
    *,
    file_attrs: Mapping[str, Any] | None = None,
    demo_attrs: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None = None,
) -> None:
    """Write a merged training file (spec a.1): root attrs ``num_demos``, ``merging_time``, ``merged_data_files``
    (overridable through ``file_attrs``, which may add more, e.g. ``brs_jax_task_spec``) and groups
    ``demo_0 …``. ``demo_attrs`` is one mapping for every demo or a sequence with one per episode. Atomic."""
    if isinstance(demo_attrs, Mapping) or demo_attrs is None:
        per_demo = [demo_attrs or {}] * len(episodes)
    else:
        per_demo = list(demo_attrs)
        if len(per_demo) != len(episodes):
            raise DataError(f"{path}: {len(episodes)} episodes but {len(per_demo)} demo_attrs")
    for i, ep in enumerate(episodes):
        _check_episode(ep, f"{path}:{keys.DEMO_PREFIX}{i}")
    root = {
        keys.ATTR_NUM_DEMOS: len(episodes),
        keys.ATTR_MERGING_TIME: datetime.datetime.now().strftime("%Y-%m-%d-%H-%M-%S"),
        keys.ATTR_MERGED_DATA_FILES: np.array([], dtype=h5py.string_dtype()),
        **(file_attrs or {}),
    }
    with atomic_h5(path) as f:
        _write_attrs(f, root)
        for i, (ep, attrs) in enumerate(zip(episodes, per_demo)):
            g = f.create_group(f"{keys.DEMO_PREFIX}{i}")
            _write_attrs(g, attrs)
            _write_episode(g, ep)


def write_recording(
    path: str | os.PathLike, episode: Mapping[str, Any], *, attrs: Mapping[str, Any] | None = None
) -> None:
    """Write one episode in the raw recorder layout (hardware_spec f): keys at the root, ``attrs`` (e.g.
    ``collected_time``, ``horizon``, ``recording_freq``, ``obs_freq/*``) on the root. Atomic."""
    _check_episode(episode, os.fspath(path))
    with atomic_h5(path) as f:
        _write_attrs(f, attrs)
        _write_episode(f, episode)


# --- reading ------------------------------------------------------------------------------------------
HDF5_SUFFIXES = (".h5", ".hdf5", ".he5")


def expand_paths(patterns: Sequence[str | os.PathLike]) -> tuple[list[str], list[str]]:
    """Files, directories (searched recursively for ``*.h5``/``*.hdf5``/``*.he5``) and glob patterns → (sorted
    unique data files, other files found in those directories and skipped). A named file is always kept, whatever
    its suffix, so that a non-HDF5 file given on purpose is reported, not silently dropped."""
    import glob

    if isinstance(patterns, str | os.PathLike):  # one path given bare, not a sequence of characters
        patterns = [patterns]
    files: set[str] = set()
    skipped: set[str] = set()
    for pattern in patterns:
        pattern = os.fspath(pattern)
        matches = sorted(glob.glob(pattern, recursive=True)) if glob.has_magic(pattern) else [pattern]
        if not matches:
            raise DataError(f"{pattern}: no such file, directory or matching glob")
        for m in matches:
            if os.path.isdir(m):
                for root, _, names in os.walk(m):
                    for n in names:
                        p = os.path.join(root, n)
                        (files if n.lower().endswith(HDF5_SUFFIXES) else skipped).add(p)
            elif os.path.exists(m):
                files.add(m)
            else:
                raise DataError(f"{m}: no such file or directory")
    return sorted(files), sorted(skipped - files)


def _demo_sort_key(name: str) -> tuple[int, str]:
    m = re.fullmatch(rf"{keys.DEMO_PREFIX}(\d+)", name)
    return (int(m.group(1)), name) if m else (1 << 62, name)


def demo_names(f: h5py.File) -> list[str]:
    """``demo_*`` groups in numeric order (demo_2 before demo_10)."""
    with reading(f.filename):
        names = [n for n in f if n.startswith(keys.DEMO_PREFIX)]  # link names: no object opened yet
    return sorted((n for n in names if isinstance(read_object(f, n), h5py.Group)), key=_demo_sort_key)


def detect_layout(f: h5py.File) -> str | None:
    """``"training"`` (demo groups), ``"recording"`` (``obs``/``action`` at the root) or None."""
    if demo_names(f):
        return keys.TRAINING
    if "obs" in f or "action" in f:
        return keys.RECORDING
    return None


def episode_length(group: h5py.Group) -> int:
    """T of an episode: the most common first-axis length of its datasets (the longest on a tie), so that one
    truncated stream is reported as the odd one out rather than making every other stream look wrong."""
    shapes = [read_object(group, n).shape for n in dataset_names(group)]
    lengths = [shape[0] for shape in shapes if len(shape) >= 1]
    if not lengths:
        return 0
    values, counts = np.unique(lengths, return_counts=True)
    return int(values[counts == counts.max()].max())


def dataset_names(group: h5py.Group) -> list[str]:
    """Every dataset below ``group`` as a relative path, in HDF5 order (as ``visititems``). Each object is
    opened on its own, so that a damaged one raises a :class:`DataReadError` naming its key."""
    out: list[str] = []

    def walk(g: h5py.Group, prefix: str) -> None:
        with reading(group.file.filename, *_locate(g.name)):
            names = list(g)  # link names live in the group: readable even when a child's header is not
        for name in names:
            obj = read_object(g, name)
            if isinstance(obj, h5py.Group):
                walk(obj, f"{prefix}{name}/")
            elif isinstance(obj, h5py.Dataset):
                out.append(f"{prefix}{name}")

    walk(group, "")
    return out


def open_group(f: h5py.File, ref: EpisodeRef) -> h5py.Group:
    return read_object(f, ref.group) if ref.group else f


def list_episodes(path: str | os.PathLike) -> list[EpisodeRef]:
    """Episodes of a training file or a recording, in file order."""
    path = os.fspath(path)
    try:
        with h5py.File(path, "r") as f:
            layout_ = detect_layout(f)
            if layout_ == keys.TRAINING:
                return [
                    EpisodeRef(path, n, layout_, episode_length(read_object(f, n))) for n in demo_names(f)
                ]
            if layout_ == keys.RECORDING:
                return [EpisodeRef(path, "", layout_, episode_length(f))]
    except OSError as e:
        raise DataError(f"{path}: cannot open as HDF5 ({e})") from e
    raise DataError(
        f"{path}: neither a training file (demo_* groups) nor a recording (obs/ and action/ at the root)"
    )


def read_episode(ref: EpisodeRef, names: Sequence[str] | None = None) -> Episode:
    """The episode's datasets (all of them, or ``names``) as a flat dict of numpy arrays."""
    with h5py.File(ref.path, "r") as f:
        g = open_group(f, ref)
        wanted = dataset_names(g) if names is None else list(names)
        out = {}
        for n in wanted:
            if n not in g:
                raise DataError(f"{ref.name}: missing key {n!r}")
            out[n] = read_values(g, n)
        return out


def read_rgb(ref: EpisodeRef, camera: str) -> np.ndarray:
    """A camera's images of the episode, ``obs/rgb/<camera>/img``: (T, H, W, 3) uint8, checked."""
    key = keys.rgb_image(camera)
    with h5py.File(ref.path, "r") as f:
        g = open_group(f, ref)
        if key not in g:
            raise DataError(f"{ref.name}: missing key {key!r} (the images of camera {camera!r})")
        x = read_values(g, key)
    if x.dtype != np.uint8 or x.ndim != 4 or x.shape[0] != ref.length or x.shape[-1] != 3:
        raise DataError(
            f"{ref.name}: {key!r} expected uint8 of shape ({ref.length}, H, W, 3), found {x.dtype} {x.shape}"
        )
    return x


def read_attrs(path: str | os.PathLike, group: str = "") -> dict[str, Any]:
    """Attributes of the root (``group=""``) or of a demo group, as plain Python/numpy values."""
    path = os.fspath(path)
    with h5py.File(path, "r") as f:
        obj = read_object(f, group) if group else f
        with reading(path, group, "@attrs"):
            return dict(obj.attrs)
