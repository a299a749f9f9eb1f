"""python -m twmm_jax.reproduce --out DIR: the paper's simulation (Section IV) with its gains.

Writes the five figures (Figs. 10-14) as PNG, an animation of the run (GIF: side and top views),
the run in MuJoCo's own renderer (render.gif, where an OpenGL backend works: MUJOCO_GL=egl or
osmesa), a frame strip (PNG), the time series as Parquet, the metrics as JSON, and prints a short
table.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

STRIP_TIMES = (0.5, 3.0, 6.0, 12.0, 24.0, 40.0)  # s: the frame strip's moments (those past the end are dropped)


def _parse(argv):
    ap = argparse.ArgumentParser(prog="python -m twmm_jax.reproduce", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/reproduce", help="output directory (default: out/reproduce)")
    ap.add_argument("--scenario", default="paper", help="scenario name (default: paper)")
    ap.add_argument("--gains", default="paper", choices=("paper", "table-iv"),
                    help="'paper': the working gains (Table IV with K_p^phi lowered, control/params.py); "
                         "'table-iv': Table IV exactly")
    ap.add_argument("--manipulability", default="det", choices=("det", "sqrt"), help="the reading of V in eq. (33)")
    ap.add_argument("--variant", default="modelled", choices=("modelled", "ideal"),
                    help="the robot: 'modelled' (torque limits, mu = 1) or 'ideal' (no limits, no slip)")
    ap.add_argument("--engine", default="auto", choices=("auto", "mjx", "c"),
                    help="physics engine (default: mjx on a GPU, MuJoCo's C engine on a CPU)")
    ap.add_argument("--decimation", type=int, default=10, help="keep one sample every N steps (default 10)")
    ap.add_argument("--horizon", type=float, default=None,
                    help="simulate only the first SECONDS (default, or past the scenario's end: the whole scenario)")
    ap.add_argument("--precision", default="float64", choices=("float32", "float64"))
    ap.add_argument("--no-animation", action="store_true", help="skip the GIFs (they take about a minute)")
    return ap.parse_args(argv)


MIN_ROWS = 10  # trace rows a run must keep for its figures and metrics
RENDER_SIZE = (320, 240)  # px, width x height of MuJoCo's render
RENDER_EVERY = 0.1  # s of simulated time between its frames (at least; RENDER_MAX_FRAMES caps a long run)
RENDER_MAX_FRAMES = 250


def main(argv=None) -> int:
    """Run the paper's scenario and write its figures, animation, time series and metrics."""
    args = _parse(argv)
    from twmm_jax import human

    try:
        sc = human.scenario(args.scenario)
        if args.decimation <= 0:
            raise ValueError(f"--decimation must be positive, got {args.decimation}")
        if args.horizon is not None and not args.horizon > 0:
            raise ValueError(f"--horizon must be > 0, got {args.horizon:g}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from twmm_jax import precision

    precision.set_precision(args.precision)
    precision.enable_compilation_cache()
    import jax
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from twmm_jax import cost, plots, sim
    from twmm_jax import engine as E
    from twmm_jax import robot as rb
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    robot = rb.load(variant=args.variant)
    engine = E.default_name() if args.engine == "auto" else args.engine
    gains = P.PAPER if args.gains == "paper" else P.TABLE_IV
    seconds = human.duration(sc) if args.horizon is None else min(args.horizon, human.duration(sc))
    rows = int(round(seconds / robot.dt)) // args.decimation
    if rows < MIN_ROWS:  # the figures, the frame strip and the metrics need a trace, not a sample
        print(f"error: {seconds:g} s at --decimation {args.decimation} gives {rows} trace row(s) of {robot.dt * args.decimation:g} s; "
              f"at least {MIN_ROWS} are needed: lengthen --horizon or lower --decimation", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)  # made once every input is known to be good: a refused run writes nothing
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"error: cannot write to {out}: {e.strerror}", file=sys.stderr)
        return 2
    n = sim.n_steps_for(robot, seconds, args.decimation)
    print(f"scenario {args.scenario}: {n} steps of {robot.dt * 1e3:g} ms on the {engine} engine ({jax.default_backend()}, "
          f"{args.precision}); gains: {args.gains}; V = {args.manipulability}; robot: {args.variant}")
    controller = ctl.make(robot, ctl.Design(manipulability=args.manipulability))
    rollout = jax.jit(sim.make_rollout(robot, n, args.decimation, engine=engine, controller=controller))
    t0 = time.perf_counter()
    trace = jax.block_until_ready(rollout(P.as_arrays(gains), sc))
    elapsed = time.perf_counter() - t0
    m = cost.metrics(trace, robot.dt * args.decimation)
    metrics = {k: float(v) for k, v in m._asdict().items()}
    metrics["loss"] = float(cost.loss(trace))
    metrics["stop_time"] = float(cost.stop_time(trace))

    tr = jax.tree.map(np.asarray, trace)
    cols = {"t": tr.t, "q0": tr.q0, "q0_dot": tr.q0_dot, "q0_cmd": tr.q0_cmd, "phi": tr.phi, "phi_dot": tr.phi_dot,
            "k": tr.k, "V": tr.manipulability, "v_obj": tr.v_obj, "yaw_torque": tr.yaw_torque, "fallen": tr.fallen}
    for name, arr, axes in (("f_hum", tr.f_hum, "xyz"), ("f_hat", tr.f_hat, "xyz"), ("obj", tr.obj_pos, "xyz"),
                            ("obj_vel", tr.obj_vel, "xyz"), ("obj_des", tr.obj_des, "xy"), ("base", tr.base_pos, "xyz"),
                            ("x_err", tr.x_err, "xyz")):
        for i, a in enumerate(axes):
            cols[f"{name}_{a}"] = arr[:, i]
    for i, a in enumerate(("wheel_r", "wheel_l", "q1", "q2", "q3", "q4")):
        cols[f"tau_{a}"] = tr.ctrl[:, i]
    pq.write_table(pa.table(cols), out / "timeseries.parquet")
    (out / "metrics.json").write_text(json.dumps({
        "scenario": args.scenario, "gains": args.gains, "manipulability": args.manipulability, "variant": args.variant,
        "engine": engine, "precision": args.precision, "params": {k: float(v) for k, v in gains._asdict().items()},
        "metrics": metrics}, indent=2))
    figs = plots.paper_figures(trace, out, label=f"{args.gains} gains")
    print(f"simulated {n * robot.dt:.1f} s in {elapsed:.1f} s (compilation included)")
    print(f"{'metric':<16}{'value':>12}")
    for k in ("force_rms", "force_peak", "balance_rms", "fall_margin", "lean_max", "fell", "v_moving", "v_end", "v_ratio",
              "phi_change", "stop_time", "settle_time", "tracking_rms", "loss"):
        print(f"{k:<16}{metrics[k]:>12.4f}")
    written = [out / "timeseries.parquet", out / "metrics.json"]
    strip = [x for x in STRIP_TIMES if x <= float(tr.t[-1])]
    written.append(plots.frame_strip(tr, robot, out / "frames.png", strip))
    if not args.no_animation:
        written.append(plots.animate(tr, robot, out / "animation.gif", title=f"{args.scenario}, {args.gains} gains"))
        written.append(_render_note(robot, tr, out))
    print(f"wrote {', '.join(p.name for p in written if p is not None)} and {len(figs)} figures in {out}")
    return 0


