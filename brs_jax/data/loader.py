"""The training loader: reference windows (``windows.py``) over a dataset held as normalised low-dimensional
arrays in RAM plus the point-cloud cache (``cache.py``), served as numpy batches in the layout of
``docs/architecture.md`` §2. With ``DataConfig.cameras`` the batches also carry each camera's images,
``image/<camera>`` (B, T_o, H, W, 3) float32 in [0, 1]: ``obs/rgb/<camera>/img`` held as uint8 in RAM and
put through ``normalize.normalize_image``, the preprocessing of the policy too.

Unlike the reference sampler (spec a.5) every window is drawn once per epoch in a shuffled order, validation
episodes are held out, and ``batch(step)`` is a pure function of (seed, step): epoch = step // steps_per_epoch,
the epoch's order is ``default_rng((seed, salt, epoch)).permutation``. A trainer resumes exactly from a step
number without saving loader state, and hosts take disjoint slices of the same global batch.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import threading
from collections.abc import Iterator
from typing import Any, Literal

import numpy as np

from brs_jax import layout
from brs_jax.data.cache import PointCloudCache, open_or_build
from brs_jax.data.h5io import DataError, EpisodeRef, expand_paths, list_episodes, read_rgb
from brs_jax.data.lowdim import LowDim, read_lowdim
from brs_jax.data.stats import check_goal_width, norm_stats_from_lowdim
from brs_jax.data.taskspec import resolve_task_spec
from brs_jax.data.verify import raise_on_errors, verify_files
from brs_jax.data.windows import episode_offsets, gather_actions, window_index, window_steps
from brs_jax.normalize import NormStats, normalize_image

# Distinct random streams derived from the one seed (SeedSequence entropy words).
_SPLIT_SALT = 0x5B117
_EPOCH_SALT = 0xE90C4
_POINTS_SALT = 0x9C5


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What to load and how; a frozen dataclass so the training config can embed it."""

    paths: tuple[str, ...] = ()  # files, directories (searched recursively for *.h5/*.hdf5) or glob patterns
    task: str = ""  # reference task name, used when the files carry no brs_jax_task_spec attribute
    num_points: int = layout.NUM_POINTS  # points per cloud fed to the model
    obs_window: int = layout.OBS_WINDOW  # T_o
    action_horizon: int = layout.ACTION_HORIZON  # T_a
    val_fraction: float = 0.1  # share of episodes held out for validation (the reference's 90/10)
    seed: int = 0  # split, epoch order and point subsets
    cache_dir: str = ""  # point-cloud cache; "" = $BRS_JAX_DATA_CACHE or ~/.cache/brs_jax/data
    prefetch: int = 4  # batches prepared ahead by iterate()
    pcd_dtype: Literal["float16", "float32"] = "float16"  # dtype of obs.xyz / obs.rgb in batches
    progress: bool = True  # progress bar while building the cache
    cameras: tuple[str, ...] = ()  # cameras (layout.CAMERAS) whose images the batches carry; () = none
    # Pad slots of short clouds: "zero" or "repeat" real points (pointcloud_ops); set from the model's
    # ModelConfig.pcd_pads by train.model_windows.
    pcd_pads: Literal["zero", "repeat"] = "zero"


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic episode split: (train ids, val ids), both sorted. As the reference's ``int(0.9 L)`` rule,
    validation gets ``E − floor((1 − f)·E)`` episodes, but training always keeps at least one: with a single
    episode everything is training and the validation split is empty."""
    if not 0.0 <= val_fraction < 1.0:
        raise DataError(f"DataConfig.val_fraction must be in [0, 1), got {val_fraction}")
    n_val = num_episodes - math.floor(round((1.0 - val_fraction) * num_episodes, 9))
    n_val = min(n_val, num_episodes - 1) if num_episodes else 0
    order = np.random.default_rng((seed, _SPLIT_SALT)).permutation(num_episodes)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


class TrainLoader:
    """Random-window batches of one split. ``batch_size`` is the global batch; this process gets rows
    ``[process_index · B/P, (process_index + 1) · B/P)`` of it.

    Attributes: ``norm_stats`` (what the batches are normalised with; save it with checkpoints), ``task_spec``,
    ``files``, ``episodes`` (EpisodeRef per episode, in file order), ``episode_lengths``/``episode_offsets``
    (the step index of the concatenated episodes), ``train_episodes``/``val_episodes`` (episode ids),
    ``window_episode``/``window_start`` (this split's windows), ``steps_per_epoch``, ``pointclouds`` (the cache,
    None for goal-only tasks).
    """

    def __init__(
        self,
        cfg: DataConfig,
        batch_size: int,
        split: Literal["train", "val"] = "train",
        process_index: int = 0,
        process_count: int = 1,
        *,
        norm_stats: NormStats | None = None,
    ):
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        if batch_size <= 0 or batch_size % process_count:
            raise ValueError(
                f"batch_size {batch_size} must be positive and divisible by process_count {process_count}"
            )
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} outside [0, {process_count})")
        if cfg.obs_window < 1 or cfg.action_horizon < 1 or cfg.num_points < 1:
            raise ValueError(f"obs_window, action_horizon and num_points must be >= 1, got {cfg}")
        if cfg.pcd_pads != "zero":
            # Lazy, as in cache.py: the loader imports no jax for the reference's pads.
            from brs_jax.pointcloud_ops import PAD_MODES

            if cfg.pcd_pads not in PAD_MODES:
                raise ValueError(f"DataConfig.pcd_pads={cfg.pcd_pads!r}: expected one of {PAD_MODES}")
        self.cfg, self.split = cfg, split
        self._threads: set[tuple[threading.Thread, threading.Event]] = set()
        self._closed = False
        self.batch_size, self.process_index, self.process_count = batch_size, process_index, process_count
        self.local_batch_size = batch_size // process_count

        files, _ = expand_paths(cfg.paths)
        if not files:
            raise DataError(f"DataConfig.paths={cfg.paths} contains no data files")
        raise_on_errors(verify_files(files, min_length=cfg.obs_window), f"dataset {list(cfg.paths)}")
        self.files = files
        self.task_spec = resolve_task_spec(files, cfg.task)
        self.episodes: list[EpisodeRef] = [r for f in files for r in list_episodes(f)]
        lowdim = [read_lowdim(r) for r in self.episodes]
        derived = norm_stats_from_lowdim(
            lowdim,
            self.task_spec,
            source=f"brs_jax.data.TrainLoader over {len(files)} file(s)",
            where=files[0],
        )
        if norm_stats is not None:  # given stats (e.g. a checkpoint's) normalise, but must fit the data
            check_goal_width(
                norm_stats, None if lowdim[0].goal is None else lowdim[0].goal.shape[1], files[0]
            )
        self.norm_stats = norm_stats if norm_stats is not None else derived
        self.episode_lengths = np.array([ep.length for ep in lowdim], np.int64)
        self.episode_offsets = episode_offsets(self.episode_lengths)
        self._prop, self._actions, self._goal = self._normalise(lowdim)

        self.train_episodes, self.val_episodes = split_episodes(
            len(self.episodes), cfg.val_fraction, cfg.seed
        )
        ids = self.train_episodes if split == "train" else self.val_episodes
        self.window_episode, self.window_start = window_index(self.episode_lengths, ids, cfg.obs_window)
        if len(self.window_episode) == 0:
            if split == "val":
                why = (f"no validation episodes (val_fraction={cfg.val_fraction}, {len(self.episodes)} episode(s); "
                       "training always keeps at least one, so a single episode has no validation split)")  # fmt: skip
            else:
                why = f"its {len(ids)} episode(s) are shorter than obs_window={cfg.obs_window}"
            raise DataError(f"the {split} split has no windows: {why}")
        self.steps_per_epoch = math.ceil(len(self.window_episode) / batch_size)

        has_pcd = all(ep.has_pointcloud for ep in lowdim)
        self.pointclouds: PointCloudCache | None = None
        if has_pcd:
            st = self.norm_stats
            self.pointclouds = open_or_build(
                self.episodes,
                cache_dir=cfg.cache_dir,
                num_points=cfg.num_points,
                xyz_min=st.pcd_xyz_min,
                xyz_max=st.pcd_xyz_max,
                progress=cfg.progress,
            )
        elif self._goal is None:
            raise DataError(f"{files[0]}: episodes have neither point clouds nor 'obs/goal'")
        self.images = {cam: self._read_images(cam) for cam in cfg.cameras}
        self._perm_lock = threading.Lock()
        self._perm: tuple[int, np.ndarray] | None = None

    # --- construction helpers ----------------------------------------------------------------------------
    def _normalise(self, lowdim: list[LowDim]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        st = self.norm_stats
        prop = np.concatenate([st.normalize_prop(ep.prop) for ep in lowdim]).astype(np.float32)
        actions = np.concatenate([st.normalize_actions(ep.action) for ep in lowdim]).astype(np.float32)
        goal = None
        if all(ep.goal is not None for ep in lowdim):
            goal = np.concatenate([st.normalize_goal(ep.goal) for ep in lowdim]).astype(np.float32)
        return prop, actions, goal

    def _read_images(self, camera: str) -> np.ndarray:
        """(S, H, W, 3) uint8: the camera's images of every episode, in the order of the step index."""
        if camera not in layout.CAMERAS:
            raise DataError(
                f"DataConfig.cameras: unknown camera {camera!r}; expected names of {layout.CAMERAS}"
            )
        images = [read_rgb(r, camera) for r in self.episodes]
        sizes = {r.name: x.shape[1:3] for r, x in zip(self.episodes, images)}
        if len(set(sizes.values())) > 1:
            raise DataError(f"camera {camera!r}: episodes disagree on the image size (H, W): {sizes}")
        return np.concatenate(images)

    # --- public API ---------------------------------------------------------------------------------------
    @property
    def num_windows(self) -> int:
        return len(self.window_episode)

    def _order(self, epoch: int) -> np.ndarray:
        if self.split == "val":  # validation: the same windows in the same order every time
            return np.arange(self.num_windows)
        with self._perm_lock:
            if self._perm is None or self._perm[0] != epoch:
                rng = np.random.default_rng((self.cfg.seed, _EPOCH_SALT, epoch))
                self._perm = (epoch, rng.permutation(self.num_windows))
            return self._perm[1]

    def window_ids(self, step: int) -> np.ndarray:
        """The windows of this process's part of global batch ``step`` (indices into the split's windows).
        A batch that runs past the epoch's last window continues from the epoch's first, so all are full."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        epoch, i = divmod(step, self.steps_per_epoch)
        order = self._order(epoch)
        pos = (i * self.batch_size + np.arange(self.batch_size)) % self.num_windows
        lo = self.process_index * self.local_batch_size
        return order[pos[lo : lo + self.local_batch_size]]

    def batch(self, step: int) -> dict[str, Any]:
        """Global batch ``step`` (this process's rows), a pure function of (seed, step)."""
        if self._closed:
            raise RuntimeError("TrainLoader.batch() after close()")
        w = self.window_ids(step)
        cfg = self.cfg
        obs_idx, act_idx, mask = window_steps(
            self.window_episode[w],
            self.window_start[w],
            self.episode_offsets,
            self.episode_lengths,
            cfg.obs_window,
            cfg.action_horizon,
        )
        obs: dict[str, np.ndarray] = {"prop": self._prop[obs_idx]}
        if self._goal is not None:
            obs["goal"] = self._goal[obs_idx]
        if self.pointclouds is not None:
            obs["xyz"], obs["rgb"] = self._gather_points(obs_idx, step)
        for cam, images in self.images.items():
            obs[layout.image_key(cam)] = normalize_image(images[obs_idx], layout.image_key(cam))
        return {"obs": obs, "actions": gather_actions(self._actions, act_idx, mask), "pad_mask": mask}

    def _gather_points(self, obs_idx: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        pc, n = self.pointclouds, self.cfg.num_points
        frames = obs_idx.reshape(-1)
        repeat = self.cfg.pcd_pads == "repeat"
        if pc.width == n and not repeat:
            xyz, rgb = pc.data[0][frames], pc.data[1][frames]
        else:
            # The cache holds each frame's real points first. Short frames: their pads, or copies of their
            # real points (pcd_pads="repeat"). Frames with more real points than N: a random N-subset of
            # them (reference a.3), drawn per global batch row so that it does not depend on the sharding.
            counts = pc.counts[frames]
            if repeat:
                from brs_jax.pointcloud_ops import repeat_index_np

                rows = repeat_index_np(counts, n)
            else:
                rows = np.broadcast_to(np.arange(n), (len(frames), n)).copy()
            t_o = obs_idx.shape[1]
            for j in np.flatnonzero(counts > n):
                global_row = self.process_index * self.local_batch_size + j // t_o
                rng = np.random.default_rng((self.cfg.seed, _POINTS_SALT, step, global_row, j % t_o))
                rows[j] = rng.permutation(int(counts[j]))[:n]
            xyz, rgb = pc.data[0][frames[:, None], rows], pc.data[1][frames[:, None], rows]
        shape = (*obs_idx.shape, n, 3)
        dtype = np.dtype(self.cfg.pcd_dtype)
        return xyz.reshape(shape).astype(dtype, copy=False), rgb.reshape(shape).astype(dtype, copy=False)

    def iterate(
        self, start_step: int = 0, num_steps: int | None = None
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        """``(step, batch(step))`` for step = start_step, start_step + 1, … (``num_steps`` of them, or forever),
        prepared ``cfg.prefetch`` batches ahead by a background thread."""
        end = None if num_steps is None else start_step + num_steps
        q: queue.Queue = queue.Queue(maxsize=max(1, self.cfg.prefetch))
        stop = threading.Event()

        def put(item: Any) -> None:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue

        def produce() -> None:
            step = start_step
            try:
                while not stop.is_set() and (end is None or step < end):
                    put((step, self.batch(step)))
                    step += 1
                put(None)
            except BaseException as e:  # handed to the consumer, raised there
                put(e)

        thread = threading.Thread(target=produce, name="brs_jax.data.prefetch", daemon=True)
        thread.start()
        self._threads.add((thread, stop))
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            thread.join(timeout=5.0)
            self._threads.discard((thread, stop))

    def close(self) -> None:
        """Stop prefetch threads and drop the memory map."""
        for thread, stop in list(self._threads):
            stop.set()
            thread.join(timeout=5.0)
        self._threads.clear()
        self._closed = True
        self.pointclouds = None

    def __enter__(self) -> TrainLoader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
