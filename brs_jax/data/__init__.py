"""BRS datasets: readers and atomic writers of the reference HDF5 layouts, integrity checks, normalisation
statistics, the training loader; ``python -m brs_jax.data`` for info/stats/convert/verify/show.

Importing this package pulls in numpy and h5py only (no jax, no tensorflow_datasets): the hardware recorder and
the simulator's collector use the writers and key names from here. Conversion (``brs_jax.data.convert``, jax),
the TFDS/RLDS export (``brs_jax.data.rlds``) and plotting (``brs_jax.data.show``) are imported explicitly.
"""

from brs_jax.data import keys
from brs_jax.data.h5io import (
    DataError,
    Episode,
    EpisodeRef,
    expand_paths,
    list_episodes,
    read_attrs,
    read_episode,
    write_recording,
    write_training_file,
)
from brs_jax.data.loader import DataConfig, TrainLoader, split_episodes
from brs_jax.data.lowdim import LowDim, odom_to_base_velocity, read_lowdim
from brs_jax.data.stats import compute_norm_stats
from brs_jax.data.taskspec import resolve_task_spec, task_spec_from_json, task_spec_to_json
from brs_jax.data.verify import Problem, raise_on_errors, verify_files

__all__ = [
    "DataConfig",
    "DataError",
    "Episode",
    "EpisodeRef",
    "LowDim",
    "Problem",
    "TrainLoader",
    "compute_norm_stats",
    "expand_paths",
    "keys",
    "list_episodes",
    "odom_to_base_velocity",
    "raise_on_errors",
    "read_attrs",
    "read_episode",
    "read_lowdim",
    "resolve_task_spec",
    "split_episodes",
    "task_spec_from_json",
    "task_spec_to_json",
    "verify_files",
    "write_recording",
    "write_training_file",
]
