"""The tuned coordinates: each parameter theta in [low, high] is a free real z through a sigmoid
on the log scale,

    log theta = log low + (log high - log low) * sigmoid(z),

so every z is a valid parameter (no projection), equal steps in z are equal ratios near the
middle of the range, and the gradient fades smoothly at the bounds. z = 0 is the geometric middle.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def to_params(z: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """theta(z), elementwise."""
    log_lo, log_hi = jnp.log(low), jnp.log(high)
    theta = jnp.exp(log_lo + (log_hi - log_lo) * jax.nn.sigmoid(z))
    return jnp.clip(theta, low, high)  # exp(log) can round one ulp past an end


def start_theta(theta: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Where a search starts: the base's value, or the geometric middle of the bounds (z = 0) where
    the base leaves a term off (0: params.OFF_TERM_RANGES), which no z reaches."""
    theta, low, high = (np.asarray(a, float) for a in (theta, low, high))
    return np.where(theta == 0.0, np.sqrt(low * high), theta)


def to_z(theta: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """z(theta), the inverse (numpy; theta strictly inside its bounds)."""
    theta, low, high = (np.asarray(a, float) for a in (theta, low, high))
    u = (np.log(theta) - np.log(low)) / (np.log(high) - np.log(low))
    if np.any(u <= 0) or np.any(u >= 1):
        raise ValueError("a start value lies on or outside its bounds")
    return np.log(u) - np.log1p(-u)


__all__ = ["start_theta", "to_params", "to_z"]
