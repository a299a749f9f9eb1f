"""python -m twmm_jax.human_grip: the human's grip on the object, read two ways, on one scenario.

The paper's human "keeps the posture of the handling object" (Section III-B-3) and gives no model
of it. This project's human holds the object's direction in the horizontal plane with a rotational
impedance (human.yaw_torque). Read alone, that vertical torque has a component along link 5 when
link 5 is tilted, and the only thing that resists it there is joint 6's bearing friction: the
object spins in the human's hand. Read as a grip on the object's posture, a second impedance
also holds its roll about link 5 (human.roll_torque). One row per (grip, gains) on the paper's whole
scenario in MuJoCo's C engine, float64: the object's spin (joint 6's turns and its largest rate
over the scenario), the human's RMS and peak force, the balance deviation, a fall, V at the end
over V while moving. Gains: Table IV's, the working paper gains and each best_params.json given.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.human_grip", description=__doc__.splitlines()[0])
    ap.add_argument("best", nargs="*", help="best_params.json files of tuning runs (their tuned gains as rows)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--out", default=None, help="also write the rows as CSV here")
    args = ap.parse_args(argv)

    from twmm_jax import precision

    precision.set_precision("float64")
    precision.enable_compilation_cache()
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pandas as pd

    from twmm_jax import cost, human, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    gains = {"Table IV": P.TABLE_IV, "working": P.PAPER}
    for f in args.best:
        try:
            tuned = json.loads(pathlib.Path(f).read_text())["all_tuned_params"]
        except (OSError, ValueError, KeyError) as e:
            ap.error(f"cannot read tuned gains from {f}: {e!r}")
        gains[pathlib.Path(f).parent.name or f] = P.PAPER._replace(**tuned)
    sc = human.scenario(args.scenario)
    robot = rb.load()
    n = sim.n_steps_for(robot, human.duration(sc))
    q6 = robot.idx.arm_qpos[5]
    rows = []
    for hold_roll in (False, True):
        rollout = sim.make_rollout(robot, n, engine="c", hold_roll=hold_roll)

        def run(p):
            tr = rollout(p, sc)
            step = tr.t[1:] - tr.t[:-1]  # 0 once fallen (the state is frozen)
            rate = (tr.qpos[1:, q6] - tr.qpos[:-1, q6]) / jnp.where(step > 0, step, 1.0)
            turns = (tr.qpos[-1, q6] - tr.qpos[0, q6]) / (2 * np.pi)
            return cost.metrics(tr, robot.dt * sim.DECIMATION), turns, jnp.max(jnp.abs(rate))

        m, turns, rate = jax.tree.map(np.asarray, jax.jit(jax.vmap(run))(P.stack(list(gains.values()))))
        for i, g in enumerate(gains):
            rows.append({"grip": "direction and roll" if hold_roll else "direction only", "gains": g,
                         "q6_turns": float(turns[i]), "q6_rate_max": float(rate[i]),
                         "force_rms_N": float(m.force_rms[i]), "force_peak_N": float(m.force_peak[i]),
                         "balance_rms_rad": float(m.balance_rms[i]), "fell": bool(m.fell[i] > 0.5),
                         "v_end_over_moving": float(m.v_ratio[i])})
        print(f"done: {rows[-1]['grip']}", file=sys.stderr)
    df = pd.DataFrame(rows)
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        df.to_csv(args.out, index=False)
    print(markdown(df))
    return 0


def markdown(df) -> str:
    """The table docs/fidelity.md shows."""
    lines = ["| grip | gains | joint 6 turns | max joint 6 rate rad/s | RMS / peak F_hum N | balance rad | fell "
             "| V end / V moving |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in df.itertuples():
        lines.append(f"| {r.grip} | {r.gains} | {r.q6_turns:+.1f} | {r.q6_rate_max:.1f} | {r.force_rms_N:.2f} / "
                     f"{r.force_peak_N:.1f} | {r.balance_rms_rad:.4f} | {'yes' if r.fell else 'no'} "
                     f"| {r.v_end_over_moving:.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
