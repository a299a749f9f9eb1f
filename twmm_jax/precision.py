"""The one place where JAX's precision and compilation cache are set."""
from __future__ import annotations

import os
import pathlib
import re

import jax

DEFAULT_CACHE_DIR = pathlib.Path(os.environ.get("TWMM_JAX_CACHE", pathlib.Path.home() / ".cache" / "twmm_jax" / "xla"))

# XLA:CPU's legacy loop emitter, not its fusion emitters: the controller's step, elementwise
# arithmetic on each robot's scalars (kinematics.py), runs 2 to 3 times faster with it on this
# project's CPU (benchmarks/NOTES.md, 12). Set here, when twmm_jax is first imported, since XLA reads
# XLA_FLAGS once, when its first backend starts; a user's own setting of the flag is kept. Only for
# jaxlib before LOOP_EMITTER_GONE: XLA there no longer knows the flag, and an unknown flag in
# XLA_FLAGS aborts the process when the first backend starts (seen with jaxlib 0.11.2 on a GPU).
CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
LOOP_EMITTER_GONE = (0, 11)


def jaxlib_version() -> tuple[int, ...] | None:
    """The installed jaxlib's (major, minor), read from its metadata (no backend is started)."""
    from importlib import metadata

    try:
        numbers = re.findall(r"\d+", metadata.version("jaxlib"))
    except metadata.PackageNotFoundError:
        return None
    return tuple(int(n) for n in numbers[:2])


def with_cpu_loop_emitter(flags: str, jaxlib: tuple[int, ...] | None) -> str:
    """XLA_FLAGS with CPU_FUSION_FLAG added where this jaxlib knows it and the user has not set it."""
    if "xla_cpu_use_fusion_emitters" in flags or jaxlib is None or jaxlib >= LOOP_EMITTER_GONE:
        return flags
    return (flags + " " + CPU_FUSION_FLAG).strip()


def _use_cpu_loop_emitter() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    new = with_cpu_loop_emitter(flags, jaxlib_version())
    if new != flags:
        os.environ["XLA_FLAGS"] = new


_use_cpu_loop_emitter()


def set_precision(precision: str) -> None:
    """Use 'float32' or 'float64' for every array created afterwards (JAX's x64 switch)."""
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    jax.config.update("jax_enable_x64", precision == "float64")


DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"


def set_deterministic(on: bool = True) -> None:
    """Make XLA's GPU kernels deterministic (same inputs, same bits: no atomics in scatter-adds and
    reductions), at the cost measured by `python -m benchmarks.determinism`. XLA reads XLA_FLAGS when
    its backend starts, so call this before the first computation; once started it raises."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    if on == (DETERMINISTIC_FLAG in flags):
        return
    from jax._src import xla_bridge

    if getattr(xla_bridge, "backends_are_initialized", lambda: False)():
        raise RuntimeError("set_deterministic must run before JAX's first computation (XLA_FLAGS is read at start)")
    flags = [f for f in flags if f != DETERMINISTIC_FLAG] + ([DETERMINISTIC_FLAG] if on else [])
    os.environ["XLA_FLAGS"] = " ".join(flags)


def is_deterministic() -> bool:
    return DETERMINISTIC_FLAG in os.environ.get("XLA_FLAGS", "").split()


_MIN_COMPILE_TIME = "jax_persistent_cache_min_compile_time_secs"
_read_only = False  # set once by enable_compilation_cache(writes=False); later calls keep it


def enable_compilation_cache(path: str | os.PathLike | None = None, writes: bool = True) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache in `path` (default: outside the repo).

    `writes=False` makes this process read the cache without ever writing to it, for good: later calls
    (a CLI's main() run inside the same process) keep it so. The test suite does this. On the CPU,
    jaxlib 0.10.2's XLA has killed long-lived processes that had compiled many programs while it
    serialised one more into the cache (SIGABRT and SIGSEGV in `put_executable_and_time`, three times,
    late in the test suite: gradients and a forward rollout), while fresh processes (the CLIs) write
    the same programs, gradients included, without trouble.
    """
    global _read_only
    _read_only = _read_only or not writes
    cache = pathlib.Path(path) if path is not None else DEFAULT_CACHE_DIR
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update(_MIN_COMPILE_TIME, float("inf") if _read_only else 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


def exported_dir() -> pathlib.Path | None:
    """Where twmm_jax.exported keeps traced programs: `exported/` in the compilation cache, where
    this process writes the cache (enable_compilation_cache, as the CLIs do); None where it does
    not (the library's default, the test suite) or where TWMM_JAX_NO_EXPORT=1: programs are then
    traced as jax.jit's, in every process."""
    cache = jax.config.jax_compilation_cache_dir
    if not cache or _read_only or os.environ.get("TWMM_JAX_NO_EXPORT") == "1":
        return None
    return pathlib.Path(cache) / "exported"
