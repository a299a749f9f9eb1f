"""python -m twmm_jax.paper_table: what the paper's system does as printed, reading by reading.

One row per {V reading: sqrt, det} x {robot: modelled limits, ideal (no torque limit, no slip)} x
{gains: Table IV, the working gains}, the controller as printed (eq. 34 unbounded, no torque limit
but the plant's: controller.Design's turn_limit = inf, torque_limit = "plant"), on the paper's
scenario, MuJoCo's C engine in float64 (which agrees with MJX to ~1e-15 there): whether and when
it fell, the RMS and peak human force, the time from the stop until the heading settled, V at the
end over V while moving, and what happened after the stop: how often k changed sign (the
reconfiguration dragging the object past v_a) and the largest wheel torque. Prints a Markdown table (docs/fidelity.md's) and writes it as CSV.
"""
from __future__ import annotations

import argparse
import itertools
import pathlib
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.paper_table", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="also write the rows as CSV here")
    ap.add_argument("--scenario", default="paper")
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
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    sc = human.scenario(args.scenario)
    gains = {"Table IV": P.TABLE_IV, "working": P.PAPER}
    rows = []
    for variant, reading in itertools.product(rb.VARIANTS, ("sqrt", "det")):
        robot = rb.load(variant=variant)
        n = sim.n_steps_for(robot, human.duration(sc))
        as_printed = ctl.Design(manipulability=reading, turn_limit=float("inf"), torque_limit="plant")
        roll = sim.make_rollout(robot, n, engine="c", controller=ctl.make(robot, as_printed))

        def run(p):
            tr = roll(p, sc)
            m = cost.metrics(tr, robot.dt * sim.DECIMATION)
            t_stop = cost.stop_time(tr)
            after = tr.t > t_stop
            flips = jnp.sum(after[1:] & (jnp.sign(tr.k[1:]) != jnp.sign(tr.k[:-1])))
            t_fall = jnp.where(tr.fallen[-1], tr.t[jnp.argmax(tr.fallen)], jnp.nan)
            first_flip = jnp.where(flips > 0, tr.t[1:][jnp.argmax(after[1:] & (jnp.sign(tr.k[1:]) != jnp.sign(tr.k[:-1])))],
                                   jnp.nan)
            return m, flips, t_fall, first_flip, jnp.max(jnp.abs(tr.ctrl[:, :2])), t_stop

        m, flips, t_fall, first_flip, tau, t_stop = jax.tree.map(
            np.asarray, jax.jit(jax.vmap(run))(P.stack(list(gains.values()))))
        for i, g in enumerate(gains):
            rows.append({"V": reading, "robot": variant, "gains": g, "fell": bool(m.fell[i] > 0.5),
                         "t_fall_s": float(t_fall[i]), "force_rms_N": float(m.force_rms[i]),
                         "force_peak_N": float(m.force_peak[i]), "settle_s": float(m.settle_time[i]),
                         "v_end_over_moving": float(m.v_ratio[i]), "k_flips_after_stop": int(flips[i]),
                         "first_flip_s": float(first_flip[i]), "max_wheel_torque_Nm": float(tau[i]),
                         "balance_rms_rad": float(m.balance_rms[i]), "stop_s": float(t_stop[i])})
        print(f"done: {variant}, V = {reading}", file=sys.stderr)
    df = pd.DataFrame(rows)
    print(linearised(robot, P.TABLE_IV))
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        df.to_csv(args.out, index=False)
    print(markdown(df))
    return 0


def linearised(robot, params) -> str:
    """Table IV's configuration pair (eq. 34) linearised at the rest pose, for each reading of V.

    The human holds the object's direction, so turning the platform by d(phi) turns joint 5 by
    d(phi) (q1 held): phi'' = k K_p^phi V'(q5) - K_v^phi phi' has the stiffness K_p^phi |V''(q5)|.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import kinematics as K
    from twmm_jax import sim

    q = jnp.asarray(sim.rest_qpos(robot))[np.array(robot.idx.arm_qpos)]
    chain = jnp.concatenate([jnp.zeros(1), q])  # q0 does not enter the horizontal arm's L1, L2 much
    from twmm_jax import robot as rb

    q0 = rb.pitch_yaw(jnp.asarray(sim.rest_qpos(robot))[3:7])[0]
    chain = chain.at[0].set(q0)
    l1, l2 = K.horizontal_arm(robot.geometry, chain)
    lines = ["", f"Table IV's configuration pair linearised at rest (L1 = {float(l1):.3f} m, L2 = {float(l2):.3f} m, "
             f"q1 = {float(q[0]):.2f}, q5 = {float(q[4]):.2f}):",
             "| V | units of V | units of K_p^phi | V at rest | V''(q5) | stiffness K_p V'' 1/s^2 | omega_n rad/s | zeta |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for reading, unit, kunit in (("det", "m^4", "1/(s^2 m^4)"), ("sqrt", "m^2", "1/(s^2 m^2)")):
        v = lambda q5: K.manipulability(robot.geometry, l1, l2, q[0], q5, reading)  # noqa: E731
        curv = float(jax.grad(jax.grad(v))(q[4]))
        stiff = float(params.config_kp) * abs(curv)
        wn = np.sqrt(stiff)
        lines.append(f"| {reading} | {unit} | {kunit} | {float(v(q[4])):.3g} | {curv:.3g} | {stiff:.3g} | {wn:.1f} "
                     f"| {float(params.config_kv) / (2 * wn):.2f} |")
    return "\n".join(lines)


def markdown(df) -> str:
    """The table docs/fidelity.md shows."""
    def s(v, fmt):
        return "-" if v != v else format(v, fmt)  # NaN -> '-'

    lines = ["| V | robot | gains | fell (at s) | RMS / peak F_hum N | settled s after stop | V end / V moving "
             "| k flips after stop (first at s) | max wheel torque N m |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in df.itertuples():
        fell = f"yes ({r.t_fall_s:.2f})" if r.fell else "no"
        settle = "not settled" if r.settle_s == float("inf") else f"{r.settle_s:.1f}"
        flips = f"{r.k_flips_after_stop} ({s(r.first_flip_s, '.2f')})" if r.k_flips_after_stop else "0"
        lines.append(f"| {r.V} | {r.robot} | {r.gains} | {fell} | {r.force_rms_N:.1f} / {r.force_peak_N:.1f} | {settle} "
                     f"| {r.v_end_over_moving:.3f} | {flips} | {r.max_wheel_torque_Nm:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
