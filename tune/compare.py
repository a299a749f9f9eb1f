"""python -m tune.compare: the gradient, CMA-ES and random search on one rollout budget, judged the same way.

    python -m tune.compare --out DIR                          # the three at the device's default size
    python -m tune.compare --out DIR --methods gradient --size cpu --no-judge   # one of them, elsewhere
    python -m tune.compare --out DIR --popsize 24             # any tune.optimize flag, for every method

Each method is one `python -m tune.optimize` run in DIR/METHOD (a finished run is kept, a stopped
one resumed: nothing is lost or repeated), on the same configuration and the same number of
rollouts: the black-box methods get the configuration's budget; the gradient gets as many starts as
CMA-ES has candidates a generation and as many iterations as the budget then buys (starts x
scenarios rollouts an iteration). Then each method's best candidate is judged the same way, in one
engine and precision (--judge-engine, --judge-precision; MuJoCo's C engine in float64 by default):

- its loss re-scored on the training problem (the training set over the training horizon), beside
  the working paper gains' (the start of every method);
- `tune.evaluate DIR/METHOD` (the paper's whole scenario, the held-out set, the partner range).

DIR/compare.csv and the printed table hold one row per method: the rollouts spent, the search's
wall time and where it ran, the best training loss as the run saw it and as re-scored, and the
tuned-versus-paper rows of the evaluation. Methods can run on different machines into one DIR
(the gradient on a GPU, say, with --no-judge there); the judging then runs where the last call
does. A DIR keeps the configuration it was started with: other flags on a later call are an error.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time
import tomllib
from typing import Any

from tune import config as C
from tune import optimize as OPT

METHODS = ("gradient", "cmaes", "random")
COMPARE = "compare.toml"  # the configuration every method of DIR shares
RUN_INFO = "compare_run.json"  # per method: where its search ran and its wall time
# what may differ between the calls that fill one DIR: the engine follows the device
_PER_DEVICE = {("tune", "engine")}
JUDGED = ("paper", "held_out", "partners")


def plan(cfg: dict[str, Any], n_scenarios: int) -> dict[str, dict[str, int]]:
    """Per method, the flags that give it the configuration's rollout budget.

    The budget is `tune.budget`, or (0) the gradient's iterations x starts x scenarios. The gradient
    runs CMA-ES's population as starts; a budget that is not a multiple of one iteration's rollouts
    is rounded down, for every method alike.
    """
    from tune import methods as M

    t = cfg["tune"]
    d = len(t["params"])
    budget = C.rollout_budget(t, n_scenarios)
    lam = M.population_size("cmaes", t, d)
    per_iteration = lam * n_scenarios
    iterations = budget // per_iteration
    if iterations < 1:
        raise ValueError(f"a budget of {budget} rollouts buys no iteration of {lam} candidates x {n_scenarios} "
                         f"scenarios ({per_iteration} rollouts); raise --budget")
    spent = iterations * per_iteration
    return {"gradient": {"starts": lam, "iterations": iterations, "polish": 0},  # tune.polish: CMA-ES's, in its budget
            "cmaes": {"budget": spent, "popsize": lam, "polish": t["polish"]},
            "random": {"budget": spent, "popsize": lam, "polish": 0}}


def _shared(cfg: dict[str, Any]) -> dict[str, Any]:
    """The configuration less what a method or the device sets."""
    out = {s: dict(v) for s, v in cfg.items()}
    for section, key in _PER_DEVICE | {("tune", k) for k in ("method", "starts", "iterations", "budget", "popsize")}:
        out[section].pop(key, None)
    return out


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tune.compare", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]) + "\nOther flags go to every tune.optimize run.")
    ap.add_argument("--out", required=True, help="the comparison's directory (one run per method in it)")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    ap.add_argument("--judge-engine", choices=("c", "mjx"), default="c")
    ap.add_argument("--judge-precision", choices=("float32", "float64"), default="float64")
    ap.add_argument("--judge-horizon", type=float, default=0.0,
                    help="seconds of every evaluation scenario (default 0: each whole, as tune.evaluate judges)")
    ap.add_argument("--no-judge", action="store_true", help="run the searches only (judge on a later call)")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    # this process only reads the device and judges: it must not take the GPU's memory from the searches it starts
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    args, rest = parser().parse_known_args(argv)
    try:
        return run(args, rest)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _resolved(rest: list[str]) -> tuple[dict[str, Any], argparse.Namespace]:
    """The configuration the pass-through flags give on this device (tune.optimize's own rules)."""
    for flag in ("--method", "--out", "--resume", "--no-evaluate", "--stop-after"):
        if any(a == flag or a.startswith(flag + "=") for a in rest):
            raise ValueError(f"{flag} is set by tune.compare itself; leave it out")
    ns = OPT.parser().parse_args(rest + ["--out", "unused"])
    return OPT.configuration(ns, OPT.sized_for_gpu(ns)), ns


def run(args, rest: list[str]) -> int:
    methods = [m for m in args.methods.split(",") if m]
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r} in --methods; known: {', '.join(METHODS)}")
    if not methods:
        raise ValueError("--methods is empty")
    if args.judge_horizon < 0:
        raise ValueError(f"--judge-horizon must be >= 0 seconds, got {args.judge_horizon:g}")
    from twmm_jax import precision as PREC

    PREC.set_precision(args.judge_precision)  # this process only judges; each search sets its own
    out = pathlib.Path(args.out)
    cfg, _ = _resolved(rest)
    shared = _shared(cfg)
    path = out / COMPARE
    if path.exists():
        with open(path, "rb") as f:
            before = json.loads(json.dumps(_shared(C.saved(tomllib.load(f)))))  # keys added since: as they were
        if before != json.loads(json.dumps(shared)):
            diff = sorted(f"{s}.{k}" for s in shared for k in set(shared[s]) | set(before.get(s, {}))
                          if shared[s].get(k) != before.get(s, {}).get(k))
            raise ValueError(f"{out} was started with another configuration (differs in {', '.join(diff)}); "
                             f"pass the same flags or choose another --out")
    else:
        import tomli_w

        out.mkdir(parents=True, exist_ok=True)
        path.write_bytes(tomli_w.dumps(shared).encode())
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S

    n_sc = S.build(C.set_spec(cfg["scenarios"]), float(rb.load().geometry.gravity)).size
    flags = plan(cfg, n_sc)
    for m in methods:
        _search(out / m, m, rest + [f"--{k}={v}" for k, v in flags[m].items()], args.no_progress)
    if args.no_judge:
        print(f"searched {', '.join(methods)} in {out}; judge every finished method there with `python -m tune.compare "
              f"--out {out} --methods {','.join(methods)}` and the same flags (its finished searches are kept)", file=sys.stderr)
        return 0
    import pandas as pd

    done = [m for m in METHODS if (out / m / "best_params.json").exists()]
    stopped = [m for m in METHODS if m not in done and (out / m / "history.parquet").exists()]
    missing = [m for m in METHODS if m not in done and m not in stopped]
    if not done and not stopped:
        raise ValueError(f"no method has run in {out}")
    frames = [judge(out, done, args.judge_engine, args.judge_precision, args.judge_horizon)] if done else []
    from tune import methods as M

    total = {m: M.iterations_for(m, {**cfg["tune"], **flags[m]}, len(cfg["tune"]["params"]), n_sc) for m in METHODS}
    frames += [progress(out, stopped, total)] if stopped else []
    df = pd.concat(frames, ignore_index=True)
    df.to_csv(out / "compare.csv", index=False)
    print(format_table(df))
    if missing:
        print(f"not yet run in {out}: {', '.join(missing)}", file=sys.stderr)
    print(f"wrote {out / 'compare.csv'}", file=sys.stderr)
    return 0


