"""python -m benchmarks.trace_cost: the host's cost of building the hybrid's programs before any
rollout runs, which a warm compilation cache does not save: tracing (Python) and lowering of the
windowed gradient (twmm_jax.windows' gradient) and of the generation's forward that records the
window starts (its evaluate), on one scenario of the CPU default's training set. Tracing does not
depend on the batch or the device: on one H200 the same gradient's tracing took 72 s of the
hybrid's first generation (docs/gpu.md).

    python -m benchmarks.trace_cost --scenario 1 --horizon 10 --window 1 --out trace.json

Nothing is compiled; run it at two commits (git worktrees) in one shell command to compare them.
With --exported, beside each program's trace: its export (what a run's first process pays) and its
read and lowering from the file (what every later process pays instead: twmm_jax.exported).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.trace_cost", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=int, default=1, help="index into the CPU default's training set (0: the paper's)")
    ap.add_argument("--horizon", type=float, default=10.0, help="seconds of the scenario (the GPU default's hybrid: 10)")
    ap.add_argument("--window", type=float, default=1.0, help="window length in seconds (tune.window)")
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"),
                    help="float32: the GPU default's hybrid")
    ap.add_argument("--repeats", type=int, default=1, help="times each program is traced (the fastest is reported)")
    ap.add_argument("--exported", action="store_true",
                    help="also each program exported (twmm_jax.exported: trace and lower through jax.export, then "
                         "serialised) and what a later process pays instead of tracing: reading it and lowering the call")
    ap.add_argument("--out", default=None, help="JSON of the timings")
    return ap


def count_eqns(jaxpr) -> int:
    """Equations of a jaxpr and of every jaxpr nested in it (scan, while and cond bodies, remat)."""
    n = 0
    for e in jaxpr.eqns:
        n += 1
        for v in e.params.values():
            for sub in v if isinstance(v, (list, tuple)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += count_eqns(inner)
    return n


def exported_costs(fn, fargs) -> dict:
    """fn exported and written (a run's first process), then read and its call lowered (a later one's)."""
    import pathlib
    import tempfile

    import jax

    from twmm_jax import exported as X

    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / ("program" + X.SUFFIX)
        t0 = time.perf_counter()
        exp, tree = X.export(fn, fargs)
        X.write(path, exp, tree)
        export_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        exp, _ = X.read(path)
        jax.jit(exp.call).lower(*jax.tree.leaves(fargs))
        return {"export_s": export_s, "read_lower_s": time.perf_counter() - t0, "exported_mb": path.stat().st_size / 1e6}


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    command = "python -m benchmarks.trace_cost " + " ".join(argv if argv is not None else sys.argv[1:])
    from twmm_jax import precision

    precision.set_precision(args.precision)
    import jax
    import jax.numpy as jnp

    from benchmarks.windows import DEFAULT_TUNED, problem_for
    from tune import transform as T
    from twmm_jax import cost, sim
    from twmm_jax import windows as W
    from twmm_jax.control import controller as ctl

    cfg, robot, problem, points = problem_for(args.scenario, DEFAULT_TUNED, args.horizon)
    (_, n_steps), = problem.buckets
    lo, hi = jnp.asarray(problem.low), jnp.asarray(problem.high)
    z = jnp.asarray(points["paper"], jnp.result_type(float))
    scen = jax.tree.map(jnp.asarray, problem.scenarios.scenarios)
    ref = jax.tree.map(jnp.asarray, problem.reference)
    win = W.make(robot, n_steps, min(sim.n_steps_for(robot, args.window), n_steps), problem.names,
                 weights=cost.LossWeights(**cfg["weights"]), design=ctl.Design(**cfg["controller"]),
                 transform=lambda x: T.to_params(x, lo.astype(x.dtype), hi.astype(x.dtype)))
    starts = jax.eval_shape(win.forward, z, problem.base, scen)
    programs = {"evaluate": (win.evaluate, (z, problem.base, scen, ref)),
                "gradient": (win.gradient, (z, problem.base, scen, starts, ref))}
    try:
        git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, check=True).stdout.strip()  # noqa: E731
        commit = git("rev-parse", "--short", "HEAD") + ("+changes" if git("status", "--porcelain", "-uno") else "")
    except (OSError, subprocess.CalledProcessError):
        commit = None
    out = {"command": command, "commit": commit, "jax": jax.__version__, "precision": args.precision, "scenario": args.scenario,
           "horizon_s": args.horizon, "window_s": args.window, "n_windows": win.n_windows, "programs": {}}
    for name, (fn, fargs) in programs.items():
        traces = []
        for _ in range(max(1, args.repeats)):
            t0 = time.perf_counter()
            traced = jax.jit(fn).trace(*fargs)
            traces.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        traced.lower()
        lower = time.perf_counter() - t0
        row = {"trace_s": min(traces), "lower_s": lower, "eqns": count_eqns(traced.jaxpr.jaxpr)}
        out["programs"][name] = row
        print(f"{commit} {name:9s} trace {row['trace_s']:6.1f} s  lower {lower:5.1f} s  equations {row['eqns']}",
              flush=True)
        if args.exported:
            row.update(exported_costs(fn, fargs))
            print(f"{commit} {name:9s} export {row['export_s']:6.1f} s  then read + lower {row['read_lower_s']:5.2f} s "
                  f"({row['exported_mb']:.1f} MB)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
