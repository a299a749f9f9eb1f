"""python -m twmm_jax.force_phases: where in a carry the human's force is spent.

A scenario's desired velocity is piecewise linear between its knots, and each piece is a phase:
at rest before the carry, speeding up, cruising, turning (the same speed, another heading),
slowing down, holding after the stop. Per scenario and gain set this prints the RMS human force
over the scenario's own length (what tune.evaluate judges) and, per phase, the RMS within it and
its share of the mean square (the shares sum to 100 %: RMS^2 is the time-weighted sum of the
phases' mean squares), and the time of a fall (the trace holds 0 N from then on, so a set that
falls looks light). MuJoCo's C engine, float64, the controller's default design. Gains: the
working paper gains and each run directory's or best_params.json's tuned gains given.

    python -m twmm_jax.force_phases docs/tune_cpu_sep_zen5/seed0 docs/tune_cpu_sep_zen5/seed1 \
        docs/tune_cpu_sep_zen5/seed2 docs/tune_cpu_sep_zen5/seed3 --set partners --out docs/force_phases_partners.csv
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

PHASES = ("rest", "speed-up", "cruise", "turn", "slow-down", "hold")
SETS = ("partners", "held_out", "turning")
STILL = 1e-9  # m/s: a knot's speed at or below this is at rest


def phase_kinds(t_knots, v_knots) -> list[str]:
    """The PHASES kind of each piece between consecutive knots (len(t_knots) - 1 of them); pieces
    of zero length (a scenario's padding knots) are named like any other and hold no rows."""
    v = np.asarray(v_knots, float)
    speed = np.linalg.norm(v, axis=1)
    kinds, moved = [], False
    for i in range(len(speed) - 1):
        a, b = speed[i], speed[i + 1]
        if a <= STILL and b <= STILL:
            kinds.append("hold" if moved else "rest")
            continue
        moved = True
        if b > a * (1 + 1e-9):
            kinds.append("speed-up")
        elif b < a * (1 - 1e-9):
            kinds.append("slow-down")
        else:
            same = float(np.dot(v[i], v[i + 1])) >= (1 - 1e-9) * a * b
            kinds.append("cruise" if same else "turn")
    return kinds


def breakdown(force, dt: float, t_knots, v_knots, n_rows: int) -> dict[str, float]:
    """{'rms': the RMS of the horizontal force over the first n_rows rows (cost.metrics' force_rms
    over tune.evaluate's rows), then per phase kind present '<kind> rms' and '<kind> share' (of the
    mean square, 0..1)}. force: (T, 2 or 3) in Sigma_W, N, row r at (r + 1) dt s (a trace's rows:
    its own `t` stops at a fall); a third, vertical component is left out."""
    f2 = np.sum(np.asarray(force, float)[:n_rows, :2] ** 2, axis=-1)
    t = dt * np.arange(1, len(f2) + 1)
    total = float(np.sum(f2))
    out = {"rms": float(np.sqrt(total / len(f2)))}
    tk = np.asarray(t_knots, float)
    piece = np.clip(np.searchsorted(tk, t - 1e-9 * dt, side="left") - 1, 0, len(tk) - 2)  # t in (tk[i], tk[i+1]]
    kinds = phase_kinds(tk, v_knots)
    for kind in PHASES:
        rows = np.isin(piece, [i for i, k in enumerate(kinds) if k == kind])
        if rows.any():
            out[f"{kind} rms"] = float(np.sqrt(np.mean(f2[rows])))
            out[f"{kind} share"] = float(np.sum(f2[rows]) / total) if total > 0 else 0.0
    return out


def scenario_set(name: str, gravity: float):
    from twmm_jax import scenarios as S

    if name == "partners":
        return S.partner_range(gravity)
    if name == "held_out":
        return S.build(S.held_out(), gravity)
    if name == "turning":
        return S.turning_carries(gravity)
    raise ValueError(f"--set must be one of {', '.join(SETS)}, got {name!r}")


def table(robot, sets: dict, scen):
    """A DataFrame: a row per (scenario, gain set): breakdown()'s columns and `fell_s` (NaN: up)."""
    import pandas as pd

    from twmm_jax import c_loop, sim
    from twmm_jax.control import params as P

    n_steps = sim.n_steps_for(robot, max(scen.durations))
    run = c_loop.make_batch_rollout(robot, n_steps)
    trace = c_loop.over_set(run, P.stack([P.as_arrays(p) for p in sets.values()]), scen.scenarios)
    f, fallen = np.asarray(trace.f_hum), np.asarray(trace.fallen)
    tk, vk = np.asarray(scen.scenarios.t_knots), np.asarray(scen.scenarios.v_knots)
    dt = robot.dt * sim.DECIMATION
    rows = []
    for j, label in enumerate(scen.labels):
        n = sim.n_steps_for(robot, scen.durations[j]) // sim.DECIMATION  # tune.evaluate's rows
        for k, name in enumerate(sets):
            fell = fallen[k, j, :n]
            rows.append({"scenario": label, "gains": name, **breakdown(f[k, j], dt, tk[j], vk[j], n),
                         "fell_s": dt * (1 + int(np.argmax(fell))) if fell.any() else float("nan")})
    return pd.DataFrame(rows)


def format_table(df) -> str:
    kinds = [k for k in PHASES if f"{k} rms" in df.columns]
    width = max(10, *(len(g) for g in df["gains"]))
    head = "scenario".ljust(24) + "gains".ljust(width + 2) + "RMS N".rjust(7) + "".join(f"{k:>17s}" for k in kinds) + "   fell s"
    lines = [head, " " * (24 + width + 9) + "".join(f"{'N (share)':>17s}" for _ in kinds)]
    for _, r in df.iterrows():
        cells = "".join(" " * 17 if r[f"{k} rms"] != r[f"{k} rms"] else  # NaN: the scenario has no such phase
                        f"{r[f'{k} rms']:6.2f} ({100 * r[f'{k} share']:3.0f} %)".rjust(17) for k in kinds)
        fell = "up" if r["fell_s"] != r["fell_s"] else f"{r['fell_s']:.2f}"
        lines.append(str(r["scenario"]).ljust(24) + str(r["gains"]).ljust(width + 2) + f"{r['rms']:7.2f}" + cells + fell.rjust(9))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.force_phases", description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", help="run directories or best_params.json files (their tuned gains)")
    ap.add_argument("--set", default="partners", help=f"the scenario set: {', '.join(SETS)} (tune.evaluate's groups)")
    ap.add_argument("--out", default=None, help="also write the table as CSV here")
    args = ap.parse_args(argv)

    from twmm_jax import after_stop, precision

    precision.set_precision("float64")
    precision.enable_compilation_cache()
    from twmm_jax import robot as rb

    robot = rb.load()
    try:
        sets = after_stop.gain_sets(args.runs)
        scen = scenario_set(args.set, float(robot.geometry.gravity))
    except ValueError as e:
        ap.error(str(e))
    df = table(robot, sets, scen)
    print(format_table(df))
    print("RMS human force over each scenario's own length; per phase the RMS within it and its share of the mean square")
    if args.out:
        df.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
