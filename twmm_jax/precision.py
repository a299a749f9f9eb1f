"""The one place where JAX's precision and compilation cache are set."""
from __future__ import annotations

import os
import pathlib

import jax

DEFAULT_CACHE_DIR = pathlib.Path(os.environ.get("TWMM_JAX_CACHE", pathlib.Path.home() / ".cache" / "twmm_jax" / "xla"))


def set_precision(precision: str) -> None:
    """Use 'float32' or 'float64' for every array created afterwards (JAX's x64 switch)."""
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    jax.config.update("jax_enable_x64", precision == "float64")


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache in `path` (default: outside the repo)."""
    cache = pathlib.Path(path) if path is not None else DEFAULT_CACHE_DIR
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache
