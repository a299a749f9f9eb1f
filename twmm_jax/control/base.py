"""Control of the mobile platform (III-B, III-C): the switching function, configuration control by
the manipulability measure, body stabilisation on the simplified double inverted pendulum, and the
platform's following of the human (a design choice; the paper leaves it open): translational
along the heading, and in yaw where `follow_yaw` is on."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from twmm_jax import kinematics as K
from twmm_jax.control.params import Params

YAW_FOLLOWING = ("always", "moving")  # when yaw_following acts (controller.Design.yaw_following)


class BaseReference(NamedTuple):
    """The wheels' acceleration references and what they were made from."""

    wheel_qdd_ref: jax.Array  # (2,) absolute [theta_r'', theta_l''] references, rad/s^2
    k: jax.Array  # switching function, eq. (35)
    v_obj: jax.Array  # speed of the handled object, m/s
    manipulability: jax.Array  # V, eq. (33)
    dv_dq5: jax.Array  # dV/dq5
    phi_dd_ref: jax.Array  # eq. (34)
    q0_cmd: jax.Array  # commanded body pitch, rad
    a_des: jax.Array  # platform acceleration the following law asks for, m/s^2
    v_p: jax.Array  # platform translational velocity, eq. (15)


def switching(params: Params, v: jax.Array) -> jax.Array:
    """k = (1 - e^(-alpha (v - v_a))) / (1 + e^(-alpha (v - v_a))) = tanh(alpha (v - v_a) / 2), eq. (35)."""
    return jnp.tanh(0.5 * params.alpha * (v - params.v_a))


def configuration_acceleration(params: Params, k: jax.Array, dv_dq5: jax.Array, phi_dot: jax.Array) -> jax.Array:
    """phi''_ref = k K_p^phi dV/dq5 - K_v^phi phi', eq. (34).

    Sign: in this model's convention (joint 5 turns about -z) q5 grows with phi while the object
    is held, so k = +1 climbs V (moving: heading along the object) and k = -1 descends it
    (stopped: heading across it), as Fig. 13 reports.
    """
    return k * params.config_kp * dv_dq5 - params.config_kv * phi_dot


def limit_turn(phi_dd: jax.Array, turn_limit: float) -> jax.Array:
    """phi''_ref within +-turn_limit (controller.Design.turn_limit); inf: unchanged, eq. (34) as printed."""
    if turn_limit == float("inf"):
        return phi_dd
    return jnp.clip(phi_dd, -turn_limit, turn_limit)


def human_yaw_torque(geom: K.Geometry, q: jax.Array, f_hum: jax.Array) -> jax.Array:
    """The RTOB's human force's moment about the platform's vertical axis, N m: (x_3rd x F_hum)_z
    in Sigma_R, the force acting at the control point (the passive wrist passes no yaw moment)."""
    cp = K.control_point(geom, q)
    return cp[0] * f_hum[1] - cp[1] * f_hum[0]


def yaw_following(params: Params, tau_hum: jax.Array, k: jax.Array | None = None) -> jax.Array:
    """The yaw half of the following law (not in the paper): phi'' += follow_yaw tau_hum, the
    platform turning toward the human's lateral pull as a body of yaw inertia 1 / follow_yaw would,
    damped by eq. (34)'s K_v^phi. 0 (the paper's controller, the default): off. With k, the
    switching function (35), weighted by (1 + k) / 2: whole while the object moves, none once it
    has stopped (controller.Design.yaw_following 'moving')."""
    follow = params.follow_yaw * tau_hum
    return follow if k is None else 0.5 * (1.0 + k) * follow


def object_speed(geom: K.Geometry, q: jax.Array, q_dot: jax.Array, v_p: jax.Array, phi_dot: jax.Array) -> jax.Array:
    """Horizontal speed of the handled point, from the encoders and the IMU only.

    Velocity in the (yaw-aligned) robot frame: v_p x + phi' z x p_ee + J_ee q'.
    """
    p_ee, v_arm = K.end_effector_velocity(geom, q, q_dot)
    vx = v_p - phi_dot * p_ee[1] + v_arm[0]
    vy = phi_dot * p_ee[0] + v_arm[1]
    return K.planar_norm(jnp.stack([vx, vy, 0.0 * vx]))


def stabilisation_sum(
    params: Params, pend: K.Pendulum, q0: jax.Array, q0_dot: jax.Array, q0_cmd: jax.Array, qg_dd: jax.Array, g0: jax.Array
) -> jax.Array:
    """theta_r'' + theta_l'' of eq. (38); g0 is the body row's generalised force g'_0 (load included)."""
    m0r, m00, m0g = pend.mass[2, 0], pend.mass[2, 2], pend.mass[2, 3]
    pd = params.wheel_kp * (q0 - q0_cmd) + params.wheel_kv * (q0_dot - 0.0)
    return (m00 * pd - m0g * qg_dd - g0) / m0r


