"""Disturbance observer (DOB) and reaction torque observer (RTOB), discrete, one robot.

Both are first-order low-pass filters in the pseudo-derivative form (no numerical derivative of
the rate): with u = tau + g J_n q', the filter y' = g (u - y) gives
tau_dis_hat = y - g J_n q' = g / (s + g) (tau - J_n q''). Discretised exactly for a zero-order
hold over dt, so any cut-off g is stable.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from twmm_jax import kinematics as K


def lowpass(y: jax.Array, u: jax.Array, gain: jax.Array, dt: float) -> jax.Array:
    """One exact ZOH step of y' = gain (u - y)."""
    a = jnp.exp(-gain * dt)
    return a * y + (1.0 - a) * u


def dob_update(
    y: jax.Array, tau: jax.Array, rate: jax.Array, inertia: jax.Array, gain: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array]:
    """DOB: filter state and estimate tau_dis_hat = LPF(tau - J_n q'') per joint.

    Args:
      y: filter state (per joint).
      tau: torque applied over the last step (after saturation), N m.
      rate: joint rate now, rad/s.
      inertia: nominal inertia J_n, kg m^2.
      gain: cut-off g_DOB, rad/s.
      dt: control period, s.

    Returns:
      (new state, tau_dis_hat).
    """
    y = lowpass(y, tau + gain * inertia * rate, gain, dt)
    return y, y - gain * inertia * rate


def dob_torque(qdd_ref: jax.Array, inertia: jax.Array, tau_dis: jax.Array) -> jax.Array:
    """tau_ref = J_n q''_ref + tau_dis_hat: the acceleration controller's torque (Section III)."""
    return inertia * qdd_ref + tau_dis


def rtob_update(
    y: jax.Array,
    tau: jax.Array,
    momentum: jax.Array,
    model_torque: jax.Array,
    gain: jax.Array,
    dt: float,
) -> tuple[jax.Array, jax.Array]:
    """RTOB: the reaction (external) torque LPF(tau - M q'' - tau_model) of the arm's joints.

    momentum: M_rows q', the arm joints' rows of the robot's inertia times every rate (the
    platform's travel, the body's pitch, all arm joints): the inertial coupling the observer must
    not mistake for the human. `model_torque` is the rest the model explains (the links' gravity);
    what remains is the reaction of the environment, i.e. the human's force through the object.
    Returns (new state, tau_reac_hat), tau_reac_hat the torque the joints exert against the load.
    """
    y = lowpass(y, tau - model_torque + gain * momentum, gain, dt)
    return y, y - gain * momentum


def wrench_from_torques(jac: jax.Array, tau_reac: jax.Array) -> jax.Array:
    """External wrench at the control point from joint reaction torques: w = -(J^T)^-1 tau_reac.

    `jac` (4, 4) maps q1'..q4' to [x_3rd' (3), the pitch rate of the 3rd link]: the handled object
    hangs beyond the control point on the passive joints 5 and 6, so the human's force reaches
    the control point as a force and a moment about the arm's pitch axis; four joint torques
    determine exactly these four numbers. tau_reac = -J^T w holds the load.
    """
    return -K.solve_small(jac.T, tau_reac)
