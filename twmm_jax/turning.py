"""python -m twmm_jax.turning: carries through a 90-degree turn, where and why gain sets fall.

    python -m twmm_jax.turning                         # the grid below, both robot variants
    python -m twmm_jax.turning --variant ideal --trace 2.0kg-x2.0-0.30   # one carry's failure, row by row
    python -m twmm_jax.turning --variant ideal --turn-limit inf --decimation 1 --trace 1.0kg-x2.0-0.30 \
        --trace-gains table_iv --trace-span 7.17,7.27  # every 1 ms step of a divergence (eq. 34 as printed)
    python -m twmm_jax.turning --variant ideal --set follow_m=1e6   # every gain set with a value changed
    python -m twmm_jax.turning --turn-limit inf,50,20,10 --out docs/turning_limits.csv   # the turn's bound
    python -m twmm_jax.turning --rtob-gravity upright,roll --out docs/turning_rtob.csv  # the RTOB's gravity
    python -m twmm_jax.turning --torque-limit plant,rated --out docs/turning_torques.csv  # rated torques

Each carry: at rest 1 s, speed up over 1 s to `speed` along W X, 1.5 s on, turn to W Y over
`turn` s, 1 s on, stop over 1 s, hold 3 s; the partner's impedance a factor of Tsuji's, the object
`mass` kg. The grid is the partner range the tuner states: 0.5 to 2 kg at 0.3 m/s and 2.5 kg at
0.2 m/s, partners of half, once and twice Tsuji's impedance, a 1.5 s turn (and a 3 s one for 2 kg),
each with the working paper gains, Table IV's and the CPU default's tuned gains
(`docs/tune_cpu_rel24/seed0/best_params.json`, or `--tuned FILE`), in MuJoCo's C engine, float64.
The carries are scenarios.TURNING_GRID (scenarios.turning_carry); tune.evaluate judges every run
on them too (its `turning` group).

Per carry and gain set: the fall (time), the simulation's divergence, the RMS and peak human
force, the largest lateral reach of the arm (x_err along Sigma_R Y), the first moment a wheel
left the floor (no contact at a trace row, mj_forward on its qpos), the time both wheels were off
the floor at once (trace rows of no contact, times their spacing) and the largest roll of the
body. `--trace NAME` prints that carry's rows around its first lift-off or fall: the wheels'
contact depth, rates and torques, the pitch, its rate and its command, the object's speed as the
controller estimates it, k, V, the human force and the body's roll. `--turn-limit` sets the
controller's bound on the turn's acceleration reference (controller.Design.turn_limit; inf: eq. 34
as printed), one grid per value; `--rtob-gravity` the gravity in the RTOB's model of the arm
(controller.Design.rtob_gravity: the body upright, the paper's, or rolled by the IMU's roll);
`--torque-limit` the limits the controller saturates at (controller.Design.torque_limit: the
actuators' rated torques, the default, or the plant's own, none on the ideal robot as the paper
assumes).
"""
from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import sys
import time

TUNED = pathlib.Path(__file__).resolve().parent.parent / "docs" / "tune_cpu_rel24" / "seed0" / "best_params.json"


def gain_sets(tuned_path: pathlib.Path, overrides: dict | None = None) -> dict:
    """The working paper gains, Table IV's and a run's tuned gains, each with `overrides` laid over it."""
    from twmm_jax.control import params as P

    best = json.loads(tuned_path.read_text())["all_tuned_params"]
    tuned = P.PAPER._replace(**{k: v for k, v in best.items() if k in P.Params._fields})
    sets = {"paper": P.PAPER, "table_iv": P.TABLE_IV, "tuned": tuned}
    return {k: v._replace(**(overrides or {})) for k, v in sets.items()}


def parse_overrides(items) -> dict:
    """['follow_m=1e6', ...] -> {'follow_m': 1e6}: a Params field and a finite number each, else a
    one-line ValueError naming it."""
    import math

    from twmm_jax.control import params as P

    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or key not in P.Params._fields:
            raise ValueError(f"--set takes PARAM=VALUE with PARAM one of {', '.join(P.Params._fields)}, got {item!r}")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise ValueError(f"--set {key} takes a finite number, got {value!r}")
        out[key] = number
    return out


def wheel_contacts(robot, qpos):
    """(rows, 2) contact depth of the right and left wheel on the floor, m (nan: not touching)."""
    import mujoco
    import numpy as np

    m = robot.mj_model
    d = mujoco.MjData(m)
    wheels = [m.geom(name).id for name in ("wheel_r", "wheel_l")]
    out = np.full((len(qpos), 2), np.nan)
    for i, q in enumerate(qpos):
        if not np.all(np.isfinite(q)):
            continue
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        for c in d.contact[:d.ncon]:
            for w, g in enumerate(wheels):
                if g in (c.geom1, c.geom2):
                    out[i, w] = np.fmin(out[i, w], c.dist) if np.isfinite(out[i, w]) else c.dist
    return out


