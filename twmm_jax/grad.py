"""Gradients of the scalar loss with respect to a named subset of Params, through the whole
closed-loop MJX rollout, over a scenario set: reverse mode (the default: jax.grad over a
checkpointed scan; needs the model's opt.iterations == 1) or forward mode (a jax.jvp per tuned
parameter, no memory per step).

    loss = grad.make_loss(robot, n_steps, names)                   # one scenario: (value, Evaluation)
    gradient = jax.jit(grad.make_gradient(loss, "reverse"))
    g = gradient(theta, base, scenarios)                           # scenarios: a stacked set (axis S)
    g = gradient(theta, base, scenarios, reference)                # with the guard's reference, one per scenario

The gradient of a set is the mean of its scenarios' gradients. A scenario whose gradient is not
finite (a diverged rollout, an overflow) is left out of that mean rather than poisoning it, and
counted (Gradient.dropped); `finite` is False only when no scenario is left.
This is the gradient the tuner runs (tune/problem.py composes it with its coordinates).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from twmm_jax import batch as B
from twmm_jax import cost, human, sim
from twmm_jax import robot as rb
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P

MODES = ("reverse", "forward")


class Gradient(NamedTuple):
    """Loss and its gradient over a scenario set, with respect to the tunable vector."""

    loss: jax.Array  # mean over the scenarios
    grad: jax.Array  # (n,) mean over the scenarios whose gradient is finite
    finite: jax.Array  # bool: at least one scenario's gradient is finite (grad is then finite)
    dropped: jax.Array  # int: scenarios left out of the mean for a non-finite gradient
    evaluation: B.Evaluation  # aggregated over the set (batch.aggregate)


def check_tunable(names: Sequence[str]) -> tuple[str, ...]:
    """The tunable subset, validated: an unknown or repeated name is a one-line error naming it."""
    names = tuple(names)
    for n in names:
        if n not in P.FIELDS:
            raise ValueError(f"unknown tunable parameter {n!r}; known: {', '.join(P.FIELDS)}")
    dup = [n for n in names if names.count(n) > 1]
    if dup:
        raise ValueError(f"tunable parameter {dup[0]!r} is named twice")
    if not names:
        raise ValueError("the tunable subset is empty")
    return names


def with_values(base: P.Params, names: Sequence[str], theta: jax.Array) -> P.Params:
    """base with the named fields replaced by theta's entries."""
    return base._replace(**{n: theta[i] for i, n in enumerate(names)})


def values_of(params: P.Params, names: Sequence[str]) -> jax.Array:
    """The named fields of params as a vector."""
    return jnp.stack([jnp.asarray(getattr(params, n), jnp.result_type(float)) for n in names])


def make_loss(
    robot: rb.Robot, n_steps: int, names: Sequence[str], *, decimation: int = sim.DECIMATION,
    weights: cost.LossWeights = cost.LossWeights(), design: ctl.Design = ctl.Design(), checkpoint: bool = True,
    truncate_every: int | None = None,
) -> Callable[[jax.Array, P.Params, human.Scenario], tuple[jax.Array, B.Evaluation]]:
    """loss(theta, base, scenario, reference=None) -> (loss, Evaluation) of one MJX rollout, the
    tunable fields set to theta (reference: the balance the loss's guard holds it under, cost.loss_terms)."""
    names = check_tunable(names)
    evaluate = B.make_evaluate(robot, n_steps, decimation, weights, engine="mjx", design=design,
                               checkpoint=checkpoint, truncate_every=truncate_every)

    def loss(theta: jax.Array, base: P.Params, sc: human.Scenario, reference=None) -> tuple[jax.Array, B.Evaluation]:
        ev = evaluate(with_values(base, names, theta), sc, None, reference)
        return ev.loss, ev

    return loss


def set_loss(loss: Callable) -> Callable[[jax.Array, P.Params, human.Scenario], jax.Array]:
    """The scalar mean of `loss` over a stacked scenario set (what make_gradient differentiates)."""
    def value(theta, base, scenarios, reference=None):
        losses, _ = jax.vmap(lambda sc, ref: loss(theta, base, *_with(sc, ref)))(scenarios, reference)
        return jnp.mean(losses)

    return value


def make_gradient(loss: Callable, mode: str = "reverse") -> Callable[[jax.Array, P.Params, human.Scenario], Gradient]:
    """gradient(theta, base, scenarios) -> Gradient, in reverse mode (jax.grad) or forward (a jvp
    per direction); each scenario is differentiated on its own and non-finite ones are dropped."""
    if mode not in MODES:
        raise ValueError(f"unknown gradient mode {mode!r}; known: {', '.join(MODES)}")

    def one(theta, base, sc, ref):
        f = lambda th: loss(th, base, *_with(sc, ref))  # noqa: E731
        if mode == "reverse":
            (value, ev), g = jax.value_and_grad(f, has_aux=True)(theta)
        else:
            basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
            (value, ev), (g, _) = jax.vmap(lambda v: jax.jvp(f, (theta,), (v,)), out_axes=(None, 0))(basis)
        return value, g, ev

    def gradient(theta, base, scenarios, reference=None) -> Gradient:
        values, grads, evs = jax.vmap(one, in_axes=(None, None, 0, 0))(theta, base, scenarios, reference)
        ok = jnp.all(jnp.isfinite(grads), axis=1) & jnp.isfinite(values)
        n_ok = jnp.sum(ok)
        g = jnp.sum(jnp.where(ok[:, None], grads, 0.0), axis=0) / jnp.maximum(n_ok, 1)
        return Gradient(loss=jnp.mean(values), grad=g, finite=n_ok > 0, dropped=jnp.sum(~ok), evaluation=B.aggregate(evs))

    return gradient


def combine(parts: Sequence[Gradient], sizes: Sequence[int]) -> Gradient:
    """One Gradient of a set from those of its parts (of `sizes` scenarios each; a set run in
    batches of different horizons): the loss the mean over all scenarios, the gradient the mean
    over all finite ones, the evaluation aggregated as batch.aggregate would over the whole set."""
    if len(parts) == 1:
        return parts[0]
    w = jnp.asarray(sizes, jnp.result_type(float)) / sum(sizes)
    ok = jnp.stack([n - p.dropped for p, n in zip(parts, sizes)]).astype(w.dtype)
    grad = sum(k * p.grad for k, p in zip(ok, parts)) / jnp.maximum(jnp.sum(ok), 1)
    return Gradient(loss=sum(wi * p.loss for wi, p in zip(w, parts)), grad=grad, finite=jnp.sum(ok) > 0,
                    dropped=sum(p.dropped for p in parts), evaluation=B.combine([p.evaluation for p in parts], sizes))


def _with(sc, ref) -> tuple:
    """A loss's scenario arguments: (sc,) without a reference (the loss's own default), else (sc, ref)."""
    return (sc,) if ref is None else (sc, ref)


__all__ = ["Gradient", "MODES", "check_tunable", "combine", "make_gradient", "make_loss", "set_loss", "values_of", "with_values"]
