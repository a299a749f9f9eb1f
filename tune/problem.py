"""The tuning problem: the loss of a vector z of tuned coordinates over a scenario set, its
gradient (twmm_jax.grad's, composed with tune.transform's coordinates) and its forward
evaluation on either engine (twmm_jax.batch's), both recording the same metrics.

A set of scenarios of different lengths runs in batches of similar length (length_buckets), each
to its longest: a 10 s partner is not padded to the paper scenario's 50 s. The scenario set is an
argument of both (`problem.gradient(z, problem.scenarios.scenarios,
problem.reference)`), not a constant folded into the compiled program: one compilation serves every
set of the same size. So is the loss's balance guard's reference, one per scenario: the balance
deviation and configuration ratio the base gains reach on it (`reference`, a cost.Reference),
computed once by `build` on the problem's engine when the guard or the relative burden is weighted
(weights.guard > 0, weights.relative_burden > 0, which adds the base's RMS force; else None: no
guard, no relative burden, and the configuration term's hinge at its fixed target)."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tune import config as C
from tune import transform as T
from twmm_jax import batch as B
from twmm_jax import cost, human, sim
from twmm_jax import grad as G
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P

# recorded per candidate beside the loss (over the scenarios as batch.aggregate reduces them)
METRICS = ("force_rms", "force_peak", "balance_rms", "pitch_rate_rms", "fall_margin", "lean_max", "v_ratio",
           "settle_time", "fell")
TERMS = ("burden", "peak", "stability", "configuration", "fall", "guard", "relative_burden")


class Problem(NamedTuple):
    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    base: P.Params
    z0: np.ndarray  # the start (the base's values) in transformed coordinates
    scenarios: S.ScenarioSet
    buckets: tuple  # ((scenario indices, steps), ...): the batches the set runs in (length_buckets)
    gradient: Callable  # (z, scenarios, reference) -> grad.Gradient over the stacked set (MJX)
    engine: str
    evaluate_batch: Callable  # (z batch, scenarios, reference) -> evaluate's for each z, batched (a host loop on the C engine)
    reference: cost.Reference | None  # of (S,) arrays: the base's balance and configuration on each training scenario, or None

    @property
    def n_steps(self) -> int:
        """Steps of the longest batch (length_buckets)."""
        return max(n for _, n in self.buckets)


def to_theta(problem: Problem, z: jax.Array) -> jax.Array:
    """The tuned parameters' values of z (jnp)."""
    return T.to_params(z, jnp.asarray(problem.low, z.dtype), jnp.asarray(problem.high, z.dtype))


def theta_of(problem: Problem, z: np.ndarray) -> np.ndarray:
    """theta for (..., d) z, in numpy."""
    return np.asarray(T.to_params(jnp.asarray(z), jnp.asarray(problem.low), jnp.asarray(problem.high)))