def roll_of(qpos):
    import numpy as np

    w, x, y, z = qpos[:, 3], qpos[:, 4], qpos[:, 5], qpos[:, 6]
    return np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))


def parse_span(text: str) -> tuple[float, float]:
    """'7.2,7.3' -> (7.2, 7.3): two numbers FROM < TO, else a one-line ValueError naming the text."""
    try:
        span = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--trace-span takes FROM,TO seconds, got {text!r}") from None
    if len(span) != 2 or not span[0] < span[1]:
        raise ValueError(f"--trace-span takes FROM,TO seconds with FROM < TO, got {text!r}")
    return span


def parse_limits(text: str) -> list:
    """'auto,inf,20' -> ['auto', inf, 20.0]: each 'auto' (controller.Design's default), inf or a
    positive number of rad/s^2, else a one-line ValueError naming the text."""
    def one(x):
        return "auto" if x.strip() == "auto" else float(x)
    try:
        limits = [one(x) for x in text.split(",")]
    except ValueError:
        limits = []
    if not limits or any(v != "auto" and not v > 0 for v in limits):
        raise ValueError(f"--turn-limit takes auto, inf or positive numbers (rad/s^2), comma-separated, got {text!r}")
    return limits


def parse_gravities(text: str) -> list[str]:
    """'upright,roll' -> ['upright', 'roll']: each one of controller.RTOB_GRAVITY, else a one-line
    ValueError naming the text."""
    from twmm_jax.control import controller as ctl

    return _parse_choices(text, "--rtob-gravity", ctl.RTOB_GRAVITY)


def parse_torque_limits(text: str) -> list[str]:
    """'rated,plant' -> ['rated', 'plant']: each one of controller.TORQUE_LIMITS, else a one-line
    ValueError naming the text."""
    from twmm_jax.control import controller as ctl

    return _parse_choices(text, "--torque-limit", ctl.TORQUE_LIMITS)


def _parse_choices(text: str, flag: str, known: tuple[str, ...]) -> list[str]:
    picked = [x.strip() for x in text.split(",")]
    if any(x not in known for x in picked):
        raise ValueError(f"{flag} takes {' or '.join(known)}, comma-separated, got {text!r}")
    return picked


def traces(robot, sets, carries, decimation: int | None = None, controller=None):
    """Every Params of `sets` on every scenario of `carries` in MuJoCo's C engine, one host loop over
    the longest carry (a shorter one holds still past its end): a Trace with axes (sets, carries)."""
    from twmm_jax import c_loop, human, sim
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    decimation = decimation or sim.DECIMATION
    n = max(sim.n_steps_for(robot, human.duration(s), decimation) for s in carries)
    loop = c_loop.make_batch_rollout(robot, n, decimation, controller=controller)
    return c_loop.over_set(loop, P.stack(list(sets)), S.stack(list(carries), [str(i) for i in range(len(carries))]).scenarios)


def run(variant: str, tuned_path: pathlib.Path, overrides: dict | None = None, decimation: int | None = None,
        turn_limit: float | str = "auto", rtob_gravity: str = "upright", torque_limit: str = "rated"):
    """The grid's traces on one robot variant: (robot, carries, gain names, Trace with axes (gains,
    carries), the bound on |phi''_ref| the controller used). turn_limit, rtob_gravity, torque_limit:
    those of controller.Design."""
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import controller as ctl

    robot = rb.load(variant=variant)
    design = ctl.Design(turn_limit=turn_limit, rtob_gravity=rtob_gravity, torque_limit=torque_limit)
    g = float(robot.geometry.gravity)
    carries = {S.turning_label(*c): S.turning_carry(*c, g) for c in S.TURNING_GRID}
    gains = gain_sets(tuned_path, overrides)
    trace = traces(robot, gains.values(), carries.values(), decimation, ctl.make(robot, design))
    return robot, carries, list(gains), trace, ctl.turn_limit_for(ctl.plant_from_robot(robot), design)


