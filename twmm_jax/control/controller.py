"""The whole control system of Fig. 9, as an (init, step) pair of pure functions.

    ctrl = controller.make(robot)
    state = ctrl.init(params, sensors)
    torques, state, info = ctrl.step(params, state, sensors)

The controller sees only the robot's sensors (encoders including the passive q5, q6; the body's
pitch, pitch rate and yaw rate from an IMU), never the true human force.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twmm_jax import kinematics as K
from twmm_jax.control import arm, base, observers
from twmm_jax.control.params import Params
from twmm_jax.robot import Robot, Sensors, chain_angles, chain_rates


class Plant(NamedTuple):
    """What the controller knows of the robot: its geometry, period and torque limits."""

    geometry: K.Geometry
    dt: float  # control period = simulation timestep, s
    ctrl_low: jax.Array  # (6,) torque limits of [wheel_r, wheel_l, q1..q4], N m (-inf: none)
    ctrl_high: jax.Array
    rated_low: jax.Array  # (6,) the actuators' rated torques, the MJCF's ctrlrange as written, N m (-inf: none),
    rated_high: jax.Array  # also where the plant takes more (the ideal robot): Design.torque_limit


RTOB_GRAVITY = ("upright", "roll")  # Design.rtob_gravity
YAW_FOLLOWING = base.YAW_FOLLOWING  # Design.yaw_following
TORQUE_LIMITS = ("rated", "plant")  # Design.torque_limit
SATURATIONS = ("balance_first", "per_joint")
# The bound on |phi''_ref| that Design.turn_limit = "auto" sets where the wheels have no torque limit
# (the ideal robot), rad/s^2: of the values `python -m twmm_jax.turning --turn-limit inf,50,20,10` tries
# there, the one at which Table IV's gains neither diverge nor fall more often (the working and tuned
# gains fare the same at each; docs/fidelity.md, "What diverged on the ideal robot, and the turn bound").
# Where the wheels are limited, "auto" adds no bound: the limit and the balance-first saturation
# already bound the turn, and the modelled robot's results are those without this design choice.
UNLIMITED_WHEELS_TURN_LIMIT = 20.0


class Design(NamedTuple):
    """The controller's static choices (not tunable numbers: those are Params).

    manipulability: the reading of V in eq. (33): 'det' = det(J' J'^T), as the paper prints it
      (the default: with it Table IV's configuration pair K_p^phi = 1e6, K_v^phi = 90 is close to
      critically damped, like its other two PD pairs), or 'sqrt' = sqrt(det), Yoshikawa's measure.
    saturation: how torques past the wheels' limit are cut. 'balance_first': the wheels' common
      (balance, eq. 38) torque is kept where it fits and the differential (turn, eq. 34) torque gets
      what is left, as a balancing robot must; 'per_joint': each torque clipped on its own (a
      saturated turn then takes the balance with it). The arm's torques are clipped per joint.
    turn_limit: the bound on |phi''_ref|, the platform's yaw acceleration reference of eq. (34) (with
      the yaw following), rad/s^2; inf: eq. (34) as printed, unbounded; 'auto' (the default):
      UNLIMITED_WHEELS_TURN_LIMIT where the wheels have no torque limit, else inf (turn_limit_for).
      Not in the paper, whose robot bounds the turn by its wheels' torque limit: without one (the
      ideal robot) a flip of k near v_a asks for hundreds of rad/s^2, lifts a wheel and ends in a
      divergence (docs/fidelity.md, "What diverged on the ideal robot, and the turn bound").
    rtob_gravity: the gravity in the RTOB's model of the arm. 'upright' (the default, the paper's):
      the body upright across the axle, as on two wheels; 'roll': the body rolled by the IMU's roll
      (kinematics.rolled_gravity_torques). Not in the paper: once the partner's pull lifts a wheel
      the body rolls, the upright model reads the arm's sideways weight as the human's pull, and
      the impedance yields to it (docs/fidelity.md, "The RTOB on a rolled body").
    torque_limit: the limits the controller saturates its torques at (torque_limits). 'rated' (the
      default): the actuators' rated torques, the MJCF's ctrlrange, also on a plant that takes more
      (the ideal robot); 'plant': the plant's own limits only, none on the ideal robot (the paper's
      model: a controller without limits). The two are one on the modelled robot. Not in the paper:
      on the ideal robot, once both wheels leave the floor, unlimited wheel and arm torques grow
      every step until the simulation diverges (docs/fidelity.md, "Rated torques on the ideal robot").
    yaw_following: when the yaw half of the following law (base.yaw_following, not in the paper;
      off in the working gains) acts. 'always' (the default): carrying and after the stop alike;
      'moving': weighted by (1 + k) / 2 of the switching function (35), whole while the object
      moves, none once it has stopped (k = -1), where eq. (34) turns the platform across the object
      and the following, turning it back toward the human's pull, holds it in a balance short of
      the turn (docs/tuning.md, "The yaw following against the reconfiguration").
    """

    manipulability: str = "det"
    saturation: str = "balance_first"
    turn_limit: float | str = "auto"
    rtob_gravity: str = "upright"
    torque_limit: str = "rated"
    yaw_following: str = "always"


def check_design(design: Design) -> Design:
    """A one-line ValueError naming a bad choice."""
    if design.manipulability not in K.MANIPULABILITY_READINGS:
        raise ValueError(f"unknown manipulability reading {design.manipulability!r}; "
                         f"known: {', '.join(K.MANIPULABILITY_READINGS)}")
    if design.saturation not in SATURATIONS:
        raise ValueError(f"unknown saturation {design.saturation!r}; known: {', '.join(SATURATIONS)}")
    limit = design.turn_limit
    if limit != "auto" and (isinstance(limit, bool) or not isinstance(limit, (int, float)) or not limit > 0):
        raise ValueError(f"turn_limit must be 'auto', inf or a positive number of rad/s^2, got {limit!r}")
    if design.rtob_gravity not in RTOB_GRAVITY:
        raise ValueError(f"unknown rtob_gravity {design.rtob_gravity!r}; known: {', '.join(RTOB_GRAVITY)}")
    if design.torque_limit not in TORQUE_LIMITS:
        raise ValueError(f"unknown torque_limit {design.torque_limit!r}; known: {', '.join(TORQUE_LIMITS)}")
    if design.yaw_following not in YAW_FOLLOWING:
        raise ValueError(f"unknown yaw_following {design.yaw_following!r}; known: {', '.join(YAW_FOLLOWING)}")
    return design


def torque_limits(plant: "Plant", design: Design) -> tuple[jax.Array, jax.Array]:
    """The (low, high) torques the controller saturates at under `design` (Design.torque_limit)."""
    if design.torque_limit == "plant":
        return plant.ctrl_low, plant.ctrl_high
    return jnp.maximum(plant.ctrl_low, plant.rated_low), jnp.minimum(plant.ctrl_high, plant.rated_high)


def turn_limit_for(plant: "Plant", design: Design) -> float:
    """The bound on |phi''_ref| that `design` sets on `plant`, rad/s^2 (Design.turn_limit)."""
    if design.turn_limit != "auto":
        return float(design.turn_limit)
    unlimited = bool(np.all(np.isinf(np.asarray(plant.ctrl_high)[:2])))
    return UNLIMITED_WHEELS_TURN_LIMIT if unlimited else float("inf")


def saturate(tau: jax.Array, low: jax.Array, high: jax.Array, mode: str = "balance_first") -> jax.Array:
    """Torques within their limits; `mode` as in Design.saturation.

    balance_first: with b = (tau_r + tau_l) / 2 and d = (tau_r - tau_l) / 2, b is clipped to the
    wheels' limit L and d to what is left, L - |b|, so tau_r, tau_l = b + d, b - d stay within
    +-L while the balance channel keeps every torque that fits. Needs symmetric wheel limits.
    """
    if mode == "per_joint":
        return jnp.clip(tau, low, high)
    limit = jnp.minimum(high[:2].min(), -low[:2].max())
    b = jnp.clip(0.5 * (tau[0] + tau[1]), -limit, limit)
    room = limit - jnp.abs(b)
    d = jnp.clip(0.5 * (tau[0] - tau[1]), -room, room)
    return jnp.concatenate([jnp.stack([b + d, b - d]), jnp.clip(tau[2:], low[2:], high[2:])])


class ControllerState(NamedTuple):
    """Filter states and memory of the controller."""

    dob: jax.Array  # (6,) DOB filter states of [wheel_r, wheel_l, q1..q4]
    rob: jax.Array  # (4,) RTOB filter states of q1..q4
    tau: jax.Array  # (6,) torques applied over the last period (after saturation), N m
    wrench0: jax.Array  # (4,) load at the control point held at the start (the object): force (Sigma_R,
    # N) and pitch moment (N m); the human's force is the RTOB's estimate less this
    load: jax.Array  # (4,) the wrench low-passed at load_bandwidth, for the body's balance
    x_rest: jax.Array  # (3,) rest point of the control point, Sigma_R, m


class Info(NamedTuple):
    """What one control step computed, for costs and figures."""

    k: jax.Array  # switching function (35)
    manipulability: jax.Array  # V (33)
    dv_dq5: jax.Array
    f_hat: jax.Array  # (3,) RTOB's estimate of the human force at the control point, Sigma_R (object less)
    q0: jax.Array  # body pitch, rad
    q0_cmd: jax.Array
    phi: jax.Array  # heading, rad
    v_obj: jax.Array  # speed of the handled object, m/s
    v_p: jax.Array  # platform speed, m/s
    theta_3rd: jax.Array  # posture of the 3rd link, rad
    x_err: jax.Array  # (3,) control point displacement from its rest point, m
    tau_ref: jax.Array  # (6,) torques before saturation


class Controller(NamedTuple):
    """A pure (init, step) pair, jit- and vmap-able over Params, states and sensors."""

    init: Callable[..., ControllerState]  # (params, sensors, load=None)
    step: Callable[[Params, ControllerState, Sensors], tuple[jax.Array, ControllerState, Info]]
    plant: Plant
    design: Design


def plant_from_robot(robot: Robot) -> Plant:
    """The controller's knowledge of the robot, read off the model (an unlimited actuator: +-inf)."""
    m = robot.mj_model
    limited = np.asarray(m.actuator_ctrllimited, bool)
    written = np.asarray(m.actuator_ctrlrange, float)
    given = written[:, 0] < written[:, 1]  # a ctrlrange in the MJCF (the ideal variant keeps it, unenforced)
    rated = np.where(given[:, None], written, [-np.inf, np.inf])
    rng = np.where(limited[:, None], written, [-np.inf, np.inf])
    for name, r in (("torque limit", rng), ("rated torque", rated)):
        if not np.allclose(r[0], r[1]) or r[0, 0] != -r[0, 1]:
            raise ValueError(f"the two wheels need the same symmetric {name}, got {r[:2].tolist()}")
    return Plant(geometry=robot.geometry, dt=robot.dt, ctrl_low=jnp.asarray(rng[:, 0]), ctrl_high=jnp.asarray(rng[:, 1]),
                 rated_low=jnp.asarray(rated[:, 0]), rated_high=jnp.asarray(rated[:, 1]))