def _device() -> str:
    from twmm_jax import devices as D

    return D.describe(D.local_devices(None))


def _run_info(run_dir: pathlib.Path) -> dict[str, Any]:
    """DIR/METHOD/compare_run.json: the calls that searched there (device, wall s, exit code)."""
    path = run_dir / RUN_INFO
    return json.loads(path.read_text()) if path.exists() else {"calls": []}


def _where(run_dir: pathlib.Path) -> dict[str, Any]:
    """A table row's wall time (all calls) and devices of one method's search."""
    calls = _run_info(run_dir)["calls"]
    return {"wall_s": sum(c["wall_s"] for c in calls) or float("nan"),
            "devices": "; ".join(sorted({c["device"] for c in calls})) or "unrecorded"}


def _search(run_dir: pathlib.Path, method: str, flags: list[str], quiet: bool) -> None:
    """Run (or resume, or keep) one method's search; record where it ran and its wall time."""
    if (run_dir / "best_params.json").exists():
        print(f"{method}: finished in {run_dir}, kept", file=sys.stderr)
        return
    if (run_dir / "checkpoint.pkl").exists():
        cmd = ["--resume", str(run_dir)]
    else:
        cmd = ["--out", str(run_dir), f"--method={method}"] + flags
    cmd = [sys.executable, "-m", "tune.optimize", *cmd, "--no-evaluate"] + (["--no-progress"] if quiet else [])
    print(f"{method}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    code = subprocess.call(cmd)
    wall = time.perf_counter() - t0
    info = _run_info(run_dir)
    info["calls"].append({"device": _device(), "wall_s": wall, "exit": code})
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RUN_INFO).write_text(json.dumps(info, indent=1))
    if code != 0:
        raise ValueError(f"{method}'s run in {run_dir} stopped with exit code {code}; run the same command again "
                         f"to resume it")
    if not (run_dir / "best_params.json").exists():
        raise ValueError(f"{method}'s run in {run_dir} has not finished; run the same command again to resume it")


