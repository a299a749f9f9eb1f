"""python -m benchmarks.throughput: closed-loop rollout throughput and gradient cost, one table.

Each row names the device, batch, horizon, precision, mode and the command. Modes:
- forward: the closed loop (controller and human in the loop) in MJX, metrics only, vmapped over a batch;
- c-closed-loop: the same closed loop around MuJoCo's C engine (engine="c": the controller vmapped
  in JAX, one callback per time step stepping the whole batch; `--c-threads` the stepper's threads);
- c-host-loop: the same closed loop driven from the host (twmm_jax.c_loop, what the CPU tuners and
  tune.evaluate run: one jitted, vmapped call a step between the C stepper's calls);
- c-stepper: that callback alone (the physics and its per-item packing, no controller);
- controller: the controller's step alone (controller.step jitted and vmapped over the batch, in a
  scan of one call a step, the sensed pose moving a little each step so that nothing is hoisted);
- grad-reverse / grad-forward: the gradient of the loss over the tunable gains, vmapped over the batch;
- mjx-open-loop: mjx.step alone replaying a recorded control sequence (physics only);
- c-rollout: mujoco.rollout on all CPU threads replaying the same sequence (native MuJoCo);
- sweep / tune: end to end at their defaults (rows/s of `sweeps run`, iterations/s of the tuner).
steps_per_s counts robot-steps (batch x horizon / run time, compilation excluded).
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.throughput")
    ap.add_argument("--batches", default="1,256,1024,4096", help="comma-separated batch sizes (MJX closed loop)")
    ap.add_argument("--c-batches", default="", help="batch sizes for the C-engine closed loop ('' for none)")
    ap.add_argument("--c-loop-batches", default="", help="batch sizes for the C-engine closed loop driven from the host (c_loop)")
    ap.add_argument("--stepper-batches", default="", help="batch sizes for the C engine's stepper alone (physics, no controller)")
    ap.add_argument("--controller-batches", default="", help="batch sizes for the controller's step alone")
    ap.add_argument("--c-threads", default="", help="comma-separated thread counts of the C engine's stepper (default: every CPU)")
    ap.add_argument("--c-loop-groups", default="", help="comma-separated part counts of the host loop's batch (default: c_loop's)")
    ap.add_argument("--grad-batches", default="256", help="batch sizes for the gradient rows ('' for none)")
    ap.add_argument("--grad-modes", default="reverse", help="comma-separated gradient modes: reverse, forward")
    ap.add_argument("--horizon", type=float, default=None, help="seconds simulated (default: the whole scenario)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--open-loop-batches", default="", help="batch sizes for the physics-only MJX rows")
    ap.add_argument("--native-batches", default=None, help="batch sizes for mujoco.rollout (default: --open-loop-batches)")
    ap.add_argument("--end-to-end", action="store_true", help="also time `sweeps run` and the tuner at their defaults")
    ap.add_argument("--sweep-rows", type=int, default=16384)
    ap.add_argument("--out", default=None, help="write the table as JSON here (and as Parquet beside it)")
    args = ap.parse_args(argv)
    command = "python -m benchmarks.throughput " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_precision(args.precision)
    import jax
    import jax.numpy as jnp

    from twmm_jax import batch as B
    from twmm_jax import grad as G
    from twmm_jax import human, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    from twmm_jax import devices as D

    robot = rb.load()
    sc = human.scenario(args.scenario)
    n = sim.n_steps_for(robot, min(human.duration(sc), args.horizon or human.duration(sc)))
    device = jax.devices()[0]
    device_name = D.describe([device])

    def peak_memory():
        stats = device.memory_stats() or {}
        return stats.get("peak_bytes_in_use")

    rows = []

    def timed(fn, *a):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        return first, time.perf_counter() - t0

    from twmm_jax import engine as E

    threads = [int(x) for x in args.c_threads.split(",") if x] or [E.default_threads()]
    groups = [int(x) for x in args.c_loop_groups.split(",") if x] or [None]
    c_threads = threads if args.c_batches else []
    engines = [("mjx", "forward", args.batches, device_name)] + [
        (E.make(robot, "c", threads=k), "c-closed-loop", args.c_batches, _cpu(k)) for k in c_threads]
    for engine, mode, batches, where in engines:
        batch_sizes = [int(x) for x in batches.split(",") if x]
        if not batch_sizes:
            continue
        fwd = jax.jit(jax.vmap(B.make_evaluate(robot, n, engine=engine), in_axes=(0, None)))
        for b in batch_sizes:
            first, run = timed(fwd, varied_params(b), sc)
            rows.append(dict(device=where, batch=b, horizon_steps=n, precision=args.precision, mode=mode,
                             compile_s=round(first - run, 2), run_s=round(run, 3), steps_per_s=b * n / run,
                             peak_bytes=peak_memory() if engine == "mjx" else None, command=command))
            print(json.dumps(rows[-1]), flush=True)

    for b in [int(x) for x in args.c_loop_batches.split(",") if x]:
        for k in threads:
            for g in groups:
                rows.append(_c_loop_row(robot, sc, n, b, k, g, args.precision, command))
                print(json.dumps(rows[-1]), flush=True)

    for b in [int(x) for x in args.stepper_batches.split(",") if x]:
        for k in threads:
            rows.append(_stepper_row(robot, b, k, min(n, 500), command))
            print(json.dumps(rows[-1]), flush=True)

    for b in [int(x) for x in args.controller_batches.split(",") if x]:
        rows.append(_controller_row(robot, b, min(n, 2000), args.precision, command, device_name))
        print(json.dumps(rows[-1]), flush=True)

    open_batches = [int(x) for x in args.open_loop_batches.split(",") if x]
    native = open_batches if args.native_batches is None else [int(x) for x in args.native_batches.split(",") if x]
    if open_batches or native:
        rows += _open_loop(robot, sc, n, open_batches, native, device_name, args.precision, command, peak_memory)

    names = tuple(f for f in P.FIELDS if f != "q0_weight")
    loss = G.make_loss(robot, n, names)
    one_set = jax.tree.map(lambda a: jnp.asarray(a)[None], sc)  # a set of one scenario
    for mode in [m for m in args.grad_modes.split(",") if m]:
        gradient = G.make_gradient(loss, mode)
        grad_fn = jax.jit(jax.vmap(lambda th, p: gradient(th, p, one_set)))
        for b in [int(x) for x in args.grad_batches.split(",") if x]:
            pb = varied_params(b, seed=1)
            thetas = jnp.stack([getattr(pb, f) for f in names], axis=1)
            first, run = timed(grad_fn, thetas, pb)
            rows.append(dict(device=device_name, batch=b, horizon_steps=n, precision=args.precision, mode=f"grad-{mode}",
                             compile_s=round(first - run, 2), run_s=round(run, 3), steps_per_s=b * n / run,
                             peak_bytes=peak_memory(), command=command))
            print(json.dumps(rows[-1]), flush=True)

    if args.end_to_end:
        rows += _end_to_end(args, device_name, command)
        for r in rows[-2:]:
            print(json.dumps(r), flush=True)
    print(format_table(rows))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
        import pandas as pd

        pd.DataFrame(rows).to_parquet(args.out.rsplit(".", 1)[0] + ".parquet")
    return 0


def varied_params(size: int, seed: int = 0):
    """`size` parameter sets around the working gains (each field scaled by exp(0.1 N(0, 1)))."""
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax.control import params as P

    rng = np.random.default_rng(seed)
    base = np.array([float(v) for v in P.PAPER])
    scale = np.exp(0.1 * rng.normal(size=(size, base.size)))
    return P.Params(*[jnp.asarray(c) for c in (base * scale).T])


def format_table(rows) -> str:
    """The rows as a fixed-width table (a missing figure is '-')."""
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = [f"{'device':<26}{'mode':>14}{'batch':>7}{'steps':>7}{'prec':>9}{'compile s':>11}{'run s':>9}"
             f"{'steps/s':>12}{'us/step':>9}{'peak GiB':>10}{'rows/s | it/s':>15}"]
    for r in rows:
        peak = r["peak_bytes"] / 2**30 if r.get("peak_bytes") else None
        rate = r.get("rows_per_s") or r.get("iterations_per_s")
        lines.append(f"{r['device']:<26}{r['mode']:>14}{r['batch']:>7}{f(r['horizon_steps'], 'd'):>7}{r['precision']:>9}"
                     f"{f(r['compile_s'], '.1f'):>11}{f(r['run_s'], '.3f'):>9}{f(r['steps_per_s'], '.3g'):>12}"
                     f"{f(1e6 / r['steps_per_s'] if r.get('steps_per_s') else None, '.2f'):>9}"
                     f"{f(peak, '.2f'):>10}{f(rate, '.3g'):>15}")
    return "\n".join(lines)


def _cpu(threads: int, groups: int | None = None) -> str:
    import os

    where = f"cpu: {os.cpu_count()} cores, {threads} stepper thread{'s' if threads > 1 else ''}"
    return where if groups is None else f"{where}, {groups} part{'s' if groups > 1 else ''}"


def _stepper_row(robot, batch, threads, steps, command):
    """The C engine's callback alone: `steps` calls on `batch` packed rows of the robot at rest
    (the physics and the per-item packing the closed loop pays, without the controller)."""
    import mujoco
    import numpy as np

    from twmm_jax import engine as E
    from twmm_jax import sim

    stepper = E._Stepper(robot, threads)
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(sim.rest_qpos(robot))
    mujoco.mj_forward(m, d)
    row = np.concatenate([[0.0], d.qpos, d.qvel, d.qacc_warmstart, np.zeros(m.nu), np.zeros(6),
                          [float(m.body_mass[robot.idx.hand_body])], [1.0]])
    packed = np.tile(row, (batch, 1))  # every call steps the same rows: a robot at rest, not falling
    stepper(packed)
    t0 = time.perf_counter()
    for _ in range(steps):
        stepper(packed)
    run = time.perf_counter() - t0
    return dict(device=_cpu(threads), batch=batch, horizon_steps=steps, precision="float64", mode="c-stepper",
                compile_s=0.0, run_s=round(run, 3),
                steps_per_s=batch * steps / run, peak_bytes=None, command=command)


def _c_loop_row(robot, sc, n, batch, threads, groups, precision, command):
    """The host-driven C-engine closed loop (c_loop.make_batch_rollout with these stepper threads and
    parts, None: its default) on `batch` sets of the working gains varied by 10 %, the scenario
    repeated: a first call (compiling), then the timed one."""
    import jax
    import jax.numpy as jnp

    from twmm_jax import c_loop

    run = c_loop.make_batch_rollout(robot, n, threads=threads, groups=groups)
    params = varied_params(batch)
    scenarios = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), sc)
    t0 = time.perf_counter()
    run(params, scenarios)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(params, scenarios)
    elapsed = time.perf_counter() - t0
    return dict(device=_cpu(threads, groups), batch=batch, horizon_steps=n, precision=precision, mode="c-host-loop",
                compile_s=round(first - elapsed, 2), run_s=round(elapsed, 3),
                steps_per_s=batch * n / elapsed, peak_bytes=None, command=command)


def _controller_row(robot, batch, steps, precision, command, device_name):
    """The controller's step alone: `steps` steps of a batch of the working gains varied by 10 %, the
    sensed pose (the rest pose) moved by 1e-6 rad a step, in one compiled scan."""
    import os

    import jax
    import jax.numpy as jnp

    from twmm_jax import engine as E
    from twmm_jax import sim
    from twmm_jax import robot as rb
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    controller = ctl.make(robot)
    s0 = rb.sense(robot, E.make(robot, "c").rest(sim.rest_qpos(robot)))
    params = varied_params(batch)
    # each robot its own pose (a step of the sensors shared by the batch would be computed once)
    s0 = jax.tree.map(lambda x: x + 1e-6 * jnp.arange(batch, dtype=x.dtype).reshape((batch,) + (1,) * jnp.ndim(x)), s0)
    state = jax.vmap(controller.init)(params, s0)

    def loop(params, state):
        def body(carry, i):
            state, acc = carry
            s = s0._replace(q0=s0.q0 + 1e-6 * i, q=s0.q + 1e-6 * i, q_dot=s0.q_dot + 1e-6 * i)  # noqa: B023
            tau, state, _ = jax.vmap(controller.step)(params, state, s)
            return (state, acc + tau.sum()), None
        return jax.lax.scan(body, (state, jnp.zeros((), s0.q.dtype)), jnp.arange(steps, dtype=s0.q.dtype))[0][1]

    t0 = time.perf_counter()
    compiled = jax.jit(loop).lower(params, state).compile()
    jax.block_until_ready(compiled(params, state))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(params, state))
    run = time.perf_counter() - t0
    where = f"cpu: {os.cpu_count()} cores" if jax.default_backend() == "cpu" else device_name
    return dict(device=where, batch=batch, horizon_steps=steps, precision=precision,
                mode="controller", compile_s=round(first - run, 2), run_s=round(run, 3), steps_per_s=batch * steps / run,
                us_per_robot_step=round(run / (batch * steps) * 1e6, 2), peak_bytes=None, command=command)


def _open_loop(robot, sc, n, batches, native_batches, device_name, precision, command, peak_memory):
    """Physics only: replay one closed-loop run's torques open loop, in MJX (vmapped) and in C."""
    import os

    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import mjx
    from mujoco import rollout as native

    from twmm_jax import sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    rows = []
    trace = jax.jit(sim.make_rollout(robot, n, 1, engine="c"))(P.as_arrays(P.PAPER), sc)
    ctrl = np.asarray(trace.ctrl, float)  # (n, nu): the closed loop's torques, step by step
    qpos0 = sim.rest_qpos(robot)
    d0 = rb.mjx_data(robot, qpos0)
    m = robot.mjx_model

    def replay(d, u):
        def step(d, u_t):
            return mjx.step(m, d.replace(ctrl=u_t)), None
        d, _ = jax.lax.scan(step, d, u)
        return d.qpos

    u = jnp.asarray(ctrl, d0.qpos.dtype)
    fn = jax.jit(jax.vmap(replay, in_axes=(0, None)))
    for b in batches:
        db = jax.tree.map(lambda a: jnp.broadcast_to(a, (b, *jnp.shape(a))), d0)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(db, u))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(fn(db, u))
        run = time.perf_counter() - t0
        rows.append(dict(device=device_name, batch=b, horizon_steps=n, precision=precision, mode="mjx-open-loop",
                         compile_s=round(first - run, 2), run_s=round(run, 3), steps_per_s=b * n / run,
                         peak_bytes=peak_memory(), command=command))
        print(json.dumps(rows[-1]), flush=True)
    mj = robot.mj_model
    threads = os.cpu_count() or 1
    datas = [mujoco.MjData(mj) for _ in range(threads)]
    d = datas[0]
    d.qpos[:] = qpos0
    mujoco.mj_forward(mj, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(mj, spec))
    mujoco.mj_getState(mj, d, state0, spec)
    for b in native_batches:
        t0 = time.perf_counter()
        native.rollout(mj, datas, np.tile(state0, (b, 1)), np.broadcast_to(ctrl, (b, *ctrl.shape)).copy())
        run = time.perf_counter() - t0
        rows.append(dict(device=f"cpu:{threads} threads", batch=b, horizon_steps=n, precision="float64", mode="c-rollout",
                         compile_s=0.0, run_s=round(run, 3), steps_per_s=b * n / run, peak_bytes=None, command=command))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _end_to_end(args, device_name, command):
    """`sweeps run` on its default space (rows/s, warm compilation cache) and the tuner at its
    device default (iterations/s after the first, compiling, iteration)."""
    import tempfile

    import pandas as pd

    from sweeps import run as R
    from sweeps import space as SP
    from tune import optimize as O
    from twmm_jax import precision

    precision.enable_compilation_cache()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        space = SP.default_space(rows=args.sweep_rows)
        if args.horizon is not None:
            space = space._replace(horizon=args.horizon)
        R.run(space, f"{tmp}/warm", chunk_size=args.sweep_rows, precision=args.precision, progress=False)
        s = R.run(space, f"{tmp}/sweep", chunk_size=args.sweep_rows, precision=args.precision, progress=False)
        rows.append(dict(device=device_name, batch=args.sweep_rows, horizon_steps=s["horizon_steps"], precision=args.precision,
                         mode="sweep", compile_s=None, run_s=round(s["seconds"], 3), steps_per_s=s["rows_per_s"] * s["horizon_steps"],
                         rows_per_s=s["rows_per_s"], peak_bytes=None, command=command))
        argv = ["--out", f"{tmp}/tune", "--iterations", "4", "--no-evaluate", "--no-progress", "--precision", args.precision]
        if args.horizon is not None:
            argv += ["--horizon", str(args.horizon)]
        O.main(argv)
        h = pd.read_parquet(f"{tmp}/tune/history.parquet")
        per_it = h.groupby("iteration")["iter_s"].first().iloc[1:].mean()
        lam = int(h.groupby("iteration").size().iloc[0])
        rows.append(dict(device=device_name, batch=int(h["rollouts"].iloc[0]), horizon_steps=None, precision=args.precision,
                         mode="tune", compile_s=round(float(h["iter_s"].iloc[0] - per_it), 2), run_s=round(float(per_it), 3),
                         steps_per_s=None, iterations_per_s=1.0 / per_it, starts=lam, peak_bytes=None, command=command))
    return rows


if __name__ == "__main__":
    sys.exit(main())
