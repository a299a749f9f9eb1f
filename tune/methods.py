"""The search methods over z: optax gradient descent from a population of starts (vmapped and
sharded over devices), two black-box baselines with the same rollout budget: CMA-ES (the `cma`
package) and uniform random search in the bounds, and a hybrid of CMA-ES with windowed gradient
steps on each generation's best candidate. Each advances one iteration at a time from a state
that pickles, so a run can stop and resume anywhere between iterations."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tune import config as C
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
    return t["popsize"] or C.cmaes_popsize(d)


def iterations_for(method: str, t: dict[str, Any], d: int, n_scenarios: int) -> int:
    """Iterations of a method: the configured ones (gradient), or as many as the rollout budget buys
    (cmaes: its generations, then tune.polish compass steps)."""
    if method == "gradient":
        return t["iterations"]
    return generations_for(method, t, d, n_scenarios) + (t["polish"] if method == "cmaes" else 0)


def generations_for(method: str, t: dict[str, Any], d: int, n_scenarios: int) -> int:
    """The population iterations (cmaes, random, hybrid) the rollout budget buys after cmaes'
    polish steps (2 d candidates each: CMAES.polish)."""
    budget = C.rollout_budget(t, n_scenarios)
    if method == "cmaes":
        budget -= C.polish_rollouts(t, d, n_scenarios)
    return max(1, budget // (population_size(method, t, d) * n_scenarios))


def compass(z: np.ndarray, step: float) -> np.ndarray:
    """The 2 d coordinate moves of z by +-step (rows: z - step e_0, z + step e_0, z - step e_1, ...)."""
    z = np.asarray(z, float)
    moves = np.repeat(np.eye(z.size), 2, axis=0) * np.tile([-step, step], z.size)[:, None]
    return z[None, :] + moves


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
        if self.sharding is not None and z.shape[0] % len(self.sharding.device_set) == 0:  # a polish step's 2 d may not split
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
    """pycma's CMA-ES for the budget's generations, then `tune.polish` compass steps from the best
    candidate it evaluated: each evaluates the 2 d coordinate moves of the incumbent by
    +-`tune.polish_step` (in z), moves to the best of them that stays up where it lowers the loss,
    and otherwise halves the step (off by default: as the CPU default's last rollouts, two steps
    bought what its last three generations buy; docs/tuning.md, "Seeds")."""

    name = "cmaes"

    def __init__(self, problem: Problem, t: dict[str, Any], sharding=None, cfg: dict[str, Any] | None = None):
        super().__init__(problem, t, sharding, cfg)
        self.generations = generations_for(self.name, t, problem.z0.size, problem.scenarios.size)

    def init(self, rng: np.random.Generator) -> dict[str, Any]:
        import cma

        es = cma.CMAEvolutionStrategy(self.problem.z0.tolist(), self.t["start_spread"] or 0.3,
                                      {"popsize": self.lam, "seed": int(rng.integers(1, 2**31 - 1)), "verbose": -9,
                                       "CMA_diagonal": self.t["covariance"] == "diagonal"})
        return {"es": es}

    def advance(self, state: dict[str, Any]):
        es = state["es"]
        if self.t["polish"] and es.countiter >= self.generations:
            return self.polish(state)
        z = np.asarray(es.ask())
        loss, aux, gnorm, finite = self.evaluate(z)
        es.tell(list(z), [float(v) if np.isfinite(v) else 1e30 for v in loss])
        return {"es": es}, z, loss, aux, gnorm, finite

    def polish(self, state: dict[str, Any]):
        """One compass step (the class's docstring); its incumbent, loss and step pickle in the state."""
        es, inc = state["es"], state.get("polish")
        if inc is None:  # the first: CMA-ES's best (its fallen or non-finite ones carry their loss, or 1e30)
            inc = {"z": np.asarray(es.result.xbest, float), "loss": float(es.result.fbest), "step": float(self.t["polish_step"])}
        z = compass(inc["z"], inc["step"])
        loss, aux, gnorm, finite = self.evaluate(z)
        kept = np.where(np.asarray(finite) & (np.asarray(aux["fell"]) < 0.5), loss, np.inf)
        j = int(np.argmin(kept))
        inc = ({"z": z[j], "loss": float(kept[j]), "step": inc["step"]} if kept[j] < inc["loss"]
               else {**inc, "step": inc["step"] / 2})
        return {"es": es, "polish": inc}, z, loss, aux, gnorm, finite


class WindowedStep(NamedTuple):
    """What the hybrid's refinement of one candidate found (its last gradient's)."""

    z: np.ndarray  # the candidate after the optimiser's steps
    loss: float  # the whole task's loss at the last point differentiated (windows' rows)
    grad: np.ndarray  # its windowed gradient in z
    finite: bool  # some window of some scenario was kept: grad is finite
    windows: int  # windows differentiated (scenarios x windows)
    dropped: int  # of them left out (fallen, before a fall, not finite, or exploded)
    exploded: int = 0  # of the dropped, those past tune.window_outlier times the kept windows' median norm


class WindowedGradient(NamedTuple):
    """The hybrid's windowed gradient of a problem's training loss (windowed_gradient)."""

    at: Callable  # (z, starts=None) -> (loss, grad, finite, windows, dropped, exploded); starts: generation's `take`
    generation: Callable  # (z batch) -> (loss, aux, starts): the forward's (loss, aux) and every window's start
    take: Callable  # (starts, i) -> candidate i's starts, for `at`


def windows_identity(cfg: dict[str, Any], problem: Problem, robot, n_steps: int, rows: int) -> dict[str, Any]:
    """What windowed_gradient's programs close over, for their traced programs kept on disk
    (twmm_jax.exported): the robot's model, the loss's weights, the controller's design, the tuned
    names and their bounds (the transform), the bucket's steps and the window's rows. Not the rest
    of the configuration: a run of another seed, budget or time limit reads the same programs."""
    from twmm_jax import exported as X

    return {"model": X.model_digest(robot.mj_model), "weights": cfg["weights"], "controller": cfg["controller"],
            "names": list(problem.names), "low": np.asarray(problem.low, float).tolist(),
            "high": np.asarray(problem.high, float).tolist(), "n_steps": n_steps, "rows": rows,
            "outlier": float(cfg["tune"].get("window_outlier", 0.0))}


def windowed_gradient(problem: Problem, cfg: dict[str, Any], robot=None) -> WindowedGradient:
    """The windowed gradient (twmm_jax.windows) of the problem's loss over its training set in
    windows of tune.window s, on MJX, each length bucket's scenarios in one jitted program; the
    gradient the mean over the scenarios with a kept window (as grad.combine takes it over buckets).
    Its windows start where a forward of the same candidate reached: `at`'s own, or a
    generation's (`generation`: the black-box forward's loss and record on MJX, with every
    candidate's window starts, of which `take` picks one)."""
    from twmm_jax import batch as B
    from twmm_jax import cost, precision, sim
    from twmm_jax import exported as X
    from twmm_jax import robot as rb
    from twmm_jax import windows as W
    from twmm_jax.control import controller as ctl

    robot = robot or rb.load()
    t = cfg["tune"]
    rows = max(1, round(t["window"] / (robot.dt * sim.DECIMATION)))
    transform = lambda z: PR.to_theta(problem, z)  # noqa: E731
    parts = []
    for idx, n_steps in problem.buckets:
        win = W.make(robot, n_steps, min(rows * sim.DECIMATION, n_steps), problem.names,
                     weights=cost.LossWeights(**cfg["weights"]), design=ctl.Design(**cfg["controller"]), transform=transform,
                     outlier=float(t.get("window_outlier", 0.0)))
        built = windows_identity(cfg, problem, robot, n_steps, rows)
        keep = lambda fn, name: X.jit(fn, name, built, precision.exported_dir())  # noqa: E731
        many = keep(jax.vmap(win.evaluate, in_axes=(0, None, None, None)), "windows_generation")
        parts.append((np.asarray(idx), keep(win.forward, "windows_forward"), keep(win.gradient, "windows_gradient"), many))
    scenarios, reference = problem.scenarios.scenarios, problem.reference
    whole = len(parts) == 1
    aggregate = jax.jit(jax.vmap(B.aggregate))

    def part(tree, idx):
        return tree if tree is None or whole else jax.tree.map(lambda a: jnp.asarray(a)[idx], tree)

    def at(z: np.ndarray, starts=None):
        zj = jnp.asarray(z, jnp.result_type(float))
        grads, oks, losses, sizes, windows, dropped, exploded = [], [], [], [], 0, 0, 0
        for b, (idx, forward, gradient, _) in enumerate(parts):
            sc = part(scenarios, idx)
            start = forward(zj, problem.base, sc) if starts is None else starts[b]
            g = jax.device_get(gradient(zj, problem.base, sc, start, part(reference, idx)))
            ok = int(np.sum(np.any(np.asarray(g.window_kept), axis=1)))  # scenarios in the bucket's mean
            grads.append(ok * np.asarray(g.grad))
            oks.append(ok)
            losses.append(len(idx) * float(g.loss))
            sizes.append(len(idx))
            windows, dropped, exploded = windows + int(g.windows), dropped + int(g.dropped), exploded + int(g.exploded)
        grad = np.sum(grads, axis=0) / max(sum(oks), 1)
        return sum(losses) / sum(sizes), grad, sum(oks) > 0, windows, dropped, exploded

    def generation(z: np.ndarray):
        zj = jnp.asarray(z, jnp.result_type(float))
        starts, evs = zip(*[many(zj, problem.base, part(scenarios, idx), part(reference, idx))
                            for idx, _, _, many in parts])
        ev = jax.device_get(aggregate(PR.in_set_order(jax.device_get(evs), problem.buckets)))
        return np.asarray(ev.loss), {**PR.record(ev), "dropped": np.zeros(np.shape(ev.loss), np.int32)}, list(starts)

    def take(starts, i: int):
        return [jax.tree.map(lambda a: a[i], s) for s in starts]

    return WindowedGradient(at, generation, take)


class Hybrid(CMAES):
    """CMA-ES whose every generation also sends its best candidate down the windowed gradient:
    `refine_steps` steps of the configured optax optimiser (from a fresh state, the learning rate
    constant, global-norm clipped) along twmm_jax.windows' gradient of the training set in windows
    of `tune.window` s (its norm taken in float64; with tune.window_outlier, without the windows whose
    norm passes that many times the kept windows' median), and injects the result into the next generation
    (pycma's `inject`), where CMA-ES evaluates and ranks it with the others; with
    `tune.step_multiples`, the candidates along that move at each multiple of it (a line search the
    next generation's rollouts run; the history's `injected` column holds each one's multiple).
    The first step's windows start from the states the generation's own rollouts reached, where
    the generation runs on MJX in one process (tune.engine mjx, one stream, one device: the forward
    records every candidate's window starts, WindowedGradient.generation); elsewhere, and for later
    steps, from a forward of the candidate's own (MJX). The gradient's cost is not in the rollout budget: compare it with CMA-ES alone at
    the same wall-clock (the history's elapsed_s)."""

    name = "hybrid"

    def __init__(self, problem: Problem, t: dict[str, Any], sharding=None, cfg: dict[str, Any] | None = None):
        if cfg is None:
            raise ValueError("the hybrid method needs the run's configuration (cfg=) for its windowed gradient")
        super().__init__(problem, t, sharding, cfg)
        self.windowed = windowed_gradient(problem, cfg)
        self.opt = getattr(optax, t["optimizer"])(t["learning_rate"])  # after clipped(): its norm in float64
        self.multiples = np.asarray(t["step_multiples"], float)
        if len(self.multiples) >= self.lam:
            raise ValueError(f"tune.step_multiples injects {len(self.multiples)} candidates into generations of "
                             f"{self.lam}: give fewer multiples than candidates")
        self.shares_forward = problem.engine == "mjx" and self.streams == 1 and sharding is None
        self.starts = None  # the last generation's window starts (shares_forward)

    def evaluate(self, z: np.ndarray):
        if not self.shares_forward:
            return super().evaluate(z)
        loss, aux, self.starts = self.windowed.generation(z)
        return loss, aux, np.full(z.shape[0], np.nan), np.isfinite(loss)

    def refine(self, z: np.ndarray, starts=None) -> WindowedStep:
        """z after refine_steps optimiser steps along the windowed gradient, stopping at the first
        gradient no window gives finitely; with what the last finite gradient found (or, where the
        first is not finite, that one: `finite` False and z unchanged). starts: the window starts
        of z's rollouts (WindowedGradient.take), for the first step; None: its own forward."""
        zj = jnp.asarray(z, jnp.result_type(float))
        opt_state = self.opt.init(zj)
        found = None
        for _ in range(self.t["refine_steps"]):
            loss, grad, finite, windows, dropped, exploded = self.windowed.at(np.asarray(zj), starts)
            starts = None  # a step moved z: its windows start where its own forward reaches
            if not finite:
                found = found or (loss, grad, False, windows, dropped, exploded)
                break
            found = (loss, grad, True, windows, dropped, exploded)
            updates, opt_state = self.opt.update(jnp.asarray(clipped(grad, self.t["clip_norm"]), zj.dtype), opt_state, zj)
            zj = optax.apply_updates(zj, updates)
        return WindowedStep(np.asarray(zj), *found)

    def advance(self, state: dict[str, Any]):
        es = state["es"]
        z = np.asarray(es.ask())
        injected = injected_among(z, state.get("injected"), state.get("multiples"))
        loss, aux, gnorm, finite = self.evaluate(z)
        es.tell(list(z), [float(v) if np.isfinite(v) else 1e30 for v in loss])
        aux = {**aux, "dropped": np.array(aux["dropped"]), "windows": np.zeros(len(z), np.int32),
               "exploded": np.zeros(len(z), np.int32), "injected": injected}
        gnorm = np.array(gnorm)
        nxt = None
        if np.isfinite(loss).any():
            best = int(np.nanargmin(np.where(np.isfinite(loss), loss, np.inf)))
            step = self.refine(z[best], self.windowed.take(self.starts, best) if self.starts is not None else None)
            gnorm[best] = norm64(step.grad) if step.finite else np.inf
            aux["windows"][best], aux["dropped"][best], aux["exploded"][best] = step.windows, step.dropped, step.exploded
            if step.finite:
                nxt = along(z[best], step.z, self.multiples)
                es.inject(list(nxt), force=True)  # candidates of the next generation, as they are
        return {"es": es, "injected": nxt, "multiples": self.multiples}, z, loss, aux, gnorm, finite


def along(z: np.ndarray, stepped: np.ndarray, multiples: np.ndarray) -> np.ndarray:
    """(len(multiples), d): z moved by each multiple of the move to `stepped` (1: stepped itself)."""
    z, stepped = np.asarray(z, float), np.asarray(stepped, float)
    return z + np.asarray(multiples, float)[:, None] * (stepped - z)


def norm64(g: np.ndarray) -> float:
    """g's Euclidean norm in float64: a float32 gradient of finite entries can have a norm float32
    cannot hold (entries past 1e19), which optax's clipping in float32 turned into a zero step."""
    return float(np.linalg.norm(np.asarray(g, np.float64)))


def clipped(g: np.ndarray, max_norm: float) -> np.ndarray:
    """g scaled to max_norm where its norm (norm64) is larger: optax.clip_by_global_norm's rule."""
    g64 = np.asarray(g, np.float64)
    n = norm64(g64)
    return g64 if n <= max_norm else g64 * (max_norm / n)


def injected_among(z: np.ndarray, injected, multiples=None) -> np.ndarray:
    """(len(z),) the step's multiple at each candidate of the generation z that the previous
    generation injected (`injected`: (k, d) or (d,), `multiples` beside it, 1 each if None), 0.0
    elsewhere (everywhere where none was injected)."""
    mark = np.zeros(len(z))
    if injected is None:
        return mark
    injected = np.atleast_2d(np.asarray(injected, float))
    multiples = np.ones(len(injected)) if multiples is None else np.asarray(multiples, float)
    for x, m in zip(injected, multiples):
        i = int(np.argmin(np.abs(z - x).max(axis=1)))
        if np.abs(z[i] - x).max() <= 1e-9 * max(1.0, float(np.abs(x).max())):
            mark[i] = m
    return mark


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


METHODS = {"gradient": Gradient, "cmaes": CMAES, "random": Random, "hybrid": Hybrid}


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


__all__ = ["CMAES", "Gradient", "Hybrid", "METHODS", "Random", "WindowedGradient", "WindowedStep", "along", "clipped", "compass",
           "forward_recipe", "generations_for", "injected_among", "iterations_for", "make_optimizer", "norm64", "population_size", "rows", "windowed_gradient", "windows_identity"]
