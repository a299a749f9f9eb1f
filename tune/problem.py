"""The tuning problem: the loss of a vector z of tuned coordinates over a scenario set, its
gradient (twmm_jax.grad's, composed with tune.transform's coordinates) and its forward
evaluation on either engine (twmm_jax.batch's), both recording the same metrics.

The scenario set is an argument of both (`problem.gradient(z, problem.scenarios.scenarios,
problem.reference)`), not a constant folded into the compiled program: one compilation serves every
set of the same size. So is the loss's balance guard's reference, one per scenario: the balance
deviation the base gains reach on it (`reference`), computed once by `build` on the problem's engine
when the guard is weighted (weights.guard > 0; else None: no guard)."""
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
TERMS = ("burden", "peak", "stability", "configuration", "fall", "guard")


class Problem(NamedTuple):
    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    base: P.Params
    z0: np.ndarray  # the start (the base's values) in transformed coordinates
    scenarios: S.ScenarioSet
    n_steps: int
    gradient: Callable  # (z, scenarios, reference) -> grad.Gradient over the stacked set (MJX)
    evaluate: Callable  # (z, scenarios, reference) -> batch.Evaluation over the stacked set (the configured engine)
    engine: str
    evaluate_batch: Callable  # (z batch, scenarios, reference) -> evaluate's for each z, batched (a host loop on the C engine)
    reference: np.ndarray | None  # (S,) the base's balance_rms on each training scenario (the guard's), or None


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
    z0 = T.to_z(np.array([float(getattr(base, n)) for n in names]), low, high)
    scen = scenarios if scenarios is not None else S.build(C.set_spec(cfg[section]), float(robot.geometry.gravity))
    n_steps = sim.n_steps_for(robot, t["horizon"] if t["horizon"] > 0 else scen.duration)
    weights = cost.LossWeights(**cfg["weights"])
    design = ctl.Design(**cfg["controller"])
    lo, hi = jnp.asarray(low), jnp.asarray(high)

    def z_to_theta(z):
        return T.to_params(z, lo.astype(z.dtype), hi.astype(z.dtype))

    loss = G.make_loss(robot, n_steps, names, weights=weights, design=design, truncate_every=t["truncate_every"] or None)
    gradient_theta = G.make_gradient(lambda z, b, sc, ref: loss(z_to_theta(z), b, sc, ref), t["gradient_mode"])

    def gradient(z: jax.Array, scenarios: human.Scenario, reference: Any) -> G.Gradient:
        return gradient_theta(z, base, scenarios, reference)

    set_evaluate = B.make_set_evaluate(robot, n_steps, weights=weights, engine=t["engine"], design=design)

    def evaluate(z: jax.Array, scenarios: human.Scenario, reference: Any) -> B.Evaluation:
        return set_evaluate(G.with_values(base, names, z_to_theta(z)), scenarios, reference)

    each_batch = B.make_evaluate_batch(robot, n_steps, weights=weights, engine=t["engine"], design=design)
    aggregate = jax.jit(jax.vmap(B.aggregate))
    params_of = jax.jit(jax.vmap(lambda z: G.with_values(base, names, z_to_theta(z))))

    def evaluate_batch(z: jax.Array, scenarios: human.Scenario, reference: Any) -> B.Evaluation:
        return aggregate(each_batch(params_of(jnp.asarray(z)), scenarios, reference))

    reference = None
    if weights.guard > 0 and with_reference:  # the base's own rollouts on the set, once: its balance on each scenario
        ev = each_batch(params_of(jnp.asarray(z0)[None]), jax.tree.map(jnp.asarray, scen.scenarios))
        reference = np.asarray(jax.device_get(ev.metrics.balance_rms))[0]
    return Problem(names, low, high, base, z0, scen, n_steps, gradient, evaluate, t["engine"], evaluate_batch, reference)


def record(ev: B.Evaluation) -> dict[str, Any]:
    """What the history keeps of an Evaluation (batched leaves stay batched)."""
    out = {name: getattr(ev.metrics, name) for name in METRICS}
    out.update({f"term_{name}": ev.terms[name] for name in TERMS})
    return out


__all__ = ["METRICS", "Problem", "TERMS", "build", "record", "theta_of", "to_theta"]
