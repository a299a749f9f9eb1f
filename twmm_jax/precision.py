"""The one place where JAX's precision and compilation cache are set."""
from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def no_cache_writes():
    """Compile without writing to the persistent cache inside this block (reads still happen).

    On the CPU, jax 0.10.2's XLA once aborted the whole process (no Python exception) while serialising
    some executables of gradients through mjx.step into the cache (seen twice here, for a vmapped
    reverse-mode gradient and for the forward-mode one); compiling them without a cache write
    works. Later the tuner's vmapped reverse-mode step was written and read back without trouble
    (tune.optimize caches; TWMM_JAX_NO_CACHE=1 turns that off). The gradient tests keep this guard.
    JAX reads the minimum compile time at every write, so raising it skips the write.
    """
    key = "jax_persistent_cache_min_compile_time_secs"
    old = getattr(jax.config, key)
    jax.config.update(key, float("inf"))
    try:
        yield
    finally:
        jax.config.update(key, old)
