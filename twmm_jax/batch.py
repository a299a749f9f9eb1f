"""The batch edge: many parameter sets (and scenarios) at once under vmap, in chunks through one
compiled function, returning metrics only (large batches) or whole traces (small ones)."""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twmm_jax import cost, human, sim
from twmm_jax import robot as rb
from twmm_jax.control import params as P


class Evaluation(NamedTuple):
    """Metrics and loss of one rollout (batched: a leading axis on every leaf)."""

    metrics: cost.Metrics
    loss: jax.Array


def make_evaluate(
    robot: rb.Robot, n_steps: int, decimation: int = 10, weights: cost.LossWeights = cost.LossWeights(), **rollout_kw
) -> Callable[[P.Params, human.Scenario], Evaluation]:
    """A pure evaluate(params, scenario) -> Evaluation: a rollout reduced to its metrics and loss."""
    rollout = sim.make_rollout(robot, n_steps, decimation, **rollout_kw)
    dt = robot.dt * decimation

    def evaluate(params: P.Params, sc: human.Scenario) -> Evaluation:
        trace = rollout(params, sc)
        return Evaluation(metrics=cost.metrics(trace, dt), loss=cost.loss(trace, weights))

    return evaluate


# Over a scenario set: the worst case for the extremes, the mean for everything else.
_WORST = ("force_peak", "pitch_max", "fell", "diverged")


def aggregate(ev: Evaluation) -> Evaluation:
    """One Evaluation from a scenario axis (the leading one): max of the extremes and the flags,
    the mean of every other metric and of the loss."""
    metrics = cost.Metrics(**{
        name: (jnp.max if name in _WORST else jnp.mean)(getattr(ev.metrics, name), axis=0)
        for name in cost.Metrics._fields
    })
    return Evaluation(metrics=metrics, loss=jnp.mean(ev.loss, axis=0))


def make_set_evaluate(
    robot: rb.Robot, n_steps: int, decimation: int = 10, weights: cost.LossWeights = cost.LossWeights(), **rollout_kw
) -> Callable[[P.Params, human.Scenario], Evaluation]:
    """evaluate(params, scenarios): make_evaluate's over a stacked scenario set, then aggregate()."""
    one = make_evaluate(robot, n_steps, decimation, weights, **rollout_kw)

    def evaluate(params: P.Params, scenarios: human.Scenario) -> Evaluation:
        return aggregate(jax.vmap(one, in_axes=(None, 0))(params, scenarios))

    return evaluate


def _pad(tree, size: int):
    """Pad every leaf's leading axis to `size` by repeating its last row."""
    def pad(a):
        n = a.shape[0]
        if n == size:
            return a
        return jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)])
    return jax.tree.map(pad, tree)


def evaluate_batch(
    fn: Callable, params: P.Params, sc: human.Scenario, *, chunk_size: int = 1024, scenario_batched: bool = False,
    progress: Callable[[int, int], None] | None = None,
):
    """Evaluate a batch of Params (and optionally of scenarios) in chunks through one compiled vmap.

    Args:
      fn: an unbatched fn(params, scenario) -> pytree (make_evaluate's, or a rollout for traces).
      params: a batched Params (leading axis B on every field).
      sc: a Scenario, shared by all items, or batched like params if scenario_batched.
      chunk_size: items per compiled call; the last, short chunk is padded, not recompiled.
      progress: called with (done, total) after each chunk (outside jit).

    Returns:
      fn's output for every item, as numpy arrays with a leading axis B.
    """
    total = P.batch_size(params)
    if scenario_batched:
        sizes = {np.shape(leaf)[0] for leaf in jax.tree.leaves(sc)}
        if sizes != {total}:
            raise ValueError(f"scenario batch has leading sizes {sorted(sizes)}, the Params batch {total}")
    chunk_size = max(1, min(chunk_size, total))
    batched = jax.jit(jax.vmap(fn, in_axes=(0, 0 if scenario_batched else None)))
    outs = []
    for start in range(0, total, chunk_size):
        stop = min(start + chunk_size, total)
        p = _pad(jax.tree.map(lambda a: jnp.asarray(a)[start:stop], params), chunk_size)
        s = _pad(jax.tree.map(lambda a: jnp.asarray(a)[start:stop], sc), chunk_size) if scenario_batched else sc
        out = jax.tree.map(lambda a: np.asarray(a)[: stop - start], batched(p, s))
        outs.append(out)
        if progress is not None:
            progress(stop, total)
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)
