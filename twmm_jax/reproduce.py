"""python -m twmm_jax.reproduce --out DIR: the paper's simulation (Section IV) with its gains.

Writes the five figures (Figs. 10-14) as PNG, the time series as Parquet, the metrics as JSON,
and prints a short table.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time


def _parse(argv):
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.reproduce", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/reproduce", help="output directory (default: out/reproduce)")
    ap.add_argument("--scenario", default="paper", help="scenario name (default: paper)")
    ap.add_argument("--gains", default="paper", choices=("paper", "table-iv"),
                    help="'paper': Table IV with K_p^phi = 3e3, the smallest change that works here; "
                         "'table-iv': Table IV exactly")
    ap.add_argument("--decimation", type=int, default=10, help="keep one sample every N steps (default 10)")
    ap.add_argument("--horizon", type=float, default=None, help="simulate only the first SECONDS (default: all)")
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    return ap.parse_args(argv)


def main(argv=None) -> int:
    """Run the paper's scenario and write its figures, time series and metrics."""
    args = _parse(argv)
    from twmm_jax import human

    try:
        sc = human.scenario(args.scenario)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"error: cannot write to {out}: {e.strerror}", file=sys.stderr)
        return 2

    from twmm_jax import precision

    precision.set_precision(args.precision)
    precision.enable_compilation_cache()
    import jax
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from twmm_jax import cost, plots, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    robot = rb.load()
    gains = P.PAPER if args.gains == "paper" else P.TABLE_IV
    n = sim.n_steps_for(robot, sc)
    if args.horizon is not None:
        if args.horizon <= 0:
            print(f"error: --horizon must be > 0, got {args.horizon:g}", file=sys.stderr)
            return 2
        n = min(n, int(round(args.horizon / robot.dt)))
    if args.decimation <= 0 or n < args.decimation:
        print(f"error: --decimation must be in 1..{n}, got {args.decimation}", file=sys.stderr)
        return 2
    n -= n % args.decimation
    print(f"scenario {args.scenario}: {n} steps of {robot.dt * 1e3:g} ms on {jax.devices()[0].platform}; gains: {args.gains}")
    rollout = jax.jit(sim.make_rollout(robot, n, args.decimation))
    t0 = time.perf_counter()
    trace = jax.block_until_ready(rollout(P.as_arrays(gains), sc))
    elapsed = time.perf_counter() - t0
    m = cost.metrics(trace, robot.dt * args.decimation)
    metrics = {k: float(v) for k, v in m._asdict().items()}
    metrics["loss"] = float(cost.loss(trace))

    tr = jax.tree.map(np.asarray, trace)
    cols = {"t": tr.t, "q0": tr.q0, "q0_dot": tr.q0_dot, "q0_cmd": tr.q0_cmd, "phi": tr.phi, "k": tr.k,
            "V": tr.manipulability, "v_obj": tr.v_obj, "fallen": tr.fallen}
    for name, arr, axes in (("f_hum", tr.f_hum, "xyz"), ("f_hat", tr.f_hat, "xyz"), ("obj", tr.obj_pos, "xyz"),
                            ("obj_vel", tr.obj_vel, "xyz"), ("obj_des", tr.obj_des, "xy"), ("base", tr.base_pos, "xyz"),
                            ("x_err", tr.x_err, "xyz")):
        for i, a in enumerate(axes):
            cols[f"{name}_{a}"] = arr[:, i]
    for i, a in enumerate(("wheel_r", "wheel_l", "q1", "q2", "q3", "q4")):
        cols[f"tau_{a}"] = tr.ctrl[:, i]
    pq.write_table(pa.table(cols), out / "timeseries.parquet")
    (out / "metrics.json").write_text(json.dumps({"scenario": args.scenario, "gains": args.gains,
                                                  "params": {k: float(v) for k, v in gains._asdict().items()},
                                                  "metrics": metrics}, indent=2))
    figs = plots.paper_figures(trace, out, label=f"{args.gains} gains")
    print(f"simulated {n * robot.dt:.1f} s in {elapsed:.1f} s (compilation included)")
    print(f"{'metric':<16}{'value':>12}")
    for k in ("force_rms", "force_peak", "pitch_max", "fell", "v_moving", "v_end", "phi_change", "tracking_rms", "loss"):
        print(f"{k:<16}{metrics[k]:>12.4f}")
    print(f"wrote {out / 'timeseries.parquet'}, {out / 'metrics.json'} and {len(figs)} figures in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
