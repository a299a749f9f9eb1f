"""python -m twmm_jax.reconfiguration: does the yaw following hold the platform short of its turn?

After the stop the switching function (35) goes to k = -1 and eq. (34) turns the platform across
the object (V falls). The yaw following (base.yaw_following, not in the paper) turns it toward the
human's lateral pull, and the human, holding the object still, pulls against that turn: where
follow_yaw is large against the configuration control's pull at rest, |k| K_p^phi, the two meet in
a balance with V still high. Per gain set, this prints that ratio (follow_yaw / (|k| K_p^phi), k at
rest: tanh(alpha v_a / 2)) and, on the paper's whole scenario (its 45 s hold after the stop), the
RMS human force and V at the end over V while moving (tune.seeds' reconfiguration check: at most
0.5) with the yaw following as it is ('always') and weighted by (1 + k) / 2 ('moving',
controller.Design.yaw_following). MuJoCo's C engine, float64. Gains: the working paper gains and
each run directory's or best_params.json's tuned gains given.

    python -m twmm_jax.reconfiguration docs/tune_cpu_sep/seed0 docs/tune_cpu_chold10/seed1
"""
from __future__ import annotations

import argparse
import sys

from twmm_jax.after_stop import gain_sets

DESIGNS = ("always", "moving")  # controller.Design.yaw_following, the columns' order


def k_at_rest(p) -> float:
    """The switching function (35) at v = 0: -1 for a sharp switch, nearer 0 for a soft one."""
    from twmm_jax.control import base

    return float(base.switching(p, 0.0))


def rest_ratio(p) -> float:
    """follow_yaw / (|k| config_kp), k the switching function (35) at rest (k_at_rest)."""
    pull = abs(k_at_rest(p)) * p.config_kp
    return p.follow_yaw / pull if pull > 0 else float("inf")


def scenario_metrics(robot, sets: dict, following: str, scenario: str = "paper"):
    """{name: (RMS human force N, V end / V moving, fell)} on a named scenario (scenarios.named:
    the paper's whole one by default)."""
    import jax
    import numpy as np

    from twmm_jax import c_loop, cost, sim
    from twmm_jax import scenarios as S
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    scen = S.stack([S.named(scenario, float(robot.geometry.gravity))], [scenario])
    controller = ctl.make(robot, ctl.Design(yaw_following=following))
    run = c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, max(scen.durations)), controller=controller)
    trace = c_loop.over_set(run, P.stack([P.as_arrays(p) for p in sets.values()]), scen.scenarios)
    one = jax.tree.map(lambda x: x[:, 0], trace)  # (gain sets, rows)
    m = jax.vmap(lambda tr: cost.metrics(tr, robot.dt * sim.DECIMATION))(one)
    return {name: (float(m.force_rms[i]), float(m.v_ratio[i]), bool(np.asarray(m.fell[i]) > 0))
            for i, name in enumerate(sets)}


def table(robot, sets: dict):
    """A DataFrame: per gain set its follow_yaw, config_kp, k at rest, the ratio, and per design
    the paper scenario's RMS force, V end / V moving and fall."""
    import pandas as pd

    rows = {name: {"gains": name, "follow_yaw": p.follow_yaw, "config_kp": p.config_kp,
                   "k_rest": k_at_rest(p), "ratio": rest_ratio(p)} for name, p in sets.items()}
    for following in DESIGNS:
        for name, (f, v, fell) in scenario_metrics(robot, sets, following).items():
            rows[name].update({f"force_{following}": f, f"v_ratio_{following}": v, f"fell_{following}": fell})
    return pd.DataFrame(list(rows.values()))


def format_table(df) -> str:
    width = max(8, *(len(g) for g in df["gains"]))
    head = ("gains".ljust(width) + "  follow_yaw  config_kp  k rest  ratio x1e3"
            + "".join(f"  {'RMS N ' + d:>14s}  {'V end/mv ' + d:>15s}" for d in DESIGNS))
    lines = [head]
    for _, r in df.iterrows():
        cells = "".join(f"  {r[f'force_{d}']:14.2f}  {r[f'v_ratio_{d}']:15.3f}" + ("*" if r[f"fell_{d}"] else "")
                        for d in DESIGNS)
        lines.append(f"{r['gains']:{width}s}  {r['follow_yaw']:10.2f}  {r['config_kp']:9.0f}  {r['k_rest']:6.2f}"
                     f"  {1e3 * r['ratio']:10.2f}" + cells)
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.reconfiguration", description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", help="run directories or best_params.json files (their tuned gains as rows)")
    ap.add_argument("--out", default=None, help="also write the table as CSV here")
    args = ap.parse_args(argv)

    from twmm_jax import precision

    precision.set_precision("float64")
    precision.enable_compilation_cache()
    from twmm_jax import robot as rb

    try:
        sets = gain_sets(args.runs)
    except ValueError as e:
        ap.error(str(e))
    df = table(rb.load(), sets)
    print(format_table(df))
    print("ratio: follow_yaw / (|k at rest| config_kp); the paper's whole scenario, C engine, float64; "
          "V end/mv at most 0.5: reconfigured (tune.seeds' check); *: fell")
    if args.out:
        df.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