def table(robot, variant, carries, gains, trace, dt, turn_limit: float, rtob_gravity: str = "upright",
          torque_limit: str = "rated"):
    import numpy as np

    from twmm_jax import human

    rows = []
    for a, gname in enumerate(gains):
        for b, (cname, sc) in enumerate(carries.items()):
            keep = np.asarray(trace.t[a, b]) <= human.duration(sc) + 1e-9
            tr = {k: np.asarray(v[a, b])[keep] for k, v in trace._asdict().items()}
            fell = tr["fallen"]
            upright = ~fell
            f = np.linalg.norm(tr["f_hum"][:, :2], axis=1)
            contact = wheel_contacts(robot, tr["qpos"])
            lifted = np.isnan(contact).any(axis=1) & upright
            airborne = np.isnan(contact).all(axis=1) & upright
            row_dt = float(tr["t"][1] - tr["t"][0])
            rows.append({
                "variant": variant, "turn_limit": turn_limit, "rtob_gravity": rtob_gravity, "torque_limit": torque_limit,
                "gains": gname, "carry": cname,
                "fell_at": float(tr["t"][np.argmax(fell)]) if fell.any() else None,
                "diverged": bool(tr["diverged"].any()),
                "force_rms": float(np.sqrt(np.mean(f[upright] ** 2))) if upright.any() else float("nan"),
                "force_peak": float(f[upright].max()) if upright.any() else float("nan"),
                "reach_y_max": float(np.abs(tr["x_err"][upright, 1]).max()) if upright.any() else float("nan"),
                "wheel_lift_at": float(tr["t"][np.argmax(lifted)]) if lifted.any() else None,
                "both_off_s": float(airborne.sum() * row_dt),
                "roll_max": float(np.abs(roll_of(tr["qpos"][upright])).max()) if upright.any() else float("nan"),
            })
    return rows


def format_rows(rows) -> str:
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    out = [f"{'variant':<9}{'turn lim':>8}  {'gains':<10}{'carry':<22}{'fell at s':>10}{'diverged':>9}{'RMS N':>8}{'peak N':>8}"
           f"{'reach y m':>10}{'wheel off s':>12}{'both off s':>11}{'roll rad':>9}"]
    for r in rows:
        out.append(f"{r['variant']:<9}{r['turn_limit']:8g}  {r['gains']:<10}{r['carry']:<22}{fmt(r['fell_at']):>10}{str(r['diverged']):>9}"
                   f"{r['force_rms']:8.1f}{r['force_peak']:8.1f}{r['reach_y_max']:10.3f}{fmt(r['wheel_lift_at']):>12}"
                   f"{r['both_off_s']:11.2f}"
                   f"{r['roll_max']:9.4f}")
    return "\n".join(out)


def format_summary(rows) -> str:
    """Per robot variant, turn bound, RTOB gravity, torque limit and gain set: the carries, falls,
    divergences and lift-offs."""
    groups: dict = {}
    for r in rows:
        key = (r["variant"], r["turn_limit"], r["rtob_gravity"], r["torque_limit"], r["gains"])
        g = groups.setdefault(key, [0, 0, 0, 0])
        g[0] += 1
        g[1] += r["fell_at"] is not None
        g[2] += r["diverged"]
        g[3] += r["wheel_lift_at"] is not None
    out = [f"{'variant':<9}{'turn lim':>8}  {'RTOB':<8}{'torques':<8}{'gains':<10}{'carries':>8}{'falls':>6}"
           f"{'diverged':>9}{'a wheel off':>12}"]
    for (variant, limit, gravity, torques, gains), (n, falls, div, lifts) in groups.items():
        out.append(f"{variant:<9}{limit:8g}  {gravity:<8}{torques:<8}{gains:<10}{n:8d}{falls:6d}{div:9d}{lifts:12d}")
    return "\n".join(out)


def print_trace(robot, carries, gains, trace, name: str, gain: str, span: tuple[float, float] | None = None) -> None:
    """One carry's rows around its first wheel lift-off (or fall), or every row from span[0] to span[1]
    seconds: what the controller and the floor did."""
    import numpy as np

    a, b = gains.index(gain), list(carries).index(name)
    tr = {k: np.asarray(v[a, b]) for k, v in trace._asdict().items()}
    contact = wheel_contacts(robot, tr["qpos"])
    lifted = np.isnan(contact).any(axis=1) & ~tr["fallen"]
    event = int(np.argmax(lifted)) if lifted.any() else int(np.argmax(tr["fallen"])) if tr["fallen"].any() else len(tr["t"]) - 1
    dt = float(tr["t"][1] - tr["t"][0])
    rates = np.gradient(tr["qpos"][:, 7:9], dt, axis=0)
    roll = roll_of(tr["qpos"])
    print(f"{name} with the {gain} gains: rows around {'the first wheel lift-off' if lifted.any() else 'the fall'} "
          f"(contact depth mm; nan: the wheel is off the floor)")
    print(f"{'t':>6} {'depth r':>8} {'depth l':>8} {'rate r':>7} {'rate l':>7} {'torque r':>9} {'torque l':>9} "
          f"{'q0':>7} {'q0_dot':>7} {'q0_cmd':>7} {'v_obj':>6} {'k':>5} {'V':>8} {'phi_dot':>8} {'F_x':>7} {'F_y':>7} "
          f"{'reach y':>8} {'roll':>6} fell")
    picked = range(max(0, event - 60), min(len(tr["t"]), event + 60), 5) if span is None else \
        np.flatnonzero((tr["t"] >= span[0] - 1e-9) & (tr["t"] <= span[1] + 1e-9) & ~tr["fallen"])
    for i in picked:
        print(f"{tr['t'][i]:6.3f} {1e3 * contact[i, 0]:8.2f} {1e3 * contact[i, 1]:8.2f} {rates[i, 0]:7.2f} {rates[i, 1]:7.2f} "
              f"{tr['ctrl'][i, 0]:9.1f} {tr['ctrl'][i, 1]:9.1f} {tr['q0'][i]:7.3f} {tr['q0_dot'][i]:7.2f} "
              f"{tr['q0_cmd'][i]:7.3f} {tr['v_obj'][i]:6.3f} {tr['k'][i]:5.2f} {tr['manipulability'][i]:8.2e} "
              f"{tr['phi_dot'][i]:8.2f} {tr['f_hum'][i, 0]:7.1f} {tr['f_hum'][i, 1]:7.1f} {tr['x_err'][i, 1]:8.3f} "
              f"{roll[i]:6.3f} {int(tr['fallen'][i])}")


