"""BRS data as an RLDS-style ``tensorflow_datasets`` dataset of **step** records in array_record format, built
and read without TensorFlow installed.

One record per time step (episode-per-record layouts read at ~2 windows/s): every dataset of the episode at
that step, nested as in the HDF5 file with ``obs`` renamed ``observation`` (``observation/joint_state/
left_arm/joint_position``, ``action/mobile_base``, …), plus RLDS' ``is_first``/``is_last``/``is_terminal`` and
``episode_index``/``step_index``. Dtypes are kept (float64 stays float64), so reading an export back gives the
source arrays bit for bit. Episode and file attributes, the source of each episode and the per-key dtypes
and shapes live in the builder's ``metadata.json``. Records are written in episode/step order (no shuffling),
so an episode is a contiguous run of records.

tfds keeps a split in memory up to 1 GB and spills larger ones through TensorFlow's file API, which fails
without TensorFlow; the builder raises that limit for its own run (after checking that the split fits in RAM).

tensorflow-datasets is an optional extra (``pip install "brs-jax[rlds]"``); without it importing this module
raises a ``ModuleNotFoundError`` that says so.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator, Sequence
from typing import Any

import h5py
import numpy as np
from etils import epath

from brs_jax.data.h5io import (
    DataError,
    Episode,
    EpisodeRef,
    dataset_names,
    list_episodes,
    open_group,
    read_attrs,
)
from brs_jax.data.verify import raise_on_errors, verify_files

TFDS_MODULE = "tensorflow_datasets"
try:
    import tensorflow_datasets as tfds
except ModuleNotFoundError as e:
    if e.name != TFDS_MODULE:  # tfds is there but broken: its own error says more
        raise
    raise ModuleNotFoundError(
        'the TFDS/RLDS export (brs_jax.data.rlds) needs tensorflow-datasets: pip install "brs-jax[rlds]"',
        name=TFDS_MODULE,
    ) from e

RLDS_FORMAT = "brs_jax.rlds"
RLDS_FORMAT_VERSION = 1
SPLIT = "train"
_OBS, _OBSERVATION = "obs", "observation"
_STEP_FIELDS = ("is_first", "is_last", "is_terminal", "episode_index", "step_index")


def _feature_path(h5_key: str) -> list[str]:
    parts = h5_key.split("/")
    if parts[0] == _OBS:
        parts[0] = _OBSERVATION
    return parts


def _h5_key(parts: Sequence[str]) -> str:
    parts = list(parts)
    if parts[0] == _OBSERVATION:
        parts[0] = _OBS
    return "/".join(parts)


def _jsonable(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()] if v.dtype == object else v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _schema(refs: Sequence[EpisodeRef]) -> dict[str, dict[str, Any]]:
    """Per key: dtype and per-step shape (None where episodes differ); every episode must have the same keys
    with the same dtypes, since every record has every feature."""
    schema: dict[str, dict[str, Any]] = {}
    first_keys: set[str] | None = None
    for ref in refs:
        with h5py.File(ref.path, "r") as f:
            g = open_group(f, ref)
            names = set(dataset_names(g))
            if first_keys is None:
                first_keys = names
            elif names != first_keys:
                raise DataError(
                    f"{ref.name}: keys differ from the first episode's (missing {sorted(first_keys - names)}, "
                    f"extra {sorted(names - first_keys)}); every step record needs the same features"
                )
            for n in sorted(names):
                d = g[n]
                entry = schema.setdefault(n, {"dtype": d.dtype.str, "shape": list(d.shape[1:])})
                if entry["dtype"] != d.dtype.str:
                    raise DataError(
                        f"{ref.name}: {n!r} is {d.dtype}, other episodes have {np.dtype(entry['dtype'])}"
                    )
                if len(entry["shape"]) != d.ndim - 1:
                    raise DataError(f"{ref.name}: {n!r} has shape {d.shape}, other episodes {entry['shape']}")
                entry["shape"] = [a if a == b else None for a, b in zip(entry["shape"], d.shape[1:])]
    return schema


def _features(schema: dict[str, dict[str, Any]]) -> tfds.features.FeaturesDict:
    tree: dict[str, Any] = {
        "is_first": tfds.features.Scalar(np.bool_),
        "is_last": tfds.features.Scalar(np.bool_),
        "is_terminal": tfds.features.Scalar(np.bool_),
        "episode_index": tfds.features.Scalar(np.int64),
        "step_index": tfds.features.Scalar(np.int64),
    }
    for key, entry in schema.items():
        *parents, leaf = _feature_path(key)
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        shape = tuple(entry["shape"])
        # Raw bytes: tf.Example float lists are float32, which would round float64 data.
        node[leaf] = tfds.features.Tensor(
            shape=shape, dtype=np.dtype(entry["dtype"]), encoding=tfds.features.Encoding.BYTES
        )

    def to_dict(node: Any) -> Any:
        return (
            tfds.features.FeaturesDict({k: to_dict(v) for k, v in node.items()})
            if isinstance(node, dict)
            else node
        )

    return to_dict(tree)


class BrsRlds(tfds.core.GeneratorBasedBuilder):
    """A tfds builder over BRS HDF5 files (either layout): one ``train`` split of step records."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "Step-level RLDS-style records of BRS episodes."}  # noqa: RUF012

    # tfds looks for checksums beside the builder's package via importlib.resources, which fails for an
    # editable install; point it at this file (there are no downloads, hence no checksums).
    @tfds.core.utils.classproperty
    @classmethod
    def code_path(cls) -> epath.Path:
        return epath.Path(__file__)

    def __init__(self, *, sources: Sequence[str] = (), **kwargs: Any):
        self._refs = [r for p in sources for r in list_episodes(p)]
        self._schema = _schema(self._refs) if self._refs else {}
        super().__init__(**kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        files = sorted({r.path for r in self._refs})
        metadata = {
            "format": RLDS_FORMAT,
            "version": RLDS_FORMAT_VERSION,
            "schema": self._schema,
            "episodes": [
                {
                    "index": i,
                    "source": r.path,
                    "group": r.group,
                    "layout": r.layout,
                    "length": r.length,
                    "attrs": {k: _jsonable(v) for k, v in read_attrs(r.path, r.group).items()},
                }
                for i, r in enumerate(self._refs)
            ],
            "files": {p: {k: _jsonable(v) for k, v in read_attrs(p).items()} for p in files},
        }
        return tfds.core.DatasetInfo(
            builder=self,
            description="BEHAVIOR Robot Suite episodes as step records (brs_jax.data.rlds).",
            features=_features(self._schema),
            disable_shuffling=True,
            metadata=tfds.core.MetadataDict(metadata),
        )

    def _split_generators(self, dl_manager: Any) -> dict[str, Any]:
        return {SPLIT: self._generate_examples()}

    def _generate_examples(self) -> Iterator[tuple[int, dict[str, Any]]]:
        for i, ref in enumerate(self._refs):
            with h5py.File(ref.path, "r") as f:
                g = open_group(f, ref)
                data = {k: g[k][()] for k in self._schema}
            for t in range(ref.length):
                record: dict[str, Any] = {
                    "is_first": t == 0,
                    "is_last": t == ref.length - 1,
                    "is_terminal": t == ref.length - 1,
                    "episode_index": i,
                    "step_index": t,
                }
                for k, v in data.items():
                    *parents, leaf = _feature_path(k)
                    node = record
                    for p in parents:
                        node = node.setdefault(p, {})
                    node[leaf] = v[t]
                yield (i << 32) | t, record


def _mem_available() -> int | None:
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return None


@contextlib.contextmanager
def _shuffle_buffer_limit(nbytes: int) -> Iterator[None]:
    """Keep a split of ``nbytes`` in tfds' in-memory buffer (its spill path needs TensorFlow)."""
    from tensorflow_datasets.core import shuffle

    old = shuffle.MAX_MEM_BUFFER_SIZE
    shuffle.MAX_MEM_BUFFER_SIZE = max(old, int(nbytes * 1.25) + (64 << 20))
    try:
        yield
    finally:
        shuffle.MAX_MEM_BUFFER_SIZE = old


def export_rlds(paths: Sequence[str], out_dir: str, *, overwrite: bool = False, progress: bool = True) -> str:
    """Export BRS files (in this order) to a tfds dataset under ``out_dir``; returns the dataset directory
    (``out_dir/brs_rlds/1.0.0``), readable with :func:`read_rlds` or ``tfds.builder_from_directory``."""
    raise_on_errors(verify_files(list(paths), deep=True), "export sources")
    builder = BrsRlds(sources=list(paths), data_dir=out_dir, file_format="array_record")
    target = os.fspath(builder.data_dir)
    if os.path.exists(target):
        if not overwrite:
            raise DataError(f"{target} already exists; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(target)
        builder = BrsRlds(sources=list(paths), data_dir=out_dir, file_format="array_record")
    nbytes = 0
    for r in builder._refs:
        with h5py.File(r.path, "r") as f:
            g = open_group(f, r)
            nbytes += sum(g[k].nbytes for k in builder._schema)
    avail = _mem_available()
    if avail is not None and nbytes * 1.5 > avail:
        raise DataError(
            f"the export holds {nbytes / 2**30:.1f} GiB of step data in memory while writing (tfds without "
            f"TensorFlow cannot spill), but only {avail / 2**30:.1f} GiB is available; export fewer files at a time"
        )
    if not progress:
        tfds.disable_progress_bar()
    with _shuffle_buffer_limit(nbytes):
        builder.download_and_prepare(download_config=tfds.download.DownloadConfig(verify_ssl=False))
    return target


def open_rlds(directory: str) -> tuple[Any, dict[str, Any]]:
    """(random-access data source of the step records, metadata) of an export made by :func:`export_rlds`."""
    builder = tfds.builder_from_directory(directory)
    meta = dict(builder.info.metadata or {})
    if meta.get("format") != RLDS_FORMAT or meta.get("version") != RLDS_FORMAT_VERSION:
        raise DataError(
            f"{directory}: not a {RLDS_FORMAT} v{RLDS_FORMAT_VERSION} export "
            f"(metadata format={meta.get('format')!r}, version={meta.get('version')!r})"
        )
    return builder.as_data_source(split=SPLIT), meta


def _flatten(node: dict[str, Any], prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    for k, v in node.items():
        if isinstance(v, dict):
            yield from _flatten(v, (*prefix, k))
        else:
            yield (*prefix, k), v


def read_rlds(directory: str) -> Iterator[tuple[dict[str, Any], Episode]]:
    """Episodes of an export, in order: (episode metadata incl. source and attrs, {h5 key: (T, …) array})
    with the source dtypes."""
    source, meta = open_rlds(directory)
    schema = meta["schema"]
    pos = 0
    for ep_meta in meta["episodes"]:
        steps: dict[str, list[Any]] = {k: [] for k in schema}
        for t in range(ep_meta["length"]):
            rec = source[pos + t]
            if int(rec["episode_index"]) != ep_meta["index"] or int(rec["step_index"]) != t:
                raise DataError(
                    f"{directory}: record {pos + t} is episode {rec['episode_index']} step {rec['step_index']}, "
                    f"expected episode {ep_meta['index']} step {t}; the export is damaged"
                )
            for path, v in _flatten({k: v for k, v in rec.items() if k not in _STEP_FIELDS}):
                steps[_h5_key(path)].append(v)
        pos += ep_meta["length"]
        episode = {}
        for k, vals in steps.items():
            dtype = np.dtype(schema[k]["dtype"])
            episode[k] = np.stack([np.asarray(v, dtype) for v in vals]) if vals else np.zeros((0,), dtype)
        yield ep_meta, episode
