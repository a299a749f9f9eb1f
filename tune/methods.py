"""The search methods over z: optax gradient descent from a population of starts (vmapped and
sharded over devices), and two black-box baselines with the same rollout budget: CMA-ES (the
`cma` package) and uniform random search in the bounds. Each advances one iteration at a time
from a state that pickles, so a run can stop and resume anywhere between iterations."""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tune import problem as PR
from tune.problem import Problem


def make_optimizer(t: dict[str, Any]) -> optax.GradientTransformation:
    """The configured optax optimiser, after global-norm clipping, on a constant or cosine schedule
    (5 % linear warm-up from a tenth, then cosine decay to a tenth)."""
    lr = t["learning_rate"]
    if t["schedule"] == "cosine":
        warmup = max(1, t["iterations"] // 20)
        lr = optax.warmup_cosine_decay_schedule(lr / 10, lr, warmup, max(t["iterations"], warmup + 1), end_value=lr / 10)
    return optax.chain(optax.clip_by_global_norm(t["clip_norm"]), getattr(optax, t["optimizer"])(lr))


def population_size(method: str, t: dict[str, Any], d: int) -> int:
    """Candidates per iteration: the starts (gradient), or `popsize` (cmaes, random; 0: CMA-ES's
    default 4 + 3 ln d)."""
    if method == "gradient":
        return t["starts"]
    return t["popsize"] or 4 + int(3 * math.log(d))


def iterations_for(method: str, t: dict[str, Any], d: int, n_scenarios: int) -> int:
    """Iterations of a method: the configured ones (gradient), or as many as the rollout budget buys."""
    if method == "gradient":
        return t["iterations"]
    budget = t["budget"] or t["iterations"] * t["starts"] * n_scenarios
    return max(1, budget // (population_size(method, t, d) * n_scenarios))


def step_fn(problem: Problem, opt: optax.GradientTransformation):
    """One optimiser step of one start over a stacked scenario set: the problem's gradient
    (twmm_jax.grad over the set), then the update; a gradient that no scenario gives finitely skips
    the update. Vmap it over starts with the set and its reference unbatched: in_axes=(0, 0, None, None)."""

    def step(z, opt_state, scenarios, reference):
        g = problem.gradient(z, scenarios, reference)
        grad = jnp.where(g.finite, g.grad, 0.0)
        updates, new_state = opt.update(grad, opt_state, z)
        new_state = jax.tree.map(lambda a, b: jnp.where(g.finite, a, b), new_state, opt_state)
        aux = {**PR.record(g.evaluation), "dropped": g.dropped}
        return jnp.where(g.finite, optax.apply_updates(z, updates), z), new_state, g.loss, aux, jnp.linalg.norm(grad), g.finite

    return step


class Gradient:
    """optax over a population of starts; one jitted, vmapped step (loss, aux, gradient, update)."""

    def __init__(self, problem: Problem, t: dict[str, Any], sharding=None, cfg: dict[str, Any] | None = None):
        self.opt = make_optimizer(t)
        self.t = t
        self.sharding = sharding
        self.step = jax.jit(jax.vmap(step_fn(problem, self.opt), in_axes=(0, 0, None, None)))
        self.problem = problem

    def init(self, rng: np.random.Generator) -> dict[str, Any]:
        p, d = self.t["starts"], self.problem.z0.size
        z = self.problem.z0[None, :] + self.t["start_spread"] * rng.normal(size=(p, d))
        z[0] = self.problem.z0  # start 0 is the base itself
        z = jnp.asarray(z, jnp.result_type(float))
        return {"z": z, "opt_state": jax.vmap(self.opt.init)(z)}

    def advance(self, state: dict[str, Any]):
        z, opt_state = state["z"], state["opt_state"]
        if self.sharding is not None:
            z, opt_state = jax.device_put((z, opt_state), self.sharding)
        result = self.step(z, opt_state, self.problem.scenarios.scenarios, self.problem.reference)
        new_z, new_opt, loss, aux, gnorm, finite = jax.device_get(result)
        evaluated = np.asarray(jax.device_get(z))
        return {"z": np.asarray(new_z), "opt_state": new_opt}, evaluated, loss, aux, gnorm, finite


class _BlackBox:
    """Shared by the baselines: a jitted, vmapped forward loss over a fixed-size candidate batch,
    on a CPU optionally in `tune.streams` processes at once (twmm_jax.streams)."""

    def __init__(self, problem: Problem, t: dict[str, Any], sharding=None, cfg: dict[str, Any] | None = None):
        self.problem = problem
        self.t = t
        self.sharding = sharding
        self.lam = population_size(self.name, t, problem.z0.size)
        self.streams = t["streams"]
        if self.streams > 1:  # each stream a process of its own (0-11 % on the 2-vCPU machine: NOTES 8)
            from twmm_jax import streams as ST

            if jax.default_backend() != "cpu":
                raise ValueError(f"tune.streams = {self.streams} runs forward rollouts in several processes on a CPU; "
                                 f"this run is on {jax.default_backend()}: leave it 1")
            if cfg is None:
                raise ValueError("forward rollouts in several streams need the run's configuration (cfg=)")
            self.fwd = ST.Streams(forward_recipe, (cfg,), self.streams)
        else:
            self.fwd = _forward(problem)

    def evaluate(self, z: np.ndarray):
        zj = jnp.asarray(z, jnp.result_type(float))
        if self.sharding is not None:
            zj = jax.device_put(zj, self.sharding)
        loss, aux = self.fwd(zj, self.problem.scenarios.scenarios, self.problem.reference)
        finite = np.isfinite(loss)
        return loss, aux, np.full(z.shape[0], np.nan), finite


def forward_recipe(cfg: dict[str, Any]):
    """The black-box methods' forward (z batch, scenarios, reference) -> (loss, aux) of a resolved
    configuration, built anew (in each of twmm_jax.streams' processes)."""
    from twmm_jax import robot as rb

    return _forward(PR.build(cfg, rb.load(), with_reference=False))  # the reference: an argument


def _forward(problem: Problem):
    """The forward (z batch, scenarios, reference) -> (loss, aux) of a problem in numpy: the loss
    over the set and what the history records, for each candidate (problem.evaluate_batch, the
    problem's engine)."""
    def forward(z, scenarios, reference):
        ev = jax.device_get(problem.evaluate_batch(z, scenarios, reference))
        return np.asarray(ev.loss), {**PR.record(ev), "dropped": np.zeros(np.shape(ev.loss), np.int32)}

    return forward


class CMAES(_BlackBox):
    name = "cmaes"

    def init(self, rng: np.random.Generator) -> dict[str, Any]:
        import cma

        es = cma.CMAEvolutionStrategy(self.problem.z0.tolist(), self.t["start_spread"] or 0.3,
                                      {"popsize": self.lam, "seed": int(rng.integers(1, 2**31 - 1)), "verbose": -9})
        return {"es": es}

    def advance(self, state: dict[str, Any]):
        es = state["es"]
        z = np.asarray(es.ask())
        loss, aux, gnorm, finite = self.evaluate(z)
        es.tell(list(z), [float(v) if np.isfinite(v) else 1e30 for v in loss])
        return {"es": es}, z, loss, aux, gnorm, finite


class Random(_BlackBox):
    name = "random"

    def init(self, rng: np.random.Generator) -> dict[str, Any]:
        return {"rng": rng.bit_generator.state}

    def advance(self, state: dict[str, Any]):
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        u = rng.uniform(1e-6, 1 - 1e-6, size=(self.lam, self.problem.z0.size))  # uniform on the log-scale box
        z = np.log(u) - np.log1p(-u)
        loss, aux, gnorm, finite = self.evaluate(z)
        return {"rng": rng.bit_generator.state}, z, loss, aux, gnorm, finite


METHODS = {"gradient": Gradient, "cmaes": CMAES, "random": Random}


def rows(method: str, iteration: int, problem: Problem, z, loss, aux, gnorm, finite, elapsed: float,
         iter_s: float, rollouts: int) -> list[dict[str, Any]]:
    """History rows of one iteration: one per candidate (start)."""
    from tune.problem import theta_of

    theta = theta_of(problem, np.asarray(z))
    out = []
    for i in range(theta.shape[0]):
        r = {"method": method, "iteration": iteration, "start": i}
        r.update({n: float(theta[i, j]) for j, n in enumerate(problem.names)})
        r["loss"] = float(loss[i])
        r.update({k: float(np.asarray(v)[i]) for k, v in aux.items()})
        r.update({"grad_norm": float(gnorm[i]), "finite": bool(finite[i]), "iter_s": iter_s, "elapsed_s": elapsed,
                  "rollouts": rollouts})
        out.append(r)
    return out


__all__ = ["CMAES", "Gradient", "METHODS", "Random", "forward_recipe", "iterations_for", "make_optimizer",
           "population_size", "rows"]
