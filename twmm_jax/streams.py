"""One compiled batch function run in several processes at once, each on its own part of the batch.

    run = streams.Streams(recipe, (cfg,), streams=2)   # recipe(*args) -> fn(x, *shared), built in each process
    out = run(x, *shared)                                # numpy: fn's output over x's whole leading axis
    run.close()

On a CPU a vmapped closed loop on the C engine alternates XLA's controller step with the physics
callback (which steps the batch on every CPU thread: twmm_jax/engine.py), so cores idle while the
controller runs. `Streams` cuts the batch into `streams` equal parts: this process runs the first,
`streams - 1` worker processes (spawned once, each building its own `fn` from the picklable
`recipe` and `args`, with this process's JAX precision and compilation cache) run the rest, all
at once. What it buys depends on the cores: on this project's 2-vCPU machine two processes ran
the CPU default's generation 0 to 11 % faster than one with the earlier one-threaded stepper
(benchmarks/NOTES.md, 8), so the tuner uses it only when asked (`--streams N`). The parts are padded to one size (the last row
repeated, then dropped): one compilation per process. An item's result depends on its part only
through the rounding a batch's size can change (a few ulp; the tuner's forward agreed to 1e-12:
tests/test_streams.py). A worker that fails raises here with its traceback; one that dies raises
here too; a worker ends within a second of its parent's death. `streams=1` calls fn in this
process alone.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
import traceback
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from twmm_jax import batch as B

# JAX settings a worker copies from the process that starts it (precision and compilation cache)
_COPIED = ("jax_enable_x64", "jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
           "jax_persistent_cache_min_entry_size_bytes")


def cpu_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _exit_with(parent: int) -> None:
    """End this worker within a second of its parent's death (a killed tuner leaves no process behind,
    even one in the middle of a part)."""
    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="twmm-stream-parent-watch").start()


def _worker(conn, parent: int, recipe: Callable, args: tuple, settings: dict[str, Any]) -> None:
    """A worker's loop: build fn once, then answer (x, shared) with ('ok', numpy output) or ('error', text)."""
    _exit_with(parent)
    for key, value in settings.items():
        if value is not None:
            jax.config.update(key, value)
    fn = None
    while True:
        try:
            msg = conn.recv()
        except EOFError:  # the parent is gone
            return
        if msg is None:
            return
        try:
            fn = fn or recipe(*args)
            x, shared = msg
            conn.send(("ok", jax.device_get(fn(x, *shared))))
        except Exception:  # noqa: BLE001 - sent to the parent, which raises it
            conn.send(("error", traceback.format_exc()))


def _leading(x) -> int:
    sizes = {np.shape(leaf)[0] for leaf in jax.tree.leaves(x)}
    if len(sizes) != 1:
        raise ValueError(f"the batch's leaves have leading sizes {sorted(sizes)}: one size is needed")
    return sizes.pop()


class Streams:
    """fn(x, *shared) over `streams` equal parts of x's leading axis, in this process and
    `streams - 1` workers at once (see the module docstring); numpy out."""

    def __init__(self, recipe: Callable[..., Callable], args: tuple = (), streams: int = 1):
        if not isinstance(streams, int) or streams < 1:
            raise ValueError(f"streams must be a positive number of processes, got {streams!r}")
        self.recipe, self.args, self.streams = recipe, tuple(args), streams
        self._fn: Callable | None = None
        self._workers: list = []

    def _start(self, n: int) -> None:
        ctx = mp.get_context("spawn")  # a fork of a process that has started XLA's threads can hang
        settings = {k: getattr(jax.config, k) for k in _COPIED}
        while len(self._workers) < n:
            here, there = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(there, os.getpid(), self.recipe, self.args, settings), daemon=True,
                            name=f"twmm-stream-{len(self._workers) + 1}")
            p.start()
            there.close()
            self._workers.append((p, here))

    def __call__(self, x, *shared):
        if self._fn is None:
            self._fn = self.recipe(*self.args)
        n = _leading(x)
        k = min(self.streams, n)
        if k <= 1:
            return jax.device_get(self._fn(x, *shared))
        self._start(k - 1)
        size = -(-n // k)
        padded = jax.device_get(B.pad(x, size * k))
        parts = [jax.tree.map(lambda a, i=i: a[i * size:(i + 1) * size], padded) for i in range(k)]
        shared_np = jax.device_get(shared)
        for (_, conn), part in zip(self._workers, parts[1:]):
            conn.send((part, shared_np))
        try:
            outs = [jax.device_get(self._fn(jax.tree.map(jnp.asarray, parts[0]), *shared))]
        except BaseException:
            self.close()  # the workers' answers to this call are never read: start afresh next time
            raise
        errors = []
        for p, conn in self._workers[:k - 1]:
            try:
                status, value = conn.recv()
            except EOFError:
                status, value = "error", f"worker {p.name} died (exit code {p.exitcode})"
            if status == "ok":
                outs.append(value)
            else:
                errors.append(value)
        if errors:
            self.close()
            raise RuntimeError("a stream's worker process failed:\n" + errors[0])
        return jax.tree.map(lambda *a: np.concatenate(a)[:n], *outs)

    def close(self) -> None:
        """Stop the workers (they also stop when this process ends)."""
        for p, conn in self._workers:
            try:
                conn.send(None)
            except (OSError, BrokenPipeError):
                pass
            conn.close()
        for p, _ in self._workers:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
        self._workers = []

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - at interpreter exit
            pass


__all__ = ["Streams", "cpu_cores"]