def reference(
    geom: K.Geometry,
    params: Params,
    q: jax.Array,
    q_dot: jax.Array,
    wheel_rates: jax.Array,
    phi_dot: jax.Array,
    load: jax.Array,
    f_hum: jax.Array,
    arm_qdd: jax.Array,
    reading: str = "det",
    turn_limit: float = float("inf"),
    following: str = "always",
) -> BaseReference:
    """Wheel acceleration references, eqs. (33)-(38).

    Args:
      geom: robot geometry.
      params: controller parameters.
      q, q_dot: (7,) chain angles and rates [q0..q6]; q may be their kinematics.Chain.
      wheel_rates: (2,) absolute wheel rates [right, left] (encoder + body pitch rate), rad/s.
      phi_dot: yaw rate (IMU), rad/s.
      load: (4,) low-passed load at the control point (RTOB): force in Sigma_R (N), pitch moment (N m).
      f_hum: (3,) the RTOB's human force at the control point (object's weight taken out), N.
      arm_qdd: (4,) the arm's q1''..q4'' references.
      reading: the reading of V in eq. (33), 'det' (as printed) or 'sqrt' (kinematics.manipulability).
      turn_limit: the bound on |phi''_ref|, rad/s^2 (controller.Design.turn_limit); inf: eq. (34) as printed.
      following: when the yaw following acts, one of YAW_FOLLOWING (controller.Design.yaw_following).
    """
    c = K.chain(geom, q)  # one evaluation of the chain for every quantity below
    q = c.q
    r, w = geom.wheel_radius, geom.tread
    v_p, _ = K.platform_velocity(geom, wheel_rates)

    # configuration control, eqs. (33)-(35)
    v_obj = object_speed(geom, c, q_dot, v_p, phi_dot)
    k = switching(params, v_obj)
    l1, l2 = K.horizontal_arm(geom, c)
    v_man = K.manipulability(geom, l1, l2, q[1], q[5], reading)
    dv = K.manipulability_grad_q5(geom, l1, l2, q[1], q[5], reading)
    tau_hum = human_yaw_torque(geom, c, f_hum)
    phi_dd = configuration_acceleration(params, k, dv, phi_dot) + yaw_following(params, tau_hum, k if following == "moving" else None)
    phi_dd = limit_turn(phi_dd, turn_limit)

    # body stabilisation, eqs. (36)-(38), on the pendulum evaluated where the robot is
    l_g, q_g = K.second_pendulum(geom, c)
    i_g = K.manipulator_inertia(geom, c)

    pend = K.pendulum_model(geom, q[0], q_g, l_g, i_g)
    # g'_0 less the estimated load's generalised force on q0 (the human's and the object's), and its
    # derivative along q0 (the arm's joints held), in closed form
    j0 = K.jacobian_m(geom, c)[:, 0]
    g0 = pend.gravity[2] - (K.matvec(load[None, :3], j0)[0] + jnp.cos(q[1]) * load[3])
    dg0 = K.pitch_gravity_derivative(geom, c) - K.matvec(load[None, :3], K.jacobian_m_q0_derivative(geom, c))[0]
    # following law (not in the paper): an admittance to the human's force along the heading (and
    # in yaw, above: yaw_following)
    a_des = (f_hum[0] - params.follow_d * v_p) / params.follow_m
    # the pitch whose steady state (q0'' = q_G'' = 0 in eq. 36) accelerates the platform at a_des:
    # 2 M'_0r a / R + g'_0(q0_cmd) = 0, one Newton step from the current pitch (dg0 < 0: unstable)
    q0_cmd = q[0] - (2.0 * pend.mass[2, 0] * a_des / r + g0) / dg0
    # q_G'' from the arm's references (velocity terms neglected): dq_G/dq along [0, q1..4'', 0, 0]
    qg_dd = K.matvec(arm_qdd[None], K.second_pendulum_gradient(geom, c)[1:5])[0]
    total = stabilisation_sum(params, pend, q[0], q_dot[0], q0_cmd, qg_dd, g0)
    diff = w / r * phi_dd  # theta_r'' - theta_l'' = (W / R) phi'', from eq. (13)
    wheel_qdd = jnp.stack([0.5 * (total + diff), 0.5 * (total - diff)])
    return BaseReference(
        wheel_qdd_ref=wheel_qdd, k=k, v_obj=v_obj, manipulability=v_man, dv_dq5=dv,
        phi_dd_ref=phi_dd, q0_cmd=q0_cmd, a_des=a_des, v_p=v_p,
    )