def _rescore(out: pathlib.Path, methods: list[str], engine: str):
    """Each method's best and the working gains on the training problem, in one engine: losses."""
    import jax
    import numpy as np

    from tune import evaluate as EV
    from tune import problem as PR
    from tune import report
    from tune import transform as T
    from twmm_jax import robot as rb

    robot = rb.load()
    cfg = EV.load_config(out / methods[0])
    cfg["tune"]["engine"] = engine
    problem = PR.build(cfg, robot)
    zs = [problem.z0]
    for m in methods:
        best = report.load_best(out / m)
        theta = np.array([best["all_tuned_params"][n] for n in problem.names])
        zs.append(np.asarray(T.to_z(theta, problem.low, problem.high)))
    ev = jax.device_get(problem.evaluate_batch(np.stack(zs), problem.scenarios.scenarios, problem.reference))
    return float(ev.loss[0]), {m: float(ev.loss[i + 1]) for i, m in enumerate(methods)}, \
        {m: float(ev.metrics.fell[i + 1]) for i, m in enumerate(methods)}


def judge(out: pathlib.Path, methods: list[str], engine: str, precision: str, horizon: float = 0.0):
    """One row per finished method: budget, wall, losses, and tune.evaluate's tuned-vs-paper rows."""
    import pandas as pd

    if not methods:
        raise ValueError(f"no method has finished in {out}")
    for m in methods:
        run_dir = out / m
        stamp = run_dir / "compare_judged.json"
        judged = json.loads(stamp.read_text()) if stamp.exists() else None
        how = {"engine": engine, "precision": precision, "horizon": horizon}
        if judged != how or not (run_dir / "evaluation.csv").exists():
            cmd = [sys.executable, "-m", "tune.evaluate", str(run_dir), "--engine", engine, "--precision", precision,
                   "--horizon", f"{horizon:g}", "--no-engine-check", "--no-animation"]
            print(f"{m}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
            if subprocess.call(cmd) != 0:
                raise ValueError(f"tune.evaluate failed on {run_dir}")
            stamp.write_text(json.dumps(how))
    paper_loss, losses, fell = _rescore(out, methods, engine)
    rows = []
    for m in methods:
        run_dir = out / m
        history = pd.read_parquet(run_dir / "history.parquet")
        best = json.loads((run_dir / "best_params.json").read_text())["best"]
        ev = pd.read_csv(run_dir / "evaluation.csv")
        row = {"method": m, "rollouts": int(history["rollouts"].max()), "search_s": float(history["elapsed_s"].max()),
               **_where(run_dir), "train_loss_run": float(best["loss"]), "train_loss": losses[m], "train_fell": fell[m],
               "paper_gains_train_loss": paper_loss}
        for grp in JUDGED:
            for params, prefix in (("tuned", grp), ("paper", f"{grp}_paper")):
                r = ev[(ev["group"] == grp) & (ev["params"] == params)].iloc[0]
                row.update({f"{prefix}_force_rms": r["force_rms"], f"{prefix}_force_peak": r["force_peak"],
                            f"{prefix}_balance_rms": r["balance_rms"], f"{prefix}_falls": int(r["falls"])})
            r = ev[(ev["group"] == grp) & (ev["params"] == "tuned")].iloc[0]
            row[f"{grp}_vs_paper"] = r["burden_vs_paper"]
            row[f"{grp}_vs_paper_upright"] = r["burden_vs_paper_upright"]
        rows.append(row)
    df = pd.DataFrame(rows)
    df["status"] = "finished"
    df["judge"] = f"{engine} engine, {precision}" + (f", {horizon:g} s of each scenario" if horizon else "")
    return df


def progress(out: pathlib.Path, methods: list[str], total: dict[str, int]):
    """Rows for runs that stopped before their last iteration: what they spent and their best so
    far, in their own engine (not judged: a stopped run has no best_params.json)."""
    import pandas as pd

    rows = []
    for m in methods:
        h = pd.read_parquet(out / m / "history.parquet")
        ok = h[h["finite"] & (h["fell"] < 0.5)]
        rows.append({"method": m, "status": f"stopped after {int(h['iteration'].max()) + 1} of {total[m]} iterations",
                     "rollouts": int(h["rollouts"].max()), "search_s": float(h["elapsed_s"].max()),
                     **_where(out / m),
                     "train_loss_run": float(ok["loss"].min()) if len(ok) else float("nan"),
                     "start_loss_run": float(h[h["iteration"] == 0]["loss"].min())})
    return pd.DataFrame(rows)


def format_table(df) -> str:
    stopped = df[df["status"] != "finished"]
    df = df[df["status"] == "finished"]
    lines = [f"{r.method}: {r.status} ({r.rollouts} rollouts, {r.search_s:.0f} s of search on {r.devices}); best "
             f"training loss so far {r.train_loss_run:.3f} in its own engine (first iteration's best {r.start_loss_run:.3f})"
             for r in stopped.itertuples()]
    if df.empty:
        return "\n".join(lines)
    lines += [f"judged in the {df.iloc[0].judge}; train loss = the training problem's (paper gains: "
             f"{df.iloc[0].paper_gains_train_loss:.3f}); RMS force change against the paper gains (upright)",
             f"{'method':<9}{'rollouts':>9}{'search s':>9}{'train loss':>11}{'(run)':>8}"
             f"{'paper RMS':>14}{'peak N':>7}{'balance':>9}{'falls':>6}{'held out RMS':>18}{'falls':>6}"
             f"{'partners RMS':>18}{'falls':>6}"]
    for r in df.itertuples():
        lines.append(
            f"{r.method:<9}{r.rollouts:>9}{r.search_s:>9.0f}{r.train_loss:>11.3f}{r.train_loss_run:>8.3f}"
            f"{r.paper_vs_paper:>+14.0%}{r.paper_force_peak:>7.1f}{r.paper_balance_rms:>9.4f}{int(r.paper_falls):>6}"
            f"{r.held_out_vs_paper:>+11.0%} ({r.held_out_vs_paper_upright:>+4.0%}){int(r.held_out_falls):>6}"
            f"{r.partners_vs_paper:>+11.0%} ({r.partners_vs_paper_upright:>+4.0%}){int(r.partners_falls):>6}")
    r = df.iloc[0]
    lines.append(f"{'paper gains':<9}{'':>9}{'':>9}{r.paper_gains_train_loss:>11.3f}{'':>8}{0:>+14.0%}"
                 f"{r.paper_paper_force_peak:>7.1f}{r.paper_paper_balance_rms:>9.4f}{int(r.paper_paper_falls):>6}{0:>+11.0%}{'':>7}"
                 f"{int(r.held_out_paper_falls):>6}{0:>+11.0%}{'':>7}{int(r.partners_paper_falls):>6}")
    for r in df.itertuples():
        lines.append(f"{r.method}: searched on {r.devices}, {r.wall_s:.0f} s wall")
    return "\n".join(lines[len(stopped):] + lines[:len(stopped)])


if __name__ == "__main__":
    sys.exit(main())
