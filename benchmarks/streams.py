"""python -m benchmarks.streams: the CPU default's generation (CMA-ES's forward rollouts on MuJoCo's
C engine) in one process against several at once (twmm_jax.streams; benchmarks/NOTES.md, 8).

The tuner's own black-box forward (tune.methods.forward_recipe) over the CPU default's set (the
paper's scenario and two partners) at the CPU default's population (12 candidates drawn around the
working gains), on the first --horizon seconds, float64: each row is one generation's wall time,
the stream counts alternated --reps times in one process so that the machine's drift hits both.
The first call of each count compiles (its own row, not in the means).
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.streams", description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=4.0, help="seconds of each scenario (default 4)")
    ap.add_argument("--streams", default="1,2", help="comma-separated stream counts (processes)")
    ap.add_argument("--candidates", type=int, default=12)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    counts = [int(s) for s in args.streams.split(",") if s]
    if not counts or min(counts) < 1 or args.candidates < 1 or args.reps < 1 or not args.horizon > 0:
        ap.error("--streams, --candidates and --reps must be positive integers and --horizon a positive number")
    command = "python -m benchmarks.streams " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_precision("float64")
    import numpy as np

    from tune import config as C
    from tune import methods as M
    from tune import problem as PR
    from twmm_jax import robot as rb
    from twmm_jax import streams as ST

    cfg = C.resolve(C.merge(C.defaults(gpu=False), {"tune": {"horizon": args.horizon, "engine": "c"}}))
    problem = PR.build(cfg, rb.load())
    z = problem.z0[None] + cfg["tune"]["start_spread"] * np.random.default_rng(0).normal(
        size=(args.candidates, problem.z0.size))
    sc = problem.scenarios.scenarios
    runs = {k: ST.Streams(M.forward_recipe, (cfg,), k) for k in counts}
    n = args.candidates * problem.scenarios.size
    print(f"{command}\n{n} rollouts a generation ({args.candidates} candidates x {problem.scenarios.size} scenarios) "
          f"x {problem.n_steps} steps, float64, {ST.cpu_cores()} cores", flush=True)
    times = {k: [] for k in counts}
    losses = {}
    for rep in range(args.reps + 1):
        for k in counts:
            t0 = time.perf_counter()
            losses[k] = runs[k](z, sc, problem.reference)[0]
            dt = time.perf_counter() - t0
            if rep:
                times[k].append(dt)
            print(f"  streams {k}: {dt:7.2f} s{' (compiles)' if not rep else ''}", flush=True)
    base = counts[0]
    print(f"{'streams':>8} {'mean s':>8} {'min s':>8} {'vs ' + str(base):>8} {'max |loss diff|':>16}")
    for k in counts:
        mean = float(np.mean(times[k]))
        print(f"{k:>8} {mean:8.2f} {min(times[k]):8.2f} {mean / np.mean(times[base]):8.2f} "
              f"{float(np.max(np.abs(losses[k] - losses[base]))):16.2e}")
    for r in runs.values():
        r.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
