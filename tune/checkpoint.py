"""Atomic checkpoints of a tuning run: one pickle (iteration, optimiser state, PRNG state, the
history so far) and the history as Parquet, each written to a temporary name and renamed."""
from __future__ import annotations

import os
import pathlib
import pickle
from typing import Any

import jax
import numpy as np

CHECKPOINT = "checkpoint.pkl"
HISTORY = "history.parquet"


def _atomic_write(path: pathlib.Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save(out: pathlib.Path, state: dict[str, Any]) -> None:
    """Write the checkpoint, then the history it holds (a kill between the two loses nothing:
    the history is rewritten from the checkpoint on resume)."""
    host = jax.tree.map(lambda a: np.asarray(a) if isinstance(a, jax.Array) else a, state)
    _atomic_write(out / CHECKPOINT, pickle.dumps(host, protocol=pickle.HIGHEST_PROTOCOL))
    write_history(out, state["history"])


def load(out: pathlib.Path) -> dict[str, Any]:
    path = out / CHECKPOINT
    if not path.exists():
        raise ValueError(f"{out} has no {CHECKPOINT} to resume from")
    with open(path, "rb") as f:
        return pickle.load(f)


def write_history(out: pathlib.Path, rows: list[dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not rows:
        return
    table = pa.Table.from_pylist(rows)
    tmp = out / f".{HISTORY}.tmp{os.getpid()}"
    pq.write_table(table, tmp)
    os.replace(tmp, out / HISTORY)


__all__ = ["CHECKPOINT", "HISTORY", "load", "save", "write_history"]
