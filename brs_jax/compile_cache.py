"""The persistent XLA compilation cache, shared by tests, benchmarks and every entry point.

Compiles of the sampler, the train step and the batched simulator take seconds to tens of seconds on a
2-core CPU; the on-disk cache makes the second process that compiles the same program nearly free.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_DIR = Path(os.environ.get("BRS_JAX_CACHE_DIR", Path.home() / ".cache" / "brs_jax" / "xla"))


def enable_compilation_cache(directory: str | Path | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (idempotent). ``BRS_JAX_CACHE_DIR`` overrides the place."""
    import jax

    path = Path(directory) if directory is not None else DEFAULT_DIR
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