def _render_note(robot, tr, out: pathlib.Path):
    """MuJoCo's own renderer as DIR/render.gif (a camera following the robot) where an OpenGL
    backend works (MUJOCO_GL=egl or osmesa); else a one-line note and None."""
    try:
        import mujoco

        renderer = mujoco.Renderer(robot.mj_model, RENDER_SIZE[1], RENDER_SIZE[0])
    except Exception as e:  # no OpenGL context on this machine (MUJOCO_GL=egl or osmesa needs a driver)
        print(f"no MuJoCo render: its renderer has no OpenGL backend here ({type(e).__name__}: set MUJOCO_GL=egl or "
              f"osmesa with its library installed); the schematic GIF shows the same run")
        return None
    import numpy as np
    from PIL import Image

    m = robot.mj_model
    d = mujoco.MjData(m)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = m.body("link0").id  # the body between the wheels
    cam.distance, cam.elevation, cam.azimuth = 2.2, -15.0, 135.0
    rows = np.asarray(tr.qpos)
    dt = float(tr.t[1] - tr.t[0])
    step = max(1, int(round(RENDER_EVERY / dt)), -(-len(rows) // RENDER_MAX_FRAMES))
    frames = []
    with renderer:
        for q in rows[::step]:
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=cam)
            frames.append(Image.fromarray(renderer.render()))
    path = out / "render.gif"
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000 * step * dt)), loop=0)
    return path


if __name__ == "__main__":
    sys.exit(main())
