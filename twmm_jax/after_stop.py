"""python -m twmm_jax.after_stop: do the gains stay up once a carry is over?

tune.evaluate judges each scenario over its own length, and the held-out turns and the turning
carries hold only 3 s after their stop. Here each of them (the default held-out set's turns and
the partner range's turning carries, 21 turns) runs on past its own end, the human holding the
object still where it stopped, to --seconds; a row per scenario, a column per gain set: the
time the robot fell, or "up". MuJoCo's C engine, float64, the controller's default design (the
CPU default's). Gains: the working paper gains and each run directory's or best_params.json's
tuned gains given.

    python -m twmm_jax.after_stop docs/tune_cpu_sep/seed0 docs/tune_cpu_sep/seed2 --seconds 30
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

DEFAULT_SECONDS = 30.0


def gain_sets(paths) -> dict:
    """{'working': the working paper gains, then each path's tuned controller (a run directory or
    its best_params.json: its all_tuned_params), named by the path}."""
    from twmm_jax.control import params as P

    sets = {"working": P.PAPER}
    for path in paths:
        p = pathlib.Path(path)
        best = p / "best_params.json" if p.is_dir() else p
        if not best.exists():
            raise ValueError(f"{path}: no best_params.json there")
        tuned = json.loads(best.read_text())["all_tuned_params"]
        sets[str(path)] = P.PAPER._replace(**{k: v for k, v in tuned.items() if k in P.Params._fields})
    return sets


def scenario_set(gravity: float):
    """The held-out set's turns and the turning carries, stacked."""
    import jax

    from twmm_jax import scenarios as S

    held = S.build(S.held_out(), gravity)
    turning = S.turning_carries(gravity)
    items, labels, own = [], [], []
    for prefix, st, keep in (("held_out:", held, lambda label: "turn" in label), ("turning:", turning, lambda label: True)):
        for i, label in enumerate(st.labels):
            if keep(label):
                items.append(jax.tree.map(lambda a, i=i: a[i], st.scenarios))
                labels.append(prefix + label)
                own.append(st.durations[i])
    return S.stack(items, labels, durations=own)


def fall_times(robot, sets: dict, scen, seconds: float):
    """A DataFrame: per scenario its own length and, per gain set, the time of the fall (NaN: up)."""
    import numpy as np
    import pandas as pd

    from twmm_jax import c_loop, sim
    from twmm_jax.control import params as P

    n_steps = sim.n_steps_for(robot, seconds)
    run = c_loop.make_batch_rollout(robot, n_steps)
    trace = c_loop.over_set(run, P.stack([P.as_arrays(p) for p in sets.values()]), scen.scenarios)
    fallen, t = np.asarray(trace.fallen), np.asarray(trace.t)  # (gain sets, scenarios, rows)
    df = pd.DataFrame({"scenario": scen.labels, "own_s": np.round(scen.durations, 2)})
    for k, name in enumerate(sets):
        first = np.argmax(fallen[k], axis=1)
        df[name] = np.where(fallen[k].any(axis=1), t[k, np.arange(scen.size), first], np.nan)
    return df


def format_table(df) -> str:
    cols = [c for c in df.columns if c not in ("scenario", "own_s")]
    width = max(8, *(len(c) for c in cols))
    lines = ["scenario".ljust(34) + "own s".rjust(7) + "".join(c.rjust(width + 2) for c in cols)]
    for _, r in df.iterrows():
        cells = "".join(("up" if r[c] != r[c] else f"{r[c]:.1f}").rjust(width + 2) for c in cols)
        lines.append(str(r["scenario"]).ljust(34) + f"{r['own_s']:7.1f}" + cells)
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.after_stop", description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", help="run directories or best_params.json files (their tuned gains as columns)")
    ap.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, help="how long every scenario runs, s (past its own end)")
    ap.add_argument("--out", default=None, help="also write the table as CSV here")
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error(f"--seconds must be positive, got {args.seconds}")

    from twmm_jax import precision

    precision.set_precision("float64")
    precision.enable_compilation_cache()
    from twmm_jax import robot as rb

    try:
        sets = gain_sets(args.runs)
    except ValueError as e:
        ap.error(str(e))
    robot = rb.load()
    df = fall_times(robot, sets, scenario_set(float(robot.geometry.gravity)), args.seconds)
    print(format_table(df))
    print(f"fall times in s (up: still up at {args.seconds:g} s); every scenario held still past its own end")
    if args.out:
        df.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