def _rates(s: Sensors) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Chain angles, chain rates and absolute wheel rates from the sensors."""
    return chain_angles(s), chain_rates(s), s.wheel_dot + s.q0_dot


def nominal_inertia(geom: K.Geometry, q: jax.Array) -> jax.Array:
    """J_n of the six actuated joints: the pendulum's wheel inertia, the arm's diagonal inertia.

    The wheels' share is M'_rr of eq. (20): one wheel's acceleration moves the whole robot.
    q: the chain's angles or their kinematics.Chain.
    """
    q = K.chain(geom, q)
    l_g, q_g = K.second_pendulum(geom, q)
    pend = K.pendulum_model(geom, q.q[0], q_g, l_g, K.manipulator_inertia(geom, q))
    arm_diag = K.arm_inertia_diagonal(geom, q)
    return jnp.concatenate([jnp.stack([pend.mass[0, 0], pend.mass[1, 1]]), arm_diag])


def wrench_jacobian(geom: K.Geometry, q: jax.Array) -> jax.Array:
    """(4, 4): q1'..q4' -> [control point velocity (Sigma_R), pitch rate of the 3rd link]."""
    q = K.chain(geom, q)
    pitch_row = jnp.array([0.0, 1.0, 1.0, 1.0], q.q.dtype)  # q1 turns about z, normal to the pitch axis
    return jnp.concatenate([K.jacobian_m(geom, q)[:, 1:5], pitch_row[None]])


def _generalised_rates(geom: K.Geometry, s: Sensors) -> jax.Array:
    """[v_p, phi', q0'..q6']: the rates of chain_mass_matrix's coordinates, from the sensors."""
    v_p = K.platform_velocity(geom, s.wheel_dot + s.q0_dot)[0]
    return jnp.concatenate([jnp.stack([v_p, s.phi_dot]), chain_rates(s)])


def _arm_momentum(geom: K.Geometry, q: jax.Array, v: jax.Array) -> jax.Array:
    """q1..q4 rows of the inertia over [x_p, phi, q0..q6] times the rates: the RTOB's inertial model."""
    return K.momentum(geom, q, v)[3:7]


def _rtob_model(geom: K.Geometry, q: jax.Array, v: jax.Array, roll: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """The RTOB's model of q1..q4 (Lagrange): the momenta p = M v, and what it explains besides
    dp/dt, gravity less dT/dq (both in closed form: kinematics.kinetic_terms).

    The dT/dq term carries the centrifugal forces of the platform's turn and of the arm's own
    motion, which the observer would otherwise report as the human's force. roll: the body's
    (Design.rtob_gravity 'roll'), or None for the body upright across the axle (the paper's).
    """
    dt_dq, p = K.kinetic_terms(geom, q, v)
    gravity = K.gravity_torques(geom, q) if roll is None else K.rolled_gravity_torques(geom, q, roll)
    return p[3:7], gravity[1:5] - dt_dq[1:5]


def _init(plant: Plant, params: Params, s: Sensors, load: jax.Array | None = None) -> ControllerState:
    """Observers converged on a robot standing still and holding `load`; rest point where the arm is.

    load: (3,) force on the handled point in Sigma_R that the robot already holds at the start
    (the object's weight), N; default none.
    """
    geom = plant.geometry
    q, qd, wheel = _rates(s)
    load = jnp.zeros(3, q.dtype) if load is None else load
    jn = nominal_inertia(geom, q)
    j_ee = jax.jacfwd(lambda qq: K.end_effector(geom, qq))(q)[:, 1:5]
    tau_reac = -j_ee.T @ load  # static: tau - tau_gravity = -J_ee^T F
    tau0 = jnp.concatenate([jnp.zeros(2, q.dtype), K.gravity_torques(geom, q)[1:5] + tau_reac])
    rates = jnp.concatenate([wheel, qd[1:5]])
    dob = tau0 + params.g_dob * jn * rates  # so that tau_dis_hat starts at tau0
    rob = tau_reac + params.g_rob * _arm_momentum(geom, q, _generalised_rates(geom, s))  # estimate = tau_reac
    wrench = observers.wrench_from_torques(wrench_jacobian(geom, q), tau_reac)
    return ControllerState(
        dob=dob, rob=rob, tau=tau0, wrench0=wrench, load=wrench, x_rest=K.control_point(geom, q)
    )


def _step(plant: Plant, design: Design, params: Params, state: ControllerState, s: Sensors):
    """One control period of Fig. 9: observers, arm, base, DOB torques."""
    geom = plant.geometry
    q, qd, wheel = _rates(s)
    c = K.chain(geom, q)  # evaluated once: every kinematic quantity of the step comes from it
    jn = nominal_inertia(geom, c)
    rates = jnp.concatenate([wheel, qd[1:5]])

    # reaction torque observer -> human force at the control point
    v = _generalised_rates(geom, s)
    momentum, model_torque = _rtob_model(geom, c, v, s.roll if design.rtob_gravity == "roll" else None)
    rob, tau_reac = observers.rtob_update(state.rob, state.tau[2:], momentum, model_torque, params.g_rob, plant.dt)
    wrench = observers.wrench_from_torques(wrench_jacobian(geom, c), tau_reac)
    f_hat = wrench[:3] - state.wrench0[:3]  # the human's force: the load less the object's weight
    load = observers.lowpass(state.load, wrench, params.load_bandwidth, plant.dt)

    arm_ref = arm.reference(geom, params, c, qd, f_hat, state.x_rest)
    base_ref = base.reference(geom, params, c, qd, wheel, s.phi_dot, load, f_hat, arm_ref.qdd_ref,
                              design.manipulability, turn_limit_for(plant, design), design.yaw_following)

    # disturbance observer -> torques
    dob, tau_dis = observers.dob_update(state.dob, state.tau, rates, jn, params.g_dob, plant.dt)
    qdd_ref = jnp.concatenate([base_ref.wheel_qdd_ref, arm_ref.qdd_ref])
    tau_ref = observers.dob_torque(qdd_ref, jn, tau_dis)
    low, high = torque_limits(plant, design)
    tau = saturate(tau_ref, low.astype(tau_ref.dtype), high.astype(tau_ref.dtype), design.saturation)

    new_state = state._replace(dob=dob, rob=rob, tau=tau, load=load)
    info = Info(
        k=base_ref.k, manipulability=base_ref.manipulability, dv_dq5=base_ref.dv_dq5, f_hat=f_hat,
        q0=s.q0, q0_cmd=base_ref.q0_cmd, phi=s.phi, v_obj=base_ref.v_obj, v_p=base_ref.v_p,
        theta_3rd=arm_ref.theta_3rd, x_err=arm_ref.x - state.x_rest, tau_ref=tau_ref,
    )
    return tau, new_state, info


def make_from_plant(plant: Plant, design: Design = Design()) -> Controller:
    """The controller for a given plant and design."""
    check_design(design)
    return Controller(
        init=lambda params, s, load=None: _init(plant, params, s, load),
        step=lambda params, state, s: _step(plant, design, params, state, s),
        plant=plant,
        design=design,
    )


def make(robot: Robot, design: Design = Design()) -> Controller:
    """The controller of Fig. 9 for a loaded robot."""
    return make_from_plant(plant_from_robot(robot), design)
