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


_MIN_COMPILE_TIME = "jax_persistent_cache_min_compile_time_secs"
_read_only = False  # set once by enable_compilation_cache(writes=False); later calls keep it


def enable_compilation_cache(path: str | os.PathLike | None = None, writes: bool = True) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache in `path` (default: outside the repo).

    `writes=False` makes this process read the cache without ever writing to it, for good: later calls
    (a CLI's main() run inside the same process) keep it so. The test suite does this. On the CPU,
    jaxlib 0.10.2's XLA has killed long-lived processes that had compiled many programs while it
    serialised one more into the cache (SIGABRT and SIGSEGV in `put_executable_and_time`, seen in CI
    late in the test suite; the same programs are written without trouble by a fresh process).
    """
    global _read_only
    _read_only = _read_only or not writes
    cache = pathlib.Path(path) if path is not None else DEFAULT_CACHE_DIR
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update(_MIN_COMPILE_TIME, float("inf") if _read_only else 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


@contextlib.contextmanager
def no_cache_writes():
    """Compile without writing to the persistent cache inside this block (reads still happen).

    On the CPU, jaxlib 0.10.2's XLA has aborted the whole process (no Python exception) while
    serialising executables of gradients through mjx.step into the cache (a vmapped reverse-mode
    gradient, the forward-mode one, the tuner's step); compiling them without a cache write works.
    JAX reads the minimum compile time at every write, so raising it skips the write.
    """
    old = getattr(jax.config, _MIN_COMPILE_TIME)
    jax.config.update(_MIN_COMPILE_TIME, float("inf"))
    try:
        yield
    finally:
        jax.config.update(_MIN_COMPILE_TIME, old)
