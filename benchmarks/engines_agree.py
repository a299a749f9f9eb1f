"""python -m benchmarks.engines_agree A B: two sweep datasets of the same rows (e.g. one on the C
engine, one on MJX) compared row by row: the fall flags, and the largest and median relative
difference of each metric over the rows both hold.

    python -m sweeps run --engine c   --rows 16 --precision float64 --out out/c16
    python -m sweeps run --engine mjx --rows 16 --precision float64 --chunk-size 1 --out out/mjx16
    python -m benchmarks.engines_agree out/c16 out/mjx16
"""
from __future__ import annotations

import argparse
import pathlib
import sys

METRICS = ("loss", "force_rms", "force_peak", "balance_rms", "pitch_rate_rms", "v_ratio", "tracking_rms")


def compare(a, b):
    """(rows compared, rows whose fall flags agree, {metric: (max, median) relative difference})."""
    import numpy as np

    rows = sorted(set(a.index) & set(b.index))
    a, b = a.loc[rows], b.loc[rows]
    stats = {}
    for m in METRICS:
        x, y = a[m].to_numpy(float), b[m].to_numpy(float)
        ok = np.isfinite(x) & np.isfinite(y)
        rel = np.abs(x[ok] - y[ok]) / np.maximum(np.abs(x[ok]), 1e-12)
        stats[m] = (float(rel.max(initial=0.0)), float(np.median(rel)) if rel.size else 0.0)
    return len(rows), int(((a["fell"] > 0.5) == (b["fell"] > 0.5)).sum()), stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.engines_agree")
    ap.add_argument("a", type=pathlib.Path)
    ap.add_argument("b", type=pathlib.Path)
    args = ap.parse_args(argv)
    from sweeps import dataset

    frames = []
    for d in (args.a, args.b):
        if not d.is_dir():
            ap.error(f"no sweep dataset at {d}")
        meta = dataset.metadata(d)
        frames.append(dataset.read(d).set_index("row"))
        print(f"{d}: {len(frames[-1])} rows, engine {meta.get('engine')}, {meta.get('precision')}")
    n, falls, stats = compare(*frames)
    print(f"{n} rows in both; fall flags agree in {falls} of {n}")
    print(f"{'metric':<16}{'max rel diff':>14}{'median':>12}")
    for m, (mx, med) in stats.items():
        print(f"{m:<16}{mx:>14.2e}{med:>12.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
