"""python -m benchmarks.c_loop_split: where a step of the C-engine closed loop goes, and what a
host-driven loop would save (benchmarks/NOTES.md, 7).

Rows, each in ms per step of the whole batch (the paper's scenario, float64, the working gains):
- in-xla: the closed loop as the tuner runs it (sim.make_rollout(engine="c"): one jax.pure_callback
  per step inside XLA's loop);
- in-xla, physics stand-in: the same loop with the callback replaced by a pure-JAX update of
  every state field (what the loop costs without the callback; not physics);
- stepper: the callback's Python and mj_step alone (engine._Stepper), no JAX;
- host loop: a prototype, not the rollout: one jitted, vmapped call per step (sensing, the
  controller, the human's force, the stepper's packing) with the stepper between calls;
  it leaves out the trace, the yaw and roll holds and the fall logic, so it is a lower bound;
- host loop, two groups: the same with the batch in two halves, one half's call dispatched
  (XLA runs it on its own thread) while the other half's physics steps on the host;
- c_loop, 1 group / 2 groups: the host-driven loop built from these (twmm_jax.c_loop, what the
  black-box tuners and tune.evaluate run since entry 9), the whole closed loop and its trace.
With --parts, the controller's step and its parts alone (each vmapped in a scan over the batch,
at the rest pose moved a little each step): what its XLA:CPU work is made of.
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.c_loop_split", description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,36", help="comma-separated batch sizes")
    ap.add_argument("--steps", type=int, default=1000, help="steps timed per row, a multiple of 10 (after a warm-up call)")
    ap.add_argument("--parts", action="store_true", help="also time the controller's step and its parts alone")
    args = ap.parse_args(argv)
    from twmm_jax import sim

    if args.steps <= 0 or args.steps % sim.DECIMATION:
        ap.error(f"--steps must be a positive multiple of {sim.DECIMATION} (the trace's decimation), got {args.steps}")
    command = "python -m benchmarks.c_loop_split " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_precision("float64")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import engine as E
    from twmm_jax import human
    from twmm_jax import robot as rb
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    robot = rb.load()
    sc = human.scenario("paper")
    eng = E.make(robot, "c")
    controller = ctl.make(robot)
    stepper = E._Stepper(robot, 1)
    phys0 = eng.rest(sim.rest_qpos(robot))
    cs0 = controller.init(P.PAPER, rb.sense(robot, phys0))
    gravity = robot.geometry.gravity
    n = args.steps

    def stand_in(model, s, ctrl, wrench, active=True):
        u = 1e-9 * (ctrl.sum() + wrench.sum())
        return s._replace(time=s.time + robot.dt, qpos=s.qpos + u, qvel=s.qvel + u, site_xpos=s.site_xpos + u,
                          cvel=s.cvel + u, subtree_com=s.subtree_com + u)

    def host_step(params, cs, out):
        phys = E.c_unpack(out, phys0)
        s, tr = rb.sense(robot, phys), rb.truth(robot, phys)
        tau, cs, _ = controller.step(params, cs, s)
        _, f_hand = human.human_force(sc, phys.time, tr.ee_pos[:2], tr.ee_pos[:2], tr.ee_vel[:2],
                                      jnp.zeros(2, tau.dtype), gravity)
        wrench = jnp.concatenate([f_hand, jnp.zeros(3, tau.dtype)])
        return cs, E.c_pack(phys, tau, wrench, human.hand_mass(sc))

    step = jax.jit(jax.vmap(host_step))
    out0 = np.concatenate([np.asarray(x).reshape(-1) for x in phys0])

    def batched(tree, b):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), tree)

    def batch_of(b):
        return batched(P.as_arrays(P.PAPER), b), batched(cs0, b), np.tile(out0, (b, 1))

    def per_step(fn) -> float:
        fn()
        t0 = time.perf_counter()
        fn()
        return (time.perf_counter() - t0) / n * 1e3

    def report(name, b, ms):
        print(f"{name:26s} batch {b:4d}: {ms:7.3f} ms/step", flush=True)

    for b in [int(x) for x in args.batches.split(",") if x]:
        pb, scb = batched(P.as_arrays(P.PAPER), b), batched(sc, b)
        for name, engine in (("in-xla", eng), ("in-xla, physics stand-in", eng._replace(step=stand_in))):
            roll = jax.jit(jax.vmap(sim.make_rollout(robot, n, engine=engine))).lower(pb, scb).compile()
            report(name, b, per_step(lambda: jax.block_until_ready(roll(pb, scb))))
        packed = np.asarray(step(*batch_of(b))[1])
        report("stepper", b, per_step(lambda: [stepper(packed) for _ in range(n)]))

        def host_loop():
            params, cs, out = batch_of(b)
            for _ in range(n):
                cs, packed = step(params, cs, out)
                out = stepper(np.asarray(packed))

        report("host loop", b, per_step(host_loop))
        if b >= 2:
            def two_groups():
                (pa, ca, oa), (pb_, cb, ob) = batch_of(b // 2), batch_of(b - b // 2)
                ca, ka = step(pa, ca, oa)
                for _ in range(n):
                    cb, kb = step(pb_, cb, ob)  # dispatched: runs while the other half's physics steps
                    oa = stepper(np.asarray(ka))
                    ca, ka = step(pa, ca, oa)
                    ob = stepper(np.asarray(kb))

            report("host loop, two groups", b, per_step(two_groups))
        from twmm_jax import c_loop

        for groups in (1, 2) if b >= 2 else (1,):
            run = c_loop.make_batch_rollout(robot, n, groups=groups)
            report(f"c_loop, {groups} group{'s' if groups > 1 else ''}", b, per_step(lambda: run(pb, scb)))
    if args.parts:
        for b in [int(x) for x in args.batches.split(",") if x]:
            for name, ms in _controller_parts(robot, controller, cs0, rb.sense(robot, phys0), b, n):
                report(name, b, ms)
    import os

    print(f"cpu: {os.cpu_count()} cores, float64, {n} steps of the paper's scenario a row; {command}")
    return 0


def _controller_parts(robot, controller, cs0, s0, batch: int, n: int):
    """(name, ms a step) of the controller's step and of its parts, each alone in a scan."""
    import jax
    import jax.numpy as jnp

    from twmm_jax import kinematics as K
    from twmm_jax.control import arm, base
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    g = robot.geometry
    q, qd, _ = ctl._rates(s0)
    ones = lambda k: jnp.ones(k, q.dtype)  # noqa: E731
    parts = {
        "controller step": lambda p, q, qd: controller.step(p, cs0, s0._replace(q0=q[0], q=q[1:], q_dot=qd[1:]))[0],
        "  base references": lambda p, q, qd: base.reference(g, p, q, qd, qd[:2], qd[0], ones(4), ones(3),
                                                             qd[1:5]).wheel_qdd_ref,
        "  nominal inertia": lambda p, q, qd: ctl.nominal_inertia(g, q),
        "  RTOB dT/dq": lambda p, q, qd: K.kinetic_q_gradient(g, q, jnp.concatenate([qd[:2], qd])),
        "  chain mass matrix": lambda p, q, qd: K.chain_mass_matrix(g, q),
        "  arm references": lambda p, q, qd: arm.reference(g, p, q, qd, ones(3), 0.0 * ones(3)).qdd_ref,
        "  gravity torques": lambda p, q, qd: K.gravity_torques(g, q),
    }
    bt = lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x))  # noqa: E731
    pb, qb, qdb = jax.tree.map(bt, P.as_arrays(P.PAPER)), bt(q), bt(qd)
    for name, f in parts.items():
        def loop(p, q, qd, f=f):
            def body(acc, i):  # the pose moves each step, so that nothing is hoisted out of the loop
                return acc + jax.vmap(f)(p, q + 1e-6 * i, qd).sum(), None
            return jax.lax.scan(body, jnp.zeros((), q.dtype), jnp.arange(n, dtype=q.dtype))[0]

        compiled = jax.jit(loop).lower(pb, qb, qdb).compile()
        jax.block_until_ready(compiled(pb, qb, qdb))
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(pb, qb, qdb))
        yield name, (time.perf_counter() - t0) / n * 1e3


if __name__ == "__main__":
    sys.exit(main())
