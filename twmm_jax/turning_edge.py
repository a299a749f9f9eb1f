"""python -m twmm_jax.turning_edge: past the partner range, where no gain set carries through a turn.

    python -m twmm_jax.turning_edge                          # EDGE_GRID, 32 drawn gain sets, the modelled robot
    python -m twmm_jax.turning_edge --draws 64 --spread 0.5 --out docs/turning_edge.csv

The carries of twmm_jax.turning (a 90-degree turn over 1.5 s, scenarios.turning_carry) with heavier
objects and higher speeds than the range the tuner states (scenarios.TURNING_GRID: up to 2 kg at
0.3 m/s, 2.5 kg at 0.2 m/s): EDGE_GRID, objects of 1 to 5 kg at 0.2 to 0.45 m/s, with Tsuji's
partner and one twice as stiff. Each carry runs with the working paper gains, Table IV's, a run's
tuned gains (`--tuned`, default the CPU default's) and `--draws` sets drawn about the tuned ones
(each tunable gain times exp(spread N(0, 1)), clipped to params.BOUNDS), in MuJoCo's C engine,
float64. Per carry: how many gain sets stay up, which of them has the least RMS human force, and
for the tuned set its fall (time), its largest lean |q0| (a fall is |q0| past sim.FALL_PITCH)
and its largest wheel torque (against the wheels' limit, the MJCF's ctrlrange). The closing table
gives, per speed and partner, the lightest object with which no set stays up: the edge of what
this robot carries through a turn, as far as these gain sets show.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

from twmm_jax.turning import TUNED, gain_sets, traces, write_csv

EDGE_MASSES = (1.0, 2.0, 2.5, 3.0, 4.0, 5.0)
EDGE_SPEEDS = (0.2, 0.3, 0.4, 0.45)
EDGE_FACTORS = (1.0, 2.0)
EDGE_GRID = tuple((m, v, f, 1.5) for v in EDGE_SPEEDS for f in EDGE_FACTORS for m in EDGE_MASSES)


def drawn_sets(tuned, n: int, spread: float, seed: int) -> list:
    """n Params about `tuned`: each tunable gain times exp(spread N(0, 1)), within params.BOUNDS."""
    import numpy as np

    from twmm_jax.control import params as P

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        values = {}
        for name in P.TUNABLE:
            lo, hi = P.BOUNDS[name]
            values[name] = float(np.clip(getattr(tuned, name) * np.exp(spread * rng.standard_normal()), lo, hi))
        out.append(tuned._replace(**values))
    return out


def run(variant: str, tuned_path: pathlib.Path, draws: int, spread: float, seed: int):
    """(names of the gain sets, the EDGE_GRID labels, Trace with axes (sets, carries), robot)."""
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S

    robot = rb.load(variant=variant)
    g = float(robot.geometry.gravity)
    named = gain_sets(tuned_path)
    sets = list(named.values()) + drawn_sets(named["tuned"], draws, spread, seed)
    names = list(named) + [f"drawn{i}" for i in range(draws)]
    trace = traces(robot, sets, [S.turning_carry(*c, g) for c in EDGE_GRID])
    return names, [S.turning_label(*c) for c in EDGE_GRID], trace, robot


def table(names, labels, trace) -> list[dict]:
    """A row per carry: sets that stayed up, the best of them by RMS human force, the tuned set's
    largest wheel torque."""
    import numpy as np

    fallen = np.asarray(trace.fallen).any(axis=-1)  # (sets, carries)
    f = np.linalg.norm(np.asarray(trace.f_hum)[..., :2], axis=-1)
    rms = np.sqrt(np.mean(f ** 2, axis=-1))
    wheel = np.abs(np.asarray(trace.ctrl)[..., :2]).max(axis=(-1, -2))
    lean = np.abs(np.asarray(trace.q0)).max(axis=-1)
    t = np.asarray(trace.t)
    tuned = names.index("tuned")
    rows = []
    for j, (label, (mass, speed, factor, turn)) in enumerate(zip(labels, EDGE_GRID)):
        up = ~fallen[:, j]
        best = int(np.argmin(np.where(up, rms[:, j], np.inf))) if up.any() else None
        rows.append({
            "carry": label, "mass": mass, "speed": speed, "factor": factor, "turn": turn,
            "sets": len(names), "up": int(up.sum()),
            **{f"{k}_up": bool(up[names.index(k)]) for k in ("paper", "table_iv", "tuned")},
            "best": None if best is None else names[best],
            "best_force_rms": float("nan") if best is None else float(rms[best, j]),
            "tuned_fell_at": float(t[tuned, j][np.argmax(trace.fallen[tuned, j])]) if fallen[tuned, j] else None,
            "tuned_lean_max": float(lean[tuned, j]),
            "tuned_wheel_torque_max": float(wheel[tuned, j]),
        })
    return rows


def edge(rows) -> list[dict]:
    """Per speed and partner: the heaviest object some set carried, the lightest none did."""
    out = []
    for speed in EDGE_SPEEDS:
        for factor in EDGE_FACTORS:
            mine = [r for r in rows if r["speed"] == speed and r["factor"] == factor]
            carried = [r["mass"] for r in mine if r["up"] > 0]
            dropped = [r["mass"] for r in mine if r["up"] == 0]
            out.append({"speed": speed, "factor": factor, "heaviest_carried": max(carried, default=None),
                        "lightest_dropped": min(dropped, default=None)})
    return out


def format_rows(rows) -> str:
    out = [f"{'carry':<18}{'up':>8}  {'paper':>5} {'tab IV':>6} {'tuned':>5}  {'best':<9}{'RMS N':>7}"
           f"{'tuned: fell at s':>17}{'|q0| rad':>9}{'|tau| N m':>10}"]
    yes = lambda b: "up" if b else "fell"  # noqa: E731
    for r in rows:
        out.append(f"{r['carry']:<18}{r['up']:>4}/{r['sets']:<3}  {yes(r['paper_up']):>5} {yes(r['table_iv_up']):>6} "
                   f"{yes(r['tuned_up']):>5}  {str(r['best'] or '-'):<9}{r['best_force_rms']:7.1f}"
                   f"{'-' if r['tuned_fell_at'] is None else format(r['tuned_fell_at'], '.2f'):>17}"
                   f"{r['tuned_lean_max']:9.2f}{r['tuned_wheel_torque_max']:10.1f}")
    return "\n".join(out)


def format_edge(edges) -> str:
    fmt = lambda v: "-" if v is None else f"{v:g} kg"  # noqa: E731
    out = [f"{'speed m/s':>9} {'partner':>8}  {'heaviest carried':>16} {'lightest no set carried':>24}"]
    for e in edges:
        out.append(f"{e['speed']:9.2f} {'x' + format(e['factor'], 'g'):>8}  {fmt(e['heaviest_carried']):>16} "
                   f"{fmt(e['lightest_dropped']):>24}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.turning_edge", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--variant", choices=("modelled", "ideal"), default="modelled")
    ap.add_argument("--tuned", default=str(TUNED), help="a run's best_params.json (its all_tuned_params)")
    ap.add_argument("--draws", type=int, default=32, help="gain sets drawn about the tuned ones (default 32)")
    ap.add_argument("--spread", type=float, default=1.0,
                    help="each drawn gain is the tuned one times exp(spread N(0, 1)) (default 1.0)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the per-carry table as CSV here")
    args = ap.parse_args(argv)
    import math

    if args.draws < 0:
        print(f"error: --draws must be a non-negative number of gain sets, got {args.draws}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.spread) and args.spread >= 0):
        print(f"error: --spread must be a finite number >= 0, got {args.spread}", file=sys.stderr)
        return 2
    tuned = pathlib.Path(args.tuned)
    if not tuned.is_file():
        print(f"error: --tuned {tuned} is not a file", file=sys.stderr)
        return 2
    from twmm_jax import precision

    precision.set_precision("float64")
    t0 = time.perf_counter()
    names, labels, trace, _ = run(args.variant, tuned, args.draws, args.spread, args.seed)
    rows = table(names, labels, trace)
    print(f"{args.variant}: {len(names)} gain sets x {len(labels)} carries in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    print(format_rows(rows))
    print()
    print(format_edge(edge(rows)))
    if args.out:
        write_csv(rows, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
