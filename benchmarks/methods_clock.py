"""python -m benchmarks.methods_clock: search runs side by side on the wall clock, from their histories.

    python -m benchmarks.methods_clock docs/hybrid_gpu_h200/hybrid_s0 docs/hybrid_gpu_h200/cmaes_s0

For each run directory of `tune.optimize` (its history.parquet, else its checkpoint), one row per
iteration: the seconds since the run started (compilation included, as the history's elapsed_s),
that iteration's own seconds, the best loss of the iteration (upright candidates), the best so far,
and, for the hybrid, what its windowed gradient step did: the loss of the candidate it injected
into the iteration (the best of them with tune.step_multiples; the history's `injected` column, or
in a history written before it the first candidate, where pycma's `inject` puts it when it mirrors
no samples: 6 candidates or more) beside the loss of the previous iteration's best it started from. Then, per run, the seconds it took to reach the others' final best loss.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

INJECTED = 0  # where pycma's inject(force=True) puts a candidate in the next ask(), popsize >= 6 (tests/test_benchmarks.py)


def history(run: pathlib.Path):
    """A run's history as a DataFrame: history.parquet, or the checkpoint's rows of a stopped run."""
    import pandas as pd

    if (run / "history.parquet").exists():
        return pd.read_parquet(run / "history.parquet")
    from tune import checkpoint as CK

    state = CK.load(run)
    if state is None:
        raise ValueError(f"{run}: neither history.parquet nor a checkpoint")
    return pd.DataFrame(state["history"])


def rows(run: pathlib.Path) -> list[dict]:
    """One row per iteration of one run (see the module's docstring)."""
    h = history(run)
    out, best, prev_best, stepped = [], np.inf, None, False
    for it, g in h.groupby("iteration", sort=True):
        upright = g[g["finite"] & (g["fell"] < 0.5)]
        it_best = float(upright["loss"].min()) if len(upright) else np.inf
        best = min(best, it_best)
        method = str(g["method"].iloc[0])
        injected = injected_loss(g, stepped) if method == "hybrid" and it > 0 else np.nan
        out.append({"run": run.name, "method": method, "iteration": int(it), "elapsed_s": float(g["elapsed_s"].iloc[0]),
                    "iter_s": float(g["iter_s"].iloc[0]), "best": it_best, "best_so_far": best,
                    "injected": injected, "parent": prev_best if method == "hybrid" and it > 0 else np.nan,
                    "windows": int(g["windows"].sum()) if "windows" in g else 0,
                    "dropped": int(g["dropped"].sum()) if method == "hybrid" else 0})
        prev_best = it_best
        refined = g[g["windows"] > 0] if "windows" in g else g.iloc[:0]
        stepped = bool(len(refined) and np.isfinite(refined["grad_norm"]).all()) if "grad_norm" in g else True
    return out


def injected_loss(g, stepped: bool = True) -> float:
    """The loss of one iteration's injected candidate (nan where none was); `stepped`: for a history
    without the column, whether the previous iteration's gradient had a finite norm (a step)."""
    pick = g["injected"] > 0 if "injected" in g else (g["start"] == INJECTED) & stepped
    return float(g.loc[pick, "loss"].min()) if pick.any() else float("nan")


def time_to(rows_of_run: list[dict], target: float) -> float:
    """Seconds (elapsed) at which a run's best so far first reached `target`; nan if never."""
    for r in rows_of_run:
        if r["best_so_far"] <= target:
            return r["elapsed_s"]
    return float("nan")


def format_table(all_rows: list[dict]) -> str:
    head = f"{'run':<12} {'it':>3} {'elapsed s':>9} {'iter s':>7} {'best':>8} {'so far':>8} {'injected':>9} {'from':>8} {'windows':>7} {'dropped':>7}"
    lines = [head]
    for r in all_rows:
        lines.append(f"{r['run']:<12} {r['iteration']:>3} {r['elapsed_s']:9.1f} {r['iter_s']:7.1f} {r['best']:8.4f} "
                     f"{r['best_so_far']:8.4f} {r['injected']:9.4f} {r['parent']:8.4f} {r['windows']:7d} {r['dropped']:7d}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.methods_clock", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="tune.optimize run directories")
    args = ap.parse_args(argv)
    runs = [pathlib.Path(r) for r in args.runs]
    for r in runs:
        if not r.is_dir():
            raise SystemExit(f"methods_clock: {r} is not a run directory")
    per_run = {r.name: rows(r) for r in runs}
    print(format_table([row for rs in per_run.values() for row in rs]))
    finals = {name: rs[-1]["best_so_far"] for name, rs in per_run.items()}
    print("\nseconds (elapsed, compilation included) to reach each run's final best loss:")
    print(f"{'run':<12} " + " ".join(f"{n + ' ' + format(v, '.4f'):>20}" for n, v in finals.items()))
    for name, rs in per_run.items():
        print(f"{name:<12} " + " ".join(f"{time_to(rs, v):20.1f}" for v in finals.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
