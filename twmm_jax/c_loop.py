"""Batches of closed-loop rollouts on MuJoCo's C engine, stepped from the host.

    run = c_loop.make_batch_rollout(robot, n_steps)         # the paper's controller, 10-step trace rows
    trace = run(params, scenarios)                           # both batched (leading axis N): numpy Trace
    short, long = run.many([(p1, s1, 3000), (p2, s2, 10000)])  # batches of two lengths in one loop

The same closed loop as `sim.make_rollout(robot, n_steps, engine="c")` (the same `sim.closed_loop`
parts: the same trace, tests/test_c_loop.py), driven differently: there the physics is a
`jax.pure_callback` inside XLA's loop; here each step is one jitted, vmapped call (the guards and
trace row of the last physics step, then sensing, the controller and the human for the next) and
one call of the C stepper (`mujoco.batch.Batch` on every CPU thread), from Python. On this
project's 2-core CPU the callback inside XLA's loop costs two to three times what the stepper costs
alone (benchmarks/NOTES.md, 9). With `groups=2` the batch is stepped in two halves: one half's
jitted call runs on XLA's thread (JAX dispatches it asynchronously) while the other half's physics
steps on this one; it paid with a one-threaded stepper and does not with a stepper on both cores
(benchmarks/NOTES.md, 13), so it is the default only for `threads=1`. `run.many` steps several
batches (of different lengths) in one loop, each in its own parts: a small batch's calls, whose
time is mostly fixed costs, overlap a large one's physics instead of running alone after it.

Forward only and not traceable (a Python loop of n_steps): the black-box tuners, tune.evaluate,
tune.compare and tune.sensitivity call it where they would jit a vmapped `sim.make_rollout(engine="c")`
(the sweeps still run batch.Batched, the callback inside XLA's loop).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from twmm_jax import engine as E
from twmm_jax import human, sim
from twmm_jax import robot as rb
from twmm_jax.control import controller as ctl


OVERLAP_FROM = 32  # items from which a batch is stepped in two overlapping halves by a one-threaded stepper


def make_batch_rollout(
    robot: rb.Robot, n_steps: int, decimation: int = sim.DECIMATION, *, controller: ctl.Controller | None = None,
    fall_pitch: float = sim.FALL_PITCH, hold_roll: bool = True, groups: int | None = None, threads: int | None = None,
) -> Callable[..., sim.Trace]:
    """run(params, scenarios) -> Trace of a batch of C-engine rollouts from rest (see the module docstring).

    Args:
      robot, n_steps, decimation, controller, fall_pitch, hold_roll: as for sim.make_rollout.
      groups: the batch is stepped in this many parts, each part's controller call overlapping
        the next part's physics (1: the whole batch at once); None: 1, or with a one-threaded
        stepper 2 from OVERLAP_FROM items (there two halves stepped a batch of 72 1.6x and of 36
        1.2x faster than one whole on the 2-core CPU: benchmarks/NOTES.md, 9 and 13).
      threads: the C stepper's threads (engine.make's `threads`; default: every CPU).
    Returns a function of a Params and a Scenario, each with a leading batch axis N on every leaf,
    giving a Trace of numpy arrays with leading axes (N, n_steps // decimation); run(..., n_steps=M)
    steps M instead, with the same compiled parts (they do not depend on the horizon).
    """
    if n_steps <= 0 or decimation <= 0 or n_steps % decimation:
        raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of decimation ({decimation})")
    if groups is not None and groups < 1:
        raise ValueError(f"groups must be a positive number of parts of the batch, got {groups}")
    loop = sim.closed_loop(robot, E.make(robot, "c"), controller=controller, fall_pitch=fall_pitch,
                           hold_roll=hold_roll)
    stepper = E.c_stepper(robot, threads)

    def pack(sc, c, a):
        return E.c_pack(c.phys, a.torques, a.wrench, human.hand_mass(sc), ~c.fallen)

    zeros = lambda tree: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), tree)  # noqa: E731

    def shapes(params, sc):
        """The shapes of (params, scenario, constants), of (carry, action) and of a trace row."""
        c, k = jax.eval_shape(loop.start, params, sc)
        a = jax.eval_shape(loop.act, params, sc, k, c)
        out = jax.ShapeDtypeStruct((stepper.width_out,), c.phys.qpos.dtype)
        row = jax.eval_shape(lambda sc, k, c, a, o: loop.settle(sc, k, c, a, E.c_unpack(o, c.phys))[1], sc, k, c, a, out)
        return (params, sc, k), (c, a), row, out

    compiled = {}

    def functions(params1, sc1):
        """(start, advance, rows), jitted and vmapped, for one item's structure: start gives the
        flat (fixed, state) of a rollout at rest; advance(fixed, state, out, go) settles the last
        physics step's output `out` where go (else keeps the state: the first call) and acts for the
        next, giving (state, trace row, the stepper's next input); rows unflattens the rows."""
        key = (jax.tree.structure((params1, sc1)), tuple((np.shape(x), jnp.result_type(x))
                                                         for x in jax.tree.leaves((params1, sc1))))
        if key not in compiled:
            fixed_like, state_like, row_like, out_like = shapes(params1, sc1)
            unravel_fixed = lambda f: ravel_pytree(zeros(fixed_like))[1](f)  # noqa: E731
            unravel_state = lambda s: ravel_pytree(zeros(state_like))[1](s)  # noqa: E731

            def start(params, sc):
                c, k = loop.start(params, sc)
                return ravel_pytree((params, sc, k))[0], ravel_pytree((c, zeros(state_like[1])))[0]

            def advance(fixed_flat, state_flat, out, go):
                params, sc, k = unravel_fixed(fixed_flat)
                c, a = unravel_state(state_flat)
                settled, row = loop.settle(sc, k, c, a, E.c_unpack(out, c.phys))
                c = jax.tree.map(lambda new, old: jnp.where(go, new, old), settled, c)
                a = loop.act(params, sc, k, c)
                return ravel_pytree((c, a))[0], ravel_pytree(row)[0], pack(sc, c, a)

            rows = lambda r: ravel_pytree(zeros(row_like))[1](r)  # noqa: E731
            compiled[key] = (jax.jit(jax.vmap(start)), jax.jit(jax.vmap(advance, in_axes=(0, 0, 0, None))),
                             jax.jit(jax.vmap(jax.vmap(rows))), out_like)
        return compiled[key]

    def prepare(params, scenarios, n_steps: int) -> _Job:
        """A job's parts started from rest, each with its first action (nothing stepped yet)."""
        if n_steps <= 0 or n_steps % decimation:
            raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of decimation ({decimation})")
        leaves = jax.tree.leaves((params, scenarios))
        sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
        if len(sizes) != 1 or None in sizes:
            raise ValueError(f"params and scenarios must share one leading batch axis; got leading sizes {sorted(map(str, sizes))}")
        n = sizes.pop()
        g = min(groups or (2 if n >= OVERLAP_FROM and stepper.threads == 1 else 1), n)
        size = -(-n // g)
        item = lambda tree, i: jax.tree.map(lambda x: jnp.asarray(x)[i], tree)  # noqa: E731
        start_b, advance_b, unravel_rows, out_like = functions(item(params, 0), item(scenarios, 0))
        job = _Job(n, n_steps, n_steps // decimation, size, unravel_rows)
        for lo in range(0, g * size, size):  # the last part padded with the batch's last item
            idx = np.minimum(np.arange(lo, lo + size), n - 1)
            f, s0 = start_b(item(params, idx), item(scenarios, idx))
            s0, _, p0 = advance_b(f, s0, jnp.zeros((size,) + out_like.shape, out_like.dtype), False)  # the first action
            job.parts.append(_Part(job, len(job.parts), advance_b, f, s0, p0))
        return job

    def many(jobs) -> list[sim.Trace]:
        """The traces of several batches, [(params, scenarios, n_steps), ...], stepped in one loop:
        every part of every job in turn each step (one part's jitted call runs while the next one's
        physics steps), a job's parts stopping at its own n_steps. Each trace is what
        run(params, scenarios, n_steps) gives (the same parts, the same calls)."""
        started = [prepare(*job) for job in jobs]
        parts = [part for job in started for part in job.parts]
        done = 0
        for until in sorted({job.n_steps for job in started}):  # the parts still running, from `done` to `until`
            live = [part for part in parts if part.job.n_steps >= until]
            for step in range(done, until):
                for part in live:
                    out = stepper(np.asarray(part.packed))  # waits for this part's last call; the others run meanwhile
                    if part.pending is not None:
                        part.keep(*part.pending)
                        part.pending = None
                    part.state, row, part.packed = part.advance(part.fixed, part.state, out, True)
                    if (step + 1) % decimation == 0:
                        part.pending = ((step + 1) // decimation - 1, row)
            done = until
        for part in parts:
            if part.pending is not None:
                part.keep(*part.pending)
        return [jax.tree.map(lambda x, n=job.n: np.asarray(x)[:n], job.unravel_rows(job.rows)) for job in started]

    def run(params, scenarios, n_steps: int = n_steps) -> sim.Trace:
        return many([(params, scenarios, n_steps)])[0]

    run.many = many
    run.parts = functions  # (params item, scenario item) -> the jitted (start, advance, rows) and the output shape
    run.stepper = stepper
    return run


class _Job:
    """One batch of a loop: its size, horizon, trace rows (filled as its parts step) and parts."""

    def __init__(self, n: int, n_steps: int, n_rows: int, size: int, unravel_rows: Callable):
        self.n, self.n_steps, self.n_rows, self.size, self.unravel_rows = n, n_steps, n_rows, size, unravel_rows
        self.parts: list[_Part] = []
        self.rows: np.ndarray | None = None


class _Part:
    """One part of a job's batch: its compiled advance, its flat constants and state, the stepper's
    next input and the trace row waiting to be kept (index, row) once its call is done."""

    def __init__(self, job: _Job, index: int, advance: Callable, fixed, state, packed):
        self.job, self.index, self.advance, self.fixed, self.state, self.packed = job, index, advance, fixed, state, packed
        self.pending = None

    def keep(self, r: int, row) -> None:
        job, row = self.job, np.asarray(row)
        if job.rows is None:
            job.rows = np.empty((len(job.parts) * job.size, job.n_rows, row.shape[-1]), row.dtype)
        job.rows[self.index * job.size:(self.index + 1) * job.size, r] = row


def over_set(run: Callable[..., sim.Trace], params, scenarios, **kw) -> sim.Trace:
    """run's traces of each of a batch of B Params (leading axis B) on each of a stacked set of S
    scenarios, in one loop of B x S rollouts: a Trace with leading axes (B, S) (kw: run's, n_steps)."""
    (each, every), unpair = _pairs(params, scenarios)
    return unpair(run(each, every, **kw))


def over_sets(run: Callable[..., sim.Trace], jobs) -> list[sim.Trace]:
    """over_set's traces of several [(params, scenarios, n_steps), ...] in one loop (run.many): the
    scenario sets of different lengths a tuner evaluates each generation, each to its own n_steps,
    in one loop rather than one after the other (benchmarks/NOTES.md, 11)."""
    paired = [(_pairs(params, scenarios), n_steps) for params, scenarios, n_steps in jobs]
    traces = run.many([(each, every, n_steps) for ((each, every), _), n_steps in paired])
    return [unpair(tr) for ((_, unpair), _), tr in zip(paired, traces)]


def _pairs(params, scenarios):
    """(each, every): the B x S items (i * S + j: params i on scenario j), and the function giving a
    trace of them leading axes (B, S)."""
    b = {np.shape(x)[0] for x in jax.tree.leaves(params)}.pop()
    s = {np.shape(x)[0] for x in jax.tree.leaves(scenarios)}.pop()
    each = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x), s, axis=0), params)
    every = jax.tree.map(lambda x: jnp.tile(jnp.asarray(x), (b,) + (1,) * (jnp.ndim(x) - 1)), scenarios)
    return (each, every), lambda trace: jax.tree.map(lambda x: x.reshape((b, s) + x.shape[1:]), trace)


__all__ = ["OVERLAP_FROM", "make_batch_rollout", "over_set", "over_sets"]
