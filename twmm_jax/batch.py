"""The batch edge: many parameter sets (and scenarios) at once under vmap, in chunks through one
compiled function, returning metrics only (large batches) or whole traces (small ones).

    evaluate = batch.make_set_evaluate(robot, n_steps, engine="c")        # (params, scenario set) -> Evaluation
    run = batch.Batched(evaluate)                                          # compiled once, memoised
    out = run(params_batch, scenarios, chunk_size=256)                     # numpy, one row per item

Every CLI (the sweeps, the tuner's black-box methods, tune.evaluate, the benchmarks) evaluates
through these functions, on either engine.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twmm_jax import cost, exported, human, precision, sim
from twmm_jax import robot as rb
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P


class Evaluation(NamedTuple):
    """Metrics, loss and loss terms of one rollout (batched: a leading axis on every leaf)."""

    metrics: cost.Metrics
    loss: jax.Array
    terms: dict  # cost.loss_terms


def make_evaluate(
    robot: rb.Robot, n_steps: int, decimation: int = sim.DECIMATION, weights: cost.LossWeights = cost.LossWeights(),
    *, engine: str = "mjx", design: ctl.Design = ctl.Design(), **rollout_kw,
) -> Callable[[P.Params, human.Scenario], Evaluation]:
    """A pure evaluate(params, scenario, state0=None, reference=None) -> Evaluation: a rollout
    reduced to its metrics and loss (reference: the balance the loss's guard holds it under, as
    cost.loss_terms)."""
    rollout = sim.make_rollout(robot, n_steps, decimation, engine=engine, controller=ctl.make(robot, design), **rollout_kw)
    dt = robot.dt * decimation

    def evaluate(params: P.Params, sc: human.Scenario, state0: Any = None, reference: Any = None) -> Evaluation:
        return evaluation_of(rollout(params, sc, state0), dt, weights, reference)

    evaluate.engine = rollout.engine
    return evaluate


def evaluation_of(trace: sim.Trace, dt: float, weights: cost.LossWeights = cost.LossWeights(),
                  reference: Any = None) -> Evaluation:
    """A rollout's trace (rows dt apart) reduced to its metrics, loss and loss terms (reference:
    as cost.loss_terms)."""
    terms = cost.loss_terms(trace, weights, reference)
    return Evaluation(metrics=cost.metrics(trace, dt, weights.v_power), loss=cost.combine(terms, weights), terms=terms)


def evaluation_over_rows(trace: sim.Trace, dt: float, rows, weights: cost.LossWeights = cost.LossWeights()) -> Evaluation:
    """Evaluations of traces batched (candidates, scenarios, time, ...), scenario j's over its first
    rows[j] rows only: a batch of scenarios runs to its longest, and the rows past a shorter one's
    end are a longer hold that scenario does not have. One compiled reduction per distinct length;
    returns numpy arrays of shape (candidates, scenarios, ...)."""
    import numpy as np

    rows = [int(r) for r in rows]
    if len(rows) != trace.t.shape[1] or min(rows) < 1 or max(rows) > trace.t.shape[2]:
        raise ValueError(f"rows {rows} do not fit traces of {trace.t.shape[1]} scenarios x {trace.t.shape[2]} rows")
    fn = jax.jit(jax.vmap(jax.vmap(lambda tr: evaluation_of(tr, dt, weights))))
    out = None
    for n in sorted(set(rows)):
        cols = [j for j, r in enumerate(rows) if r == n]
        ev = jax.device_get(fn(jax.tree.map(lambda a: a[:, cols, :n], trace)))
        if out is None:
            out = jax.tree.map(lambda a: np.empty((a.shape[0], len(rows)) + a.shape[2:], a.dtype), ev)
        for o, e in zip(jax.tree.leaves(out), jax.tree.leaves(ev)):
            o[:, cols] = e
    return out


def guarded(ev: Evaluation, reference: Any, weights: cost.LossWeights = cost.LossWeights()) -> Evaluation:
    """ev (of any batch shape) with its guard and configuration terms and loss for `reference` (a
    cost.Reference or its balance alone, broadcast against ev's metrics: per scenario on the last
    axis), from its metrics alone: what evaluation_of gives with that reference, for a reference
    known only after the rollouts (tune.evaluate's: the base gains' on the same scenarios)."""
    guard = cost.balance_guard(jnp.asarray(ev.metrics.balance_rms), reference, weights)
    config = cost.configuration_hinge(jnp.asarray(ev.metrics.v_ratio_loss), reference, weights)
    relative = cost.relative_burden(jnp.asarray(ev.metrics.force_rms), reference, weights)
    loss = (ev.loss + weights.guard * (guard - ev.terms["guard"])
            + weights.configuration * (config - ev.terms["configuration"])
            + weights.relative_burden * (relative - ev.terms["relative_burden"]))
    return ev._replace(loss=loss, terms={**ev.terms, "guard": guard, "configuration": config, "relative_burden": relative})


# Over a scenario set: the worst case for the extremes, the mean for everything else.
WORST = ("force_peak", "balance_max", "lean_max", "fell", "diverged", "settle_time")
BEST = ("fall_margin",)


def aggregate(ev: Evaluation, weights: Any = None) -> Evaluation:
    """One Evaluation from a scenario axis (the leading one): the worst of the extremes and the
    flags (max; min for the fall margin), the mean of every other metric, of the loss and its terms
    (weights: None, or one per entry of that axis summing to 1, for a weighted mean)."""
    mean = (lambda a: jnp.mean(a, axis=0)) if weights is None else (  # noqa: E731
        lambda a: jnp.tensordot(jnp.asarray(weights, a.dtype), a, axes=1))

    def reduce(name, value):
        return jnp.max(value, axis=0) if name in WORST else jnp.min(value, axis=0) if name in BEST else mean(value)

    metrics = cost.Metrics(**{n: reduce(n, getattr(ev.metrics, n)) for n in cost.Metrics._fields})
    return Evaluation(metrics=metrics, loss=mean(ev.loss), terms=jax.tree.map(mean, ev.terms))


def combine(parts: list[Evaluation], sizes: list[int]) -> Evaluation:
    """aggregate() of a set from the aggregates of its parts (of `sizes` scenarios each): the worst
    and best over the parts, the means weighted by their sizes."""
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *parts)
    return aggregate(stacked, jnp.asarray(sizes, float) / sum(sizes))


def make_set_evaluate(
    robot: rb.Robot, n_steps: int, decimation: int = sim.DECIMATION, weights: cost.LossWeights = cost.LossWeights(),
    **kw,
) -> Callable[..., Evaluation]:
    """evaluate(params, scenarios, reference=None): make_evaluate's over a stacked scenario set
    (reference: None, or one per scenario), then aggregate()."""
    one = make_evaluate(robot, n_steps, decimation, weights, **kw)

    def evaluate(params: P.Params, scenarios: human.Scenario, reference: Any = None) -> Evaluation:
        each = jax.vmap(lambda sc, ref: one(params, sc, None, ref))(scenarios, reference)
        return aggregate(each)

    evaluate.engine = one.engine
    return evaluate


def make_evaluate_batch(
    robot: rb.Robot, n_steps: int, decimation: int = sim.DECIMATION, weights: cost.LossWeights = cost.LossWeights(),
    *, engine: str = "mjx", design: ctl.Design = ctl.Design(),
) -> Callable[..., Evaluation]:
    """evaluate(params, scenarios, reference=None) -> Evaluation with leading axes (B, S): each of a
    batch of B Params (leading axis B) on each of a stacked set of S scenarios (reference: None, or
    one per scenario, as cost.loss_terms). On the C engine evaluate(..., n_steps=M) runs M steps
    instead, through the same compiled loop (on MJX the horizon is compiled in: build another), and
    evaluate.many([(params, scenarios, reference, n_steps), ...]) runs several sets in one loop.

    On MuJoCo's C engine its B x S rollouts run in one host-driven loop (twmm_jax.c_loop, 1.4 to 1.7
    times as fast a step on the 2-core CPU as the callback inside XLA's loop) and are reduced in one
    jitted call; on MJX it is make_evaluate jitted and vmapped twice. Not traceable on the C engine
    (call it from Python).
    """
    dt = robot.dt * decimation
    if engine != "c":
        one = make_evaluate(robot, n_steps, decimation, weights, engine=engine, design=design)
        batched = jax.vmap(lambda p, scs, refs: jax.vmap(lambda sc, ref: one(p, sc, None, ref))(scs, refs),
                           in_axes=(0, None, None))
        fn = exported.jit(batched, "evaluate_batch", {"n_steps": n_steps, "decimation": decimation, "engine": engine,
                                                      "weights": weights._asdict(), "design": design._asdict(),
                                                      "model": exported.model_digest(robot.mj_model)},
                          precision.exported_dir() if isinstance(engine, str) else None)
        return lambda params, scenarios, reference=None: fn(params, scenarios, reference)
    from twmm_jax import c_loop

    run = c_loop.make_batch_rollout(robot, n_steps, decimation, controller=ctl.make(robot, design))
    reduce = jax.jit(jax.vmap(lambda tr, refs: jax.vmap(lambda t, ref: evaluation_of(t, dt, weights, ref))(tr, refs),
                              in_axes=(0, None)))

    def evaluate(params: P.Params, scenarios: human.Scenario, reference: Any = None, n_steps: int = n_steps) -> Evaluation:
        P.batch_size(params)  # a one-line error for a bad batch
        return reduce(c_loop.over_set(run, params, scenarios, n_steps=n_steps), reference)

    def many(jobs) -> list[Evaluation]:
        """evaluate's of several [(params, scenarios, reference, n_steps), ...] in one host loop
        (c_loop.over_sets): each what evaluate(params, scenarios, reference, n_steps) gives."""
        for params, *_ in jobs:
            P.batch_size(params)
        traces = c_loop.over_sets(run, [(params, scenarios, n) for params, scenarios, _, n in jobs])
        return [reduce(tr, reference) for tr, (_, _, reference, _) in zip(traces, jobs)]

    evaluate.many = many
    return evaluate


def pad(tree, size: int):
    """Pad every leaf's leading axis to `size` by repeating its last row."""
    def grow(a):
        n = a.shape[0]
        return a if n == size else jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)])
    return jax.tree.map(grow, tree)


