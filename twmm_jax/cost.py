"""Metrics of a rollout's Trace (the human's burden, the robot's stability, the configuration
reached, tracking) and one scalar loss, smooth where a gradient must pass."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from twmm_jax.sim import FALL_PITCH, Trace


class Metrics(NamedTuple):
    """Scalar summaries of one rollout (each a 0-d array; batched under vmap)."""

    force_rms: jax.Array  # RMS |F_hum| (horizontal), N: the human's burden
    force_peak: jax.Array  # max |F_hum|, N
    human_work: jax.Array  # integral of |F_hum . v_obj| dt, J
    pitch_rms: jax.Array  # RMS |q0|, rad
    pitch_max: jax.Array  # max |q0|, rad
    pitch_rate_rms: jax.Array  # RMS q0', rad/s
    fell: jax.Array  # 1.0 if the robot fell or diverged, else 0.0
    diverged: jax.Array  # 1.0 if the simulation produced a NaN or inf (then fell is 1.0 too)
    v_end: jax.Array  # V (33) at the end of the hold
    v_moving: jax.Array  # the largest V while the object moved faster than v_a (k > 0)
    phi_change: jax.Array  # heading at the end less the heading at the start, rad
    tracking_rms: jax.Array  # RMS distance of the object from the human's desired point, m


class LossWeights(NamedTuple):
    """Weights and scales of the scalar loss (each term is dimensionless: a value over its scale)."""

    burden: float = 1.0  # on force_rms / force_scale
    stability: float = 1.0  # on pitch_rms / pitch_scale
    configuration: float = 1.0  # on v_end / v_moving: reconfigure after the stop
    fall: float = 10.0  # on the smooth excess of |q0| over the fall margin
    force_scale: float = 5.0  # N
    pitch_scale: float = 0.5  # rad
    fall_margin: float = 0.8 * FALL_PITCH  # rad: the pitch penalty starts here
    fall_softness: float = 0.05  # rad
    v_softness: float = 0.002  # m: resolution of the smooth maximum of V (the moving value)


def metrics(trace: Trace, dt: float) -> Metrics:
    """Metrics of one trace; `dt` is the time between its rows, s."""
    f = trace.f_hum[:, :2]
    f_norm2 = jnp.sum(f * f, axis=1)
    f_norm = _safe_sqrt(f_norm2)
    q0 = trace.q0
    moving = trace.k > 0.0
    return Metrics(
        force_rms=_safe_sqrt(jnp.mean(f_norm2)),
        force_peak=jnp.max(f_norm),
        human_work=jnp.sum(jnp.abs(jnp.sum(trace.f_hum * trace.obj_vel, axis=1))) * dt,
        pitch_rms=_safe_sqrt(jnp.mean(q0 * q0)),
        pitch_max=jnp.max(jnp.abs(q0)),
        pitch_rate_rms=_safe_sqrt(jnp.mean(trace.q0_dot**2)),
        fell=trace.fallen[-1].astype(q0.dtype),
        diverged=trace.diverged[-1].astype(q0.dtype),
        v_end=trace.manipulability[-1],
        v_moving=jnp.max(jnp.where(moving, trace.manipulability, 0.0)),
        phi_change=trace.phi[-1] - trace.phi[0],
        tracking_rms=_safe_sqrt(jnp.mean(jnp.sum((trace.obj_pos[:, :2] - trace.obj_des) ** 2, axis=1))),
    )


def loss_terms(trace: Trace, weights: LossWeights = LossWeights()) -> dict[str, jax.Array]:
    """The loss's terms, each smooth in the trace (no hard max where a gradient must pass)."""
    f = trace.f_hum[:, :2]
    burden = _safe_sqrt(jnp.mean(jnp.sum(f * f, axis=1))) / weights.force_scale
    stability = _safe_sqrt(jnp.mean(trace.q0**2)) / weights.pitch_scale
    v_ref = _smooth_max(trace.manipulability, 1.0 / weights.v_softness)
    configuration = trace.manipulability[-1] / v_ref
    excess = jax.nn.softplus((jnp.abs(trace.q0) - weights.fall_margin) / weights.fall_softness)
    fall = jnp.mean(excess) + trace.fallen[-1].astype(trace.q0.dtype)  # the flag: a constant penalty
    return {"burden": burden, "stability": stability, "configuration": configuration, "fall": fall}


def loss(trace: Trace, weights: LossWeights = LossWeights()) -> jax.Array:
    """The scalar loss: weighted burden + stability + configuration + fall terms."""
    t = loss_terms(trace, weights)
    return (
        weights.burden * t["burden"] + weights.stability * t["stability"]
        + weights.configuration * t["configuration"] + weights.fall * t["fall"]
    )


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt with a finite gradient at 0."""
    safe = jnp.where(x > 0, x, 1.0)
    return jnp.where(x > 0, jnp.sqrt(safe), 0.0)


def _smooth_max(x: jax.Array, sharpness: jax.Array) -> jax.Array:
    """A smooth maximum (log-sum-exp at `sharpness`), >= max(x) - log(n) / sharpness."""
    return jax.nn.logsumexp(sharpness * x) / sharpness


__all__ = ["LossWeights", "Metrics", "loss", "loss_terms", "metrics"]