def build(cfg: dict[str, Any], robot: rb.Robot, section: str = "scenarios", scenarios: S.ScenarioSet | None = None,
          *, with_reference: bool = True) -> Problem:
    """The problem a resolved configuration describes, on its training (or any SetSpec) section, or
    on an explicit scenario set; with_reference=False leaves the guard's reference unset (None)
    where a caller passes its own (twmm_jax.streams' processes get the parent's)."""
    t = cfg["tune"]
    names = tuple(t["params"])
    low = np.array([cfg["bounds"][n][0] for n in names])
    high = np.array([cfg["bounds"][n][1] for n in names])
    base = P.as_arrays(P.BASES[t["base"]])
    z0 = T.to_z(T.start_theta(np.array([float(getattr(base, n)) for n in names]), low, high), low, high)
    scen = scenarios if scenarios is not None else S.build(C.set_spec(cfg[section]), float(robot.geometry.gravity))
    buckets = length_buckets(robot, scen, t["horizon"])
    weights = cost.LossWeights(**cfg["weights"])
    design = ctl.Design(**cfg["controller"])
    lo, hi = jnp.asarray(low), jnp.asarray(high)

    def z_to_theta(z):
        return T.to_params(z, lo.astype(z.dtype), hi.astype(z.dtype))

    def part(tree, idx):  # a bucket's scenarios (or references) of a stacked set
        if tree is None or len(buckets) == 1:
            return tree
        return jax.tree.map(lambda a: jnp.asarray(a)[np.asarray(idx)], tree)

    gradients = []
    for _, n_steps in buckets:
        loss = G.make_loss(robot, n_steps, names, weights=weights, design=design, truncate_every=t["truncate_every"] or None)
        gradients.append(G.make_gradient(lambda z, b, sc, ref, loss=loss: loss(z_to_theta(z), b, sc, ref), t["gradient_mode"]))

    def gradient(z: jax.Array, scenarios: human.Scenario, reference: Any) -> G.Gradient:
        return G.combine([g(z, base, part(scenarios, idx), part(reference, idx))
                          for g, (idx, _) in zip(gradients, buckets)], [len(idx) for idx, _ in buckets])

    if t["engine"] == "c":  # one compiled host loop stepping every bucket, each to its own horizon
        one = B.make_evaluate_batch(robot, buckets[0][1], weights=weights, engine="c", design=design)

        def each_bucket(params, scenarios, reference):
            return one.many([(params, part(scenarios, idx), part(reference, idx), n) for idx, n in buckets])
    else:  # MJX compiles the horizon in: one program per bucket
        runs = [B.make_evaluate_batch(robot, n, weights=weights, engine=t["engine"], design=design) for _, n in buckets]

        def each_bucket(params, scenarios, reference):
            return [run(params, part(scenarios, idx), part(reference, idx)) for run, (idx, _) in zip(runs, buckets)]
    aggregate = jax.jit(jax.vmap(B.aggregate))
    params_of = jax.jit(jax.vmap(lambda z: G.with_values(base, names, z_to_theta(z))))

    def each_batch(params: P.Params, scenarios: human.Scenario, reference: Any = None) -> B.Evaluation:
        return in_set_order(jax.device_get(each_bucket(params, scenarios, reference)), buckets)

    def evaluate_batch(z: jax.Array, scenarios: human.Scenario, reference: Any) -> B.Evaluation:
        return aggregate(each_batch(params_of(jnp.asarray(z)), scenarios, reference))

    reference = None
    if cost.uses_reference(weights) and with_reference:
        # the base's own rollouts on the set, once: its balance and force on each scenario (the base
        # itself, not the start: a term the base leaves off starts on, T.start_theta)
        ev = each_batch(jax.tree.map(lambda a: jnp.asarray(a)[None], base), jax.tree.map(jnp.asarray, scen.scenarios))
        reference = cost.reference_of(jax.tree.map(lambda a: np.asarray(a)[0], ev.metrics), weights,
                                      S.holds(scen, t["horizon"]))
    return Problem(names, low, high, base, z0, scen, buckets, gradient, t["engine"], evaluate_batch, reference)


def length_buckets(robot: rb.Robot, scen: S.ScenarioSet, horizon: float) -> tuple[tuple[tuple[int, ...], int], ...]:
    """(scenario indices, steps) of each batch the set runs in: with a horizon, the whole set over
    it; else scenarios.length_buckets' groups, each over its longest scenario (a shorter one holds
    still to the group's end: at most twice its length, where padding the whole set to its longest
    gave a 10 s partner the paper scenario's 50 s)."""
    if horizon > 0:
        return ((tuple(range(scen.size)), sim.n_steps_for(robot, horizon)),)
    durations = scen.durations or (scen.duration,) * scen.size
    return tuple((idx, sim.n_steps_for(robot, max(durations[i] for i in idx))) for idx in S.length_buckets(durations))


def in_set_order(evs, buckets) -> B.Evaluation:
    """One Evaluation (candidates, scenarios) of the set from its buckets' (length_buckets) host
    Evaluations, the buckets' scenario columns put back in the set's order."""
    order = np.argsort(np.concatenate([idx for idx, *_ in buckets]))
    return jax.tree.map(lambda *a: np.concatenate(a, axis=1)[:, order], *evs)


def record(ev: B.Evaluation) -> dict[str, Any]:
    """What the history keeps of an Evaluation (batched leaves stay batched)."""
    out = {name: getattr(ev.metrics, name) for name in METRICS}
    out.update({f"term_{name}": ev.terms[name] for name in TERMS})
    return out


__all__ = ["METRICS", "Problem", "TERMS", "build", "in_set_order", "length_buckets", "record", "theta_of", "to_theta"]
