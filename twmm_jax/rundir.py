"""Run directories: one run per directory, and an advisory lock held for the run's life.

    with rundir.held(DIR):            # a second process on DIR meanwhile gets a one-line error
        ...                           # the run
    rundir.refuse_other_kind(DIR, "tuning run")

The lock is `fcntl.flock` on DIR/.lock (the holder's PID written inside, for the error), which the
operating system releases when its holder exits or dies: a lock file left by a killed run never
blocks. Its leading dot keeps it out of a sweep's Parquet dataset.
"""
from __future__ import annotations

import contextlib
import fcntl
import fnmatch
import os
import pathlib
from typing import Iterator

LOCK = ".lock"
# what marks each kind of run directory: a file that only that kind writes
MARKS = {"tuning run": "checkpoint.pkl", "sweep": "_sweep.json"}
_held: dict[str, int] = {}  # the locks this process holds: path -> how many `held` blocks hold it


@contextlib.contextmanager
def held(directory: str | os.PathLike, name: str = LOCK) -> Iterator[None]:
    """DIR's lock (DIR must exist) for the block; a one-line ValueError naming the holder when
    another live process has it. A block inside another of the same process on DIR shares its lock."""
    path = pathlib.Path(directory) / name
    key = str(path.resolve())
    if key in _held:
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    try:
        f = open(path, "a+")
    except OSError as e:
        raise ValueError(f"cannot write to {directory}: {e.strerror or e}") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise ValueError(f"{directory} is in use by process {holder}: one run per directory at a time; "
                         f"wait for it or choose another directory") from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    _held[key] = 1
    try:
        yield
    finally:
        del _held[key]
        f.close()  # closing the file releases the lock


def refuse_other_kind(directory: str | os.PathLike, kind: str) -> None:
    """A one-line ValueError when DIR holds a run of another kind than `kind` (MARKS' keys)."""
    directory = pathlib.Path(directory)
    for other, mark in MARKS.items():
        if other != kind and (directory / mark).exists():
            raise ValueError(f"{directory} holds a {other} ({mark}), not a {kind}; choose another directory")


# what each kind of run writes in its directory (and tune.compare beside a method's run): a non-empty
# directory holding none of it is someone else's
OWN = {"tuning run": ("checkpoint.pkl", "config.toml", "history.parquet", "best_params.json", "compare_run.json"),
       "sweep": ("_sweep.json", "part-*.parquet", "_summary")}


def refuse_foreign(directory: str | os.PathLike, kind: str) -> None:
    """A one-line ValueError when DIR exists, is not empty and holds nothing a `kind` writes (OWN)."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return
    entries = sorted(p.name for p in directory.iterdir() if not p.name.startswith(LOCK))
    if entries and not any(fnmatch.fnmatch(name, pattern) for name in entries for pattern in OWN[kind]):
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise ValueError(f"{directory} is not empty ({shown}) and holds no {kind}; choose another directory")


__all__ = ["LOCK", "MARKS", "OWN", "held", "refuse_foreign", "refuse_other_kind"]
