"""python -m benchmarks.window_outliers: what dropping a hybrid run's exploding windows
(twmm_jax.windows' `outlier`) would have done to its gradient steps, judged on its own training
problem in MuJoCo's C engine.

Two stages, which can run on different machines:

    # 1. every window's gradient at the candidates the run refined, on MJX (the run's precision)
    python -m benchmarks.window_outliers grads docs/hybrid_gpu_h100_150s/hybrid_s0 --iterations 1,2 --per-call 2 --out w.npz
    # 2. the step each outlier factor gives, re-scored along its line (C engine, float64)
    python -m benchmarks.window_outliers line w.npz --out w.csv

Stage 1 takes, at each iteration of --iterations, the candidate the run differentiated (its row
with windows > 0), rolls it out from rest on MuJoCo's C engine for the windows' starts (the run's
started from its generation's MJX rollouts of the same parameters: the engines agree to round-off
while the robot is up, tests/test_windows.py), differentiates every window on MJX and keeps its
gradient (twmm_jax.windows' per_window), its norm, its fall flags and whether the fall rule keeps
it. Stage 2 reduces them per --factors (0: today's mean over the scenarios; f: without the
windows whose norm passes f times the kept windows' median), takes the run's step from each (its
optimiser from a fresh state on tune.methods.clipped's gradient, as the hybrid's refine), and
gives the training loss at z + c step for each c of --fractions beside the parent's. A factor
earns its place where it leaves the steps that descended alone and turns the ones that climbed.
On the 2-core CPU pass `--per-call 2`: a program of all 16 scenarios' 160 windows compiled and then
never finished, every XLA:CPU thread idle (docs/gpu.md, "Where the exploding gradients came from").
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.window_outliers", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    g = sub.add_parser("grads", help="every window's gradient at the run's refined candidates (stage 1, MJX)")
    g.add_argument("run", help="a tune.optimize --method hybrid run directory")
    g.add_argument("--iterations", default="", help="comma-separated; default: every iteration that differentiated")
    g.add_argument("--precision", default=None, choices=("float32", "float64"), help="default: the run's")
    g.add_argument("--per-call", type=int, default=0, help="scenarios per MJX call (default: all of a bucket in one)")
    g.add_argument("--out", required=True, help=".npz, rewritten after each iteration")
    t = sub.add_parser("line", help="each factor's step re-scored on the C engine (stage 2)")
    t.add_argument("grads", help="stage 1's .npz")
    t.add_argument("--factors", default="0,1000,100,10", help="outlier factors (0: none dropped)")
    t.add_argument("--fractions", default="0,1,2,4", help="multiples c of each step (0: the parent)")
    t.add_argument("--out", default=None, help="CSV of every (iteration, factor, fraction)")
    return ap


def parents(run: pathlib.Path, problem, iterations: list[int]) -> list[tuple[int, np.ndarray, float, float]]:
    """[(iteration, z, its loss in the run, the run's gradient norm there)] of the candidates the
    run differentiated, in the search's coordinates of its problem."""
    from benchmarks.methods_clock import history
    from tune import transform as T

    h = history(run)
    if str(h["method"].iloc[0]) != "hybrid":
        raise SystemExit(f"window_outliers: {run} is a {h['method'].iloc[0]} run, not a hybrid one")
    rows = h[h["windows"] > 0]
    if iterations:
        missing = sorted(set(iterations) - set(rows["iteration"].astype(int)))
        if missing:
            raise SystemExit(f"window_outliers: {run} differentiated nothing at iteration(s) {missing}")
        rows = rows[rows["iteration"].isin(iterations)]
    return [(int(r["iteration"]), np.asarray(T.to_z(r[list(problem.names)].to_numpy(float), problem.low, problem.high)),
             float(r["loss"]), float(r["grad_norm"])) for _, r in rows.iterrows()]


def grads(args, command: str) -> int:
    import jax
    import jax.numpy as jnp

    from tune import evaluate as EV
    from tune import problem as PR
    from twmm_jax import cost, sim
    from twmm_jax import devices as D
    from twmm_jax import robot as rb
    from twmm_jax import windows as W
    from twmm_jax.control import controller as ctl

    run = pathlib.Path(args.run)
    cfg = EV.load_config(run)
    cfg["tune"]["engine"] = "c"  # the base gains' reference rollouts
    robot = rb.load()
    problem = PR.build(cfg, robot)
    its = [int(i) for i in args.iterations.split(",") if i.strip()]
    todo = parents(run, problem, its)
    rows = max(1, round(cfg["tune"]["window"] / (robot.dt * sim.DECIMATION)))
    transform = lambda z: PR.to_theta(problem, z)  # noqa: E731
    programs = []
    for idx, n_steps in problem.buckets:
        kw = dict(weights=cost.LossWeights(**cfg["weights"]), design=ctl.Design(**cfg["controller"]), transform=transform)
        on_c = W.make(robot, n_steps, min(rows * sim.DECIMATION, n_steps), problem.names, engine="c", **kw)
        win = W.make(robot, n_steps, min(rows * sim.DECIMATION, n_steps), problem.names, **kw)
        programs.append((np.asarray(idx), jax.jit(on_c.forward), jax.jit(win.per_window)))
    whole = len(programs) == 1
    part = lambda tree, idx: tree if whole else jax.tree.map(lambda a: jnp.asarray(a)[idx], tree)  # noqa: E731
    out = {"command": command, "device": D.describe(jax.devices()[:1]), "run": str(run),
           "config": json.dumps(cfg, default=str)}
    for it, z, loss, gnorm in todo:
        zj = jnp.asarray(z, jnp.result_type(float))
        t0 = time.perf_counter()
        for b, (idx, forward, per_window) in enumerate(programs):
            sc, ref = part(problem.scenarios.scenarios, idx), part(problem.reference, idx)
            starts = jax.device_get(forward(zj, problem.base, sc))
            n = len(np.asarray(idx))
            k = args.per_call or n
            cut = lambda i: (jax.tree.map(lambda a: a[i:i + k], t) for t in (sc, starts, ref))  # noqa: E731
            parts = [jax.device_get(per_window(zj, problem.base, *cut(i))) for i in range(0, n, k)]
            evs, g, fallen = jax.tree.map(lambda *a: np.concatenate(a), *parts)
            key = f"it{it}_b{b}"
            out.update({f"{key}_grads": np.asarray(g), f"{key}_fallen": np.asarray(fallen),
                        f"{key}_loss": np.asarray(evs.loss), f"{key}_idx": idx})
        out[f"it{it}_z"], out[f"it{it}_run"] = z, np.array([loss, gnorm])
        print(f"iteration {it}: {time.perf_counter() - t0:.1f} s (the run's loss {loss:.4f}, gradient norm {gnorm:.3g})",
              flush=True)
        np.savez(args.out, iterations=np.array([p[0] for p in todo if f"it{p[0]}_z" in out]), buckets=len(programs),
                 **{k: (np.asarray(v) if not isinstance(v, str) else np.array(v)) for k, v in out.items()})
    return 0


def reduced(data, it: int, factor: float, n_rows_of) -> tuple[np.ndarray, int, int, int]:
    """(gradient, windows, dropped, exploded) of iteration `it`'s saved windows at an outlier
    factor, over its buckets as tune.methods' windowed gradient takes it (each bucket's
    twmm_jax.windows.kept_mean weighted by its scenarios with a kept window)."""
    import jax.numpy as jnp

    from twmm_jax import windows as W

    total, oks, windows, dropped, exploded = 0.0, 0, 0, 0, 0
    for b in range(int(data["buckets"])):
        g = jnp.asarray(np.asarray(data[f"it{it}_b{b}_grads"], float))
        fallen = jnp.asarray(data[f"it{it}_b{b}_fallen"])
        grad, ok, _, _, keep, wild = W.kept_mean(g, fallen, *n_rows_of(b, fallen), factor)
        total = total + int(np.sum(ok)) * np.asarray(grad)
        oks += int(np.sum(ok))
        windows, dropped, exploded = windows + keep.size, dropped + int(keep.size - np.sum(keep)), exploded + int(np.sum(wild))
    return total / max(oks, 1), windows, dropped, exploded


def line(args, command: str) -> int:
    import jax
    import jax.numpy as jnp
    import optax
    import pandas as pd

    from tune import methods as M
    from tune import problem as PR
    from twmm_jax import robot as rb
    from twmm_jax import sim

    data = np.load(args.grads)
    cfg = json.loads(str(data["config"]))
    cfg["tune"]["engine"] = "c"
    robot = rb.load()
    problem = PR.build(cfg, robot)
    t = cfg["tune"]
    onset = int(round(1.0 / (robot.dt * sim.DECIMATION)))  # windows.make's default fall_onset

    def n_rows_of(b, fallen):
        return problem.buckets[b][1] // sim.DECIMATION, onset

    factors = [float(f) for f in args.factors.split(",") if f.strip()]
    fractions = [float(c) for c in args.fractions.split(",") if c.strip()]
    opt = getattr(optax, t["optimizer"])(t["learning_rate"])
    rows = []
    for it in np.asarray(data["iterations"]).tolist():
        z = np.asarray(data[f"it{it}_z"], float)
        run_loss, run_norm = np.asarray(data[f"it{it}_run"], float)
        for f in factors:
            g, windows, dropped, exploded = reduced(data, it, f, n_rows_of)
            zj = jnp.asarray(z)
            updates, _ = opt.update(jnp.asarray(M.clipped(g, t["clip_norm"])), opt.init(zj), zj)
            step = np.asarray(updates, float)
            if not np.any(step):
                continue
            zs = np.stack([z + c * step for c in fractions])
            ev = jax.device_get(problem.evaluate_batch(zs, problem.scenarios.scenarios, problem.reference))
            for c, loss, fell in zip(fractions, np.asarray(ev.loss), np.asarray(ev.metrics.fell)):
                rows.append({"iteration": it, "factor": f, "grad_norm": M.norm64(g), "windows": windows, "dropped": dropped,
                             "exploded": exploded, "step_norm": float(np.linalg.norm(step)), "fraction": c,
                             "loss": float(loss), "fell": float(fell), "run_loss": run_loss, "run_grad_norm": run_norm})
        print(f"iteration {it}", file=sys.stderr, flush=True)
    df = pd.DataFrame(rows)
    if args.out:
        df.to_csv(args.out, index=False)
    table = df.pivot_table(index=["iteration", "run_grad_norm", "factor", "grad_norm", "exploded"], columns="fraction",
                           values="loss")
    table.columns = [f"c={c:g}" for c in table.columns]
    print(f"# {command}")
    print(table.reset_index().to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    return 0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    command = "python -m benchmarks.window_outliers " + " ".join(argv if argv is not None else sys.argv[1:])
    from twmm_jax import precision

    if args.stage == "grads":
        from tune import evaluate as EV

        prec = args.precision or EV.load_config(pathlib.Path(args.run))["tune"]["precision"]
    else:
        prec = "float64"
    precision.set_precision(prec)
    precision.enable_compilation_cache()
    return grads(args, command) if args.stage == "grads" else line(args, command)


if __name__ == "__main__":
    sys.exit(main())
