"""python -m benchmarks.hybrid_line: what a hybrid run's windowed gradient steps would have given at
other lengths, judged on its own training problem in MuJoCo's C engine.

    python -m benchmarks.hybrid_line docs/hybrid_gpu_h100_150s/hybrid_s0 --out line.csv

For each iteration of a `tune.optimize --method hybrid` run after its first, the step the hybrid
took: from the candidate it refined (the previous iteration's row with windows differentiated) to
the candidate it injected (benchmarks.methods_clock's), d = z_injected - z_parent in the search's
coordinates. The training loss (the run's configuration: its scenarios, horizon and weights) at
z_parent + c d for each c of --fractions, in one batch on the C engine (float64 by default),
beside the loss the run itself saw at the parent and at the injected candidate. A step of zero
length (its gradient's norm overflowed float32 before tune.methods.clipped) is listed, not re-run.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

def steps(run: pathlib.Path, problem):
    """[(iteration, z_parent, z_stepped, loss_parent, loss_injected)] of a hybrid run's history, in
    the search's coordinates of its problem (tune.transform.to_z of the stored parameters):
    z_stepped the optimiser's step itself (with tune.step_multiples, found from the injected
    candidate of the smallest multiple), loss_injected that candidate's loss in the run."""
    from benchmarks.methods_clock import INJECTED, history
    from tune import transform as T

    h = history(run)
    if str(h["method"].iloc[0]) != "hybrid":
        raise SystemExit(f"hybrid_line: {run} is a {h['method'].iloc[0]} run, not a hybrid one")
    to_z = lambda row: np.asarray(T.to_z(row[list(problem.names)].to_numpy(float), problem.low, problem.high))  # noqa: E731
    out = []
    for it in sorted(h["iteration"].unique())[1:]:
        prev = h[(h["iteration"] == it - 1) & (h["windows"] > 0)]
        now = h[h["iteration"] == it]
        inj = now[now["injected"] > 0] if "injected" in now else now[now["start"] == INJECTED].assign(injected=1.0)
        if len(prev) != 1 or not len(inj):
            continue  # no finite step that iteration (nothing injected)
        one = inj.loc[inj["injected"].idxmin()]  # the smallest multiple of the step (tune.step_multiples): the move is its 1/m
        zp, m = to_z(prev.iloc[0]), float(one["injected"])
        out.append((int(it), zp, zp + (to_z(one) - zp) / m, float(prev["loss"].iloc[0]), float(one["loss"])))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.hybrid_line", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="tune.optimize --method hybrid run directories")
    ap.add_argument("--fractions", default="0,0.5,1,2,4,8",
                    help="the step's fractions c (z_parent + c d), comma-separated; 0 re-scores the parent")
    ap.add_argument("--engine", default="c", choices=("c", "mjx"), help="of the re-scoring rollouts")
    ap.add_argument("--precision", default="float64", choices=("float32", "float64"))
    ap.add_argument("--out", default=None, help="CSV of every (run, iteration, fraction)")
    args = ap.parse_args(argv)
    fr = [float(c) for c in args.fractions.split(",") if c.strip()]
    if not fr or any(not np.isfinite(c) for c in fr):
        raise SystemExit(f"hybrid_line: --fractions needs finite numbers, got {args.fractions!r}")
    from twmm_jax import precision as PREC

    PREC.set_precision(args.precision)
    import pandas as pd

    from tune import evaluate as EV
    from tune import problem as PR
    from twmm_jax import robot as rb

    rows = []
    for run in map(pathlib.Path, args.runs):
        if not run.is_dir():
            raise SystemExit(f"hybrid_line: {run} is not a run directory")
        cfg = EV.load_config(run)
        cfg["tune"]["engine"] = args.engine
        rows += rescore(run, PR.build(cfg, rb.load()), fr)
    df = pd.DataFrame(rows)
    if args.out:
        df.to_csv(args.out, index=False)
    print(format_table(df))
    return 0


def rescore(run: pathlib.Path, problem, fractions: list[float]) -> list[dict]:
    """One row per (step of the run, fraction): the problem's loss at z_parent + c d (steps)."""
    import jax

    rows = []
    for it, zp, zi, lp, li in steps(run, problem):
        d = zi - zp
        if not np.any(d):
            print(f"{run.name} {it}: a step of zero length", file=sys.stderr, flush=True)
            continue
        zs = np.stack([zp + c * d for c in fractions])
        ev = jax.device_get(problem.evaluate_batch(zs, problem.scenarios.scenarios, problem.reference))
        for c, loss, fell in zip(fractions, np.asarray(ev.loss), np.asarray(ev.metrics.fell)):
            rows.append({"run": run.name, "iteration": it, "step_norm": float(np.linalg.norm(d)), "fraction": c,
                         "loss": float(loss), "fell": float(fell), "run_parent": lp, "run_injected": li})
        print(f"{run.name} {it}", file=sys.stderr, flush=True)
    return rows


def format_table(df) -> str:
    """rescore's rows, one line per step, a column per fraction."""
    table = df.pivot_table(index=["run", "iteration", "step_norm", "run_parent", "run_injected"], columns="fraction", values="loss")
    table.columns = [f"c={c:g}" for c in table.columns]
    return table.reset_index().to_string(index=False, float_format=lambda v: f"{v:.4f}")


if __name__ == "__main__":
    sys.exit(main())
