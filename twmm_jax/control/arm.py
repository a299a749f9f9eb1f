"""Control of the manipulator (III-A): impedance control of the control point and null-space
posture control of the 3rd link, resolved through the weighted pseudo-inverse."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from twmm_jax import kinematics as K
from twmm_jax.control.params import Params


class ArmReference(NamedTuple):
    """The arm's acceleration references and what they were made from."""

    qdd_ref: jax.Array  # (4,) q1''..q4'' references, rad/s^2
    qdd_m: jax.Array  # (5,) the full solution over q_m = [q0..q4] of eq. (7)
    x: jax.Array  # (3,) control point in Sigma_R, m
    x_dot: jax.Array  # (3,)
    xdd_ref: jax.Array  # (3,) eq. (22)
    theta_3rd: jax.Array  # posture of the 3rd link, eq. (24), rad


def impedance_acceleration(params: Params, f_hat: jax.Array, x: jax.Array, x_dot: jax.Array) -> jax.Array:
    """x''_ref = Me^-1 (F_hat - De x' - Ke x), eq. (22); x is the displacement from the rest point."""
    return (f_hat - params.imp_d * x_dot - params.imp_k * x) / params.imp_m


def posture_acceleration(params: Params, theta: jax.Array, theta_dot: jax.Array) -> jax.Array:
    """q4''_null = Kp (0 - theta_3rd) + Kv (0 - theta_3rd'), eq. (23)."""
    return params.posture_kp * (0.0 - theta) + params.posture_kv * (0.0 - theta_dot)


def reference(
    geom: K.Geometry, params: Params, q: jax.Array, q_dot: jax.Array, f_hat: jax.Array, x_rest: jax.Array
) -> ArmReference:
    """Joint acceleration references of q1..q4, eqs. (7), (8), (21)-(24).

    Args:
      geom: robot geometry.
      params: controller parameters.
      q, q_dot: (7,) chain angles and rates [q0..q6] (q0 from the IMU, the rest encoders); q may be
        their kinematics.Chain.
      f_hat: (3,) estimated human force at the control point in Sigma_R (RTOB), N.
      x_rest: (3,) rest point of the control point in Sigma_R, m.
    """
    c = K.chain(geom, q)
    q = c.q
    jac = K.jacobian_m(geom, c)
    x = K.control_point(geom, c)
    x_dot = K.matvec(jac, q_dot[:5])
    xdd_ref = impedance_acceleration(params, f_hat, x - x_rest, x_dot)
    theta = q[0] + q[2] + q[3] + q[4]  # eq. (24)
    theta_dot = q_dot[0] + q_dot[2] + q_dot[3] + q_dot[4]
    null = jnp.zeros(5, q.dtype).at[4].set(posture_acceleration(params, theta, theta_dot))
    weight = jnp.stack([params.q0_weight, 1.0, 1.0, 1.0, 1.0]).astype(q.dtype)  # W of eq. (8)
    qdd_m = K.ik_acceleration(jac, K.jacobian_m_dot_qdot(geom, c, q_dot), xdd_ref, null, weight)
    return ArmReference(qdd_ref=qdd_m[1:], qdd_m=qdd_m, x=x, x_dot=x_dot, xdd_ref=xdd_ref, theta_3rd=theta)
