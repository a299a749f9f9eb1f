"""Gradients of the scalar loss with respect to a named subset of Params, through the whole
closed-loop rollout, in forward mode (jax.jacfwd: no per-step memory) or reverse mode
(jax.grad over a checkpointed scan; needs the model's opt.iterations == 1)."""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from twmm_jax import cost, human, sim
from twmm_jax import robot as rb
from twmm_jax.control import params as P

MODES = ("forward", "reverse")


class Gradient(NamedTuple):
    """Loss and its gradient with respect to the tunable fields, in their order."""

    loss: jax.Array
    grad: jax.Array  # (n_tunable,)
    finite: jax.Array  # bool: every entry of grad is finite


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
    robot: rb.Robot, n_steps: int, names: Sequence[str], *, decimation: int = 10,
    weights: cost.LossWeights = cost.LossWeights(), checkpoint: bool = True, truncate_every: int | None = None,
) -> Callable[[jax.Array, P.Params, human.Scenario], jax.Array]:
    """loss(theta, base, scenario): the scalar loss of a rollout with the tunable fields set to theta."""
    names = check_tunable(names)
    rollout = sim.make_rollout(robot, n_steps, decimation, checkpoint=checkpoint, truncate_every=truncate_every)

    def loss(theta: jax.Array, base: P.Params, sc: human.Scenario) -> jax.Array:
        return cost.loss(rollout(with_values(base, names, theta), sc), weights)

    return loss


def make_gradient(loss: Callable, mode: str = "forward") -> Callable[[jax.Array, P.Params, human.Scenario], Gradient]:
    """gradient(theta, base, scenario) -> Gradient, in forward (jvp per direction) or reverse mode."""
    if mode not in MODES:
        raise ValueError(f"unknown gradient mode {mode!r}; known: {', '.join(MODES)}")

    def gradient(theta, base, sc) -> Gradient:
        if mode == "reverse":
            value, g = jax.value_and_grad(loss)(theta, base, sc)
        else:
            f = lambda th: loss(th, base, sc)  # noqa: E731
            basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
            value, g = jax.vmap(lambda v: jax.jvp(f, (theta,), (v,)), out_axes=(None, 0))(basis)
        return Gradient(loss=value, grad=g, finite=jnp.all(jnp.isfinite(g)) & jnp.isfinite(value))

    return gradient


def clip_by_global_norm(g: jax.Array, max_norm: float) -> jax.Array:
    """Scale g down to a global norm of at most max_norm (optax.clip_by_global_norm's rule)."""
    norm = jnp.sqrt(jnp.sum(g * g))
    return g * jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-30))


def report_non_finite(names: Sequence[str], thetas: np.ndarray, grads: np.ndarray) -> list[str]:
    """One line per parameter set whose gradient has a NaN or inf, naming its values."""
    lines = []
    bad = ~np.all(np.isfinite(grads), axis=-1)
    for i in np.flatnonzero(bad):
        values = ", ".join(f"{n}={v:.6g}" for n, v in zip(names, thetas[i]))
        lines.append(f"non-finite gradient for parameter set {i}: {values}")
    return lines
