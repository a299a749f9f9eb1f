"""A sweep's on-disk dataset: DIR/_sweep.json (the resolved space) and Parquet part files.

Each part holds a contiguous run of rows and is written atomically (a temporary name, then
os.replace), so a killed sweep leaves only whole parts; the rows already written are read back
from the parts themselves, which is what --resume skips. Every part carries the same file
metadata (key b"twmm_jax"): the resolved space, the scenario set, the provenance.
"""
from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

MANIFEST = "_sweep.json"  # a leading "_" or ".": pyarrow and pandas skip it when reading DIR as a dataset
META_KEY = b"twmm_jax"
STATUS = ("ok", "fell", "diverged")


def prepare(out: pathlib.Path, manifest: dict[str, Any], resume: bool) -> None:
    """Make DIR ready: writable, and (resuming) made by the same space; one-line errors otherwise."""
    out = pathlib.Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-probe"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"cannot write to {out}: {e.strerror or e}") from None
    path = out / MANIFEST
    if path.exists():
        old = json.loads(path.read_text())
        # a sweep that died before its first part holds nothing: another space may take the directory
        if old.get("sweep_id") != manifest["sweep_id"] and parts(out):
            raise ValueError(f"{out} holds sweep {old.get('sweep_id')} of a different space or precision "
                             f"(this one is {manifest['sweep_id']}); choose another --out")
        if not resume and parts(out):
            raise ValueError(f"{out} already holds rows of this sweep; pass --resume to continue it")
    elif resume and parts(out):
        raise ValueError(f"{out} has part files but no {MANIFEST}; it was not made by this command")
    for stale in out.glob(".part-*.tmp*"):  # a part in flight when a run was killed
        stale.unlink()
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    os.replace(tmp, path)


def parts(out: pathlib.Path) -> list[pathlib.Path]:
    return sorted(pathlib.Path(out).glob("part-*.parquet"))


def done_rows(out: pathlib.Path) -> np.ndarray:
    """Row indices already written (sorted)."""
    rows = [pq.read_table(p, columns=["row"]).column("row").to_numpy() for p in parts(out)]
    return np.sort(np.concatenate(rows)) if rows else np.zeros(0, np.int64)


def write_part(out: pathlib.Path, columns: dict[str, np.ndarray], metadata: dict[str, Any], tag: str) -> pathlib.Path:
    """Write one part atomically; its name holds its first and last row and the writer's tag."""
    rows = columns["row"]
    table = pa.table(columns).replace_schema_metadata({META_KEY: json.dumps(metadata, sort_keys=True).encode()})
    final = pathlib.Path(out) / f"part-{int(rows[0]):08d}-{int(rows[-1]):08d}-{tag}.parquet"
    tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, final)
    return final


def read(out: pathlib.Path):
    """The whole dataset as a pandas DataFrame sorted by row (from the part files alone)."""
    files = parts(out)
    if not files:
        raise ValueError(f"{out} holds no sweep part files")
    table = pa.concat_tables([pq.read_table(p) for p in files])
    return table.to_pandas().sort_values("row", kind="stable").reset_index(drop=True)


def metadata(out: pathlib.Path) -> dict[str, Any]:
    """The file metadata of the dataset (from its first part)."""
    files = parts(out)
    if not files:
        raise ValueError(f"{out} holds no sweep part files")
    return json.loads(pq.read_schema(files[0]).metadata[META_KEY])


__all__ = ["MANIFEST", "META_KEY", "STATUS", "done_rows", "metadata", "parts", "prepare", "read", "write_part"]