def write_csv(rows, path) -> None:
    """The table's rows as CSV at `path`, said on stderr."""
    import pandas as pd

    pd.DataFrame(rows).to_csv(path, index=False)
    print(f"wrote {path}", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.turning", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--variant", choices=("modelled", "ideal", "both"), default="both")
    ap.add_argument("--tuned", default=str(TUNED), help="a run's best_params.json (its all_tuned_params)")
    ap.add_argument("--trace", default=None, help="print this carry's rows around its first lift-off or fall")
    ap.add_argument("--trace-gains", default="paper", choices=("paper", "table_iv", "tuned"))
    ap.add_argument("--trace-span", default=None, metavar="FROM,TO",
                    help="print the traced carry's every row from FROM to TO s instead (with --decimation 1: every step)")
    ap.add_argument("--set", action="append", default=[], metavar="PARAM=VALUE",
                    help="lay this value over every gain set (repeatable), e.g. --set follow_m=1e6")
    ap.add_argument("--decimation", type=int, default=None,
                    help="simulation steps between trace rows (1 ms each; default sim.DECIMATION, 10)")
    ap.add_argument("--turn-limit", default="auto", metavar="L[,L...]",
                    help="the controller's bound on |phi''_ref|: auto (the default: controller.Design's), inf "
                         "(eq. 34 as printed) or rad/s^2; several: one grid each")
    ap.add_argument("--rtob-gravity", default="upright", metavar="G[,G...]",
                    help="the gravity in the RTOB's model: upright (the default, the paper's) or roll (the IMU's); "
                         "several: one grid each")
    ap.add_argument("--torque-limit", default="rated", metavar="T[,T...]",
                    help="the limits the controller saturates at: rated (the default: the actuators' rated "
                         "torques) or plant (the plant's own: none on the ideal robot); several: one grid each")
    ap.add_argument("--out", default=None, help="write the table as CSV here")
    args = ap.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
        span = None if args.trace_span is None else parse_span(args.trace_span)
        limits = parse_limits(args.turn_limit)
        gravities = parse_gravities(args.rtob_gravity)
        torque_limits = parse_torque_limits(args.torque_limit)
        if args.decimation is not None and args.decimation < 1:
            raise ValueError(f"--decimation must be a positive number of steps, got {args.decimation}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from twmm_jax import scenarios as S

    names = [S.turning_label(*c) for c in S.TURNING_GRID]
    if args.trace is not None and args.trace not in names:
        print(f"error: unknown carry {args.trace!r}; known: {', '.join(names)}", file=sys.stderr)
        return 2
    tuned = pathlib.Path(args.tuned)
    if not tuned.is_file():
        print(f"error: --tuned {tuned} is not a file", file=sys.stderr)
        return 2
    from twmm_jax import precision

    precision.set_precision("float64")
    rows = []
    for limit, gravity, torques in itertools.product(limits, gravities, torque_limits):
        for variant in (("modelled", "ideal") if args.variant == "both" else (args.variant,)):
            t0 = time.perf_counter()
            robot, carries, gains, trace, bound = run(variant, tuned, overrides, args.decimation, limit, gravity, torques)
            rows += table(robot, variant, carries, gains, trace, robot.dt, bound, gravity, torques)
            print(f"{variant}: {len(gains)} gain sets x {len(carries)} carries in {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr)
            if args.trace:
                print_trace(robot, carries, gains, trace, args.trace, args.trace_gains, span)
    print(format_rows(rows))
    print()
    print(format_summary(rows))
    if args.out:
        write_csv(rows, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