class Batched:
    """fn vmapped over a leading batch of Params (and optionally of scenarios), jitted once.

    Calls in chunks of one size (the last padded, not recompiled); with a device mesh the chunk's
    items are sharded over its devices (a chunk is rounded up to a multiple of their number).
    """

    def __init__(self, fn: Callable, *, scenario_batched: bool = False, mesh=None):
        self.scenario_batched = scenario_batched
        self.mesh = mesh
        vm = jax.vmap(fn, in_axes=(0, 0 if scenario_batched else None))
        if mesh is None:
            self.compiled = jax.jit(vm)
        else:
            from twmm_jax import devices as D

            shard, rep = D.batch_sharding(mesh), D.replicated(mesh)
            self.compiled = jax.jit(vm, in_shardings=(shard, shard if scenario_batched else rep), out_shardings=shard)

    def _devices(self) -> int:
        return 1 if self.mesh is None else int(self.mesh.devices.size)

    def __call__(self, params: P.Params, sc: human.Scenario, *, chunk_size: int = 1024,
                 progress: Callable[[int, int], None] | None = None):
        """fn's output for every item of `params`, as numpy arrays with a leading axis B.

        Args:
          params: a batched Params (leading axis B on every field).
          sc: a Scenario (or stacked scenario set) shared by all items, or batched like params.
          chunk_size: items per compiled call (>= 1).
          progress: called with (done, total) after each chunk (outside jit).
        """
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive number of items, got {chunk_size}")
        total = P.batch_size(params)
        if self.scenario_batched:
            sizes = {np.shape(leaf)[0] for leaf in jax.tree.leaves(sc)}
            if sizes != {total}:
                raise ValueError(f"scenario batch has leading sizes {sorted(sizes)}, the Params batch {total}")
        n_dev = self._devices()
        chunk = -(-min(chunk_size, total) // n_dev) * n_dev
        outs = []
        for start in range(0, total, chunk):
            stop = min(start + chunk, total)
            p = pad(jax.tree.map(lambda a: jnp.asarray(a)[start:stop], params), chunk)
            s = pad(jax.tree.map(lambda a: jnp.asarray(a)[start:stop], sc), chunk) if self.scenario_batched else sc
            out = jax.device_get(self.compiled(p, s))
            outs.append(jax.tree.map(lambda a: np.asarray(a)[: stop - start], out))
            if progress is not None:
                progress(stop, total)
        return jax.tree.map(lambda *a: np.concatenate(a), *outs)


__all__ = ["BEST", "Batched", "Evaluation", "WORST", "aggregate", "combine", "evaluation_of", "evaluation_over_rows", "guarded", "make_evaluate", "make_evaluate_batch", "make_set_evaluate", "pad"]
