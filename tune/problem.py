"""The tuning problem: the loss of a parameter vector z averaged over a scenario set, its
gradient, and the metrics that the history records (pure functions; vmapped over starts)."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tune import config as C
from tune import transform as T
from twmm_jax import cost, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

DECIMATION = 10
# recorded per candidate, beside the loss (means over the scenarios; pitch_max and fell the worst)
AUX = ("burden", "stability", "configuration", "fall", "force_rms", "pitch_max", "v_end", "fell")


class Problem(NamedTuple):
    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    base: P.Params
    z0: np.ndarray  # the start (the base's values) in transformed coordinates
    scenarios: S.ScenarioSet
    n_steps: int
    loss_and_aux: Any  # z -> (loss, {AUX})
    dt: float


def n_steps_for(robot: rb.Robot, horizon: float, scen: S.ScenarioSet) -> int:
    seconds = horizon if horizon > 0 else scen.duration
    return max(DECIMATION, int(round(seconds / robot.dt)) // DECIMATION * DECIMATION)


def build(cfg: dict[str, Any], robot: rb.Robot, section: str = "scenarios") -> Problem:
    """The problem a resolved configuration describes, on its training (or any SetSpec) section."""
    t = cfg["tune"]
    names = tuple(t["params"])
    low = np.array([cfg["bounds"][n][0] for n in names])
    high = np.array([cfg["bounds"][n][1] for n in names])
    base = P.as_arrays(C.BASES[t["base"]])
    z0 = T.to_z(np.array([float(getattr(base, n)) for n in names]), low, high)
    scen = S.build(C.set_spec(cfg[section]), float(robot.geometry.gravity))
    n_steps = n_steps_for(robot, t["horizon"], scen)
    weights = cost.LossWeights(**cfg["weights"])
    rollout = sim.make_rollout(robot, n_steps, DECIMATION, checkpoint=True)
    dt = robot.dt * DECIMATION
    lo, hi = jnp.asarray(low), jnp.asarray(high)

    def one(params: P.Params, sc) -> tuple[jax.Array, dict]:
        trace = rollout(params, sc)
        terms = cost.loss_terms(trace, weights)
        m = cost.metrics(trace, dt)
        return cost.loss(trace, weights), {**terms, "force_rms": m.force_rms, "pitch_max": m.pitch_max,
                                           "v_end": m.v_end, "fell": m.fell}

    def loss_and_aux(z: jax.Array):
        theta = T.to_params(z, lo.astype(z.dtype), hi.astype(z.dtype))
        params = base._replace(**{n: theta[i] for i, n in enumerate(names)})
        losses, aux = jax.vmap(one, in_axes=(None, 0))(params, scen.scenarios)
        worst = {"pitch_max", "fell"}
        aux = {k: (jnp.max(v) if k in worst else jnp.mean(v)) for k, v in aux.items()}
        return jnp.mean(losses), aux

    return Problem(names, low, high, base, z0, scen, n_steps, loss_and_aux, dt)


def theta_of(problem: Problem, z: np.ndarray) -> np.ndarray:
    """theta for (..., d) z, in numpy."""
    return np.asarray(T.to_params(jnp.asarray(z), jnp.asarray(problem.low), jnp.asarray(problem.high)))


__all__ = ["AUX", "Problem", "build", "n_steps_for", "theta_of"]
