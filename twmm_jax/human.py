"""The human partner: desired trajectories of the handled object and the human impedance, eq. (39).

A scenario is data: knots of the object's desired velocity in Sigma_W (piecewise linear in time,
so the desired position is its exact integral), the human's impedance per axis, and the object's
weight. The human applies F_hum = M (x_d'' - x'') + D (x_d' - x') + K (x_d - x) at the handled
point (the end-effector), plus the object's weight.

The human also "keeps the posture of the handling object as he/she wants" (Section III-B-3, the
assumption behind eq. 34): a rotational impedance holds the object's direction in the horizontal
plane (the yaw of link 5) at its start, tau = K_yaw (psi_0 - psi) - D_yaw psi'. Without it the
human holds only a point, the robot pivots about the hand without changing q5, and the
configuration control of eq. (34) turns the platform for ever. The paper gives no numbers:
K_yaw = 10 N m/rad and D_yaw = 1 N m s/rad (a firm grip on a handle) are this project's choice.
The grip also holds the object's roll about its own axis (link 5's, which joint 6 turns: the
paper's "posture of the handled object") at its start: tau = K_roll (r_0 - r) - D_roll r' about
that axis (HUMAN_ROLL_K, _D: a wrist's stiffness, critically damped on link 5). Without it the
vertical torque above has a component along a tilted link 5 that nothing but joint 6's bearing
friction resists, and the object spins in the human's hand during the hold (at about 9 rad/s with
the working gains by 30 s into the paper's scenario; tuned gains that let it spin faster went
unstable late in the hold). `python -m twmm_jax.human_grip` measures both readings.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Tsuji et al. (1995) human arm impedance, per axis of Sigma_W (x, y): M kg, D N s/m, K N/m.
TSUJI_M = (1.18, 1.08)
TSUJI_D = (29.09, 6.45)
TSUJI_K = (474.26, 58.52)
OBJECT_WEIGHT = 9.8  # N, downward at the end-effector (Section IV)
# The paper's walk is along W X; the partner here walks 0.1 rad (6 deg) off the robot's heading, so
# that the stop leaves the platform a little off the easy-to-move configuration and the
# reconfiguration of eq. (34) starts the same way on every engine and precision. Walking exactly
# along the heading, the aligned configuration is an unstable equilibrium for k = -1 (V at its
# maximum) that only rounding errors leave, in an arbitrary direction and at an arbitrary time.
PAPER_HEADING = 0.1  # rad
HUMAN_YAW_K = 10.0  # N m/rad: the human's hold on the object's direction (not in the paper)
HUMAN_YAW_D = 1.0  # N m s/rad
# the same grip on the object's roll about link 5's axis (not in the paper): a wrist's stiffness, and
# about the critical damping 2 sqrt(K I) of link 5's roll (I: its axial inertia in the MJCF). The
# hold is an applied torque, explicit in the model's step: a damping past 2 I / dt would make it
# unstable (tests/test_human.py checks the bound against the loaded model).
HUMAN_ROLL_K = 10.0  # N m/rad
HUMAN_ROLL_D = 0.1  # N m s/rad


class Scenario(NamedTuple):
    """One cooperative-transport task (a pytree of arrays; vmappable)."""

    t_knots: jax.Array  # (n,) strictly increasing knot times, s (t_knots[0] = 0)
    v_knots: jax.Array  # (n, 2) desired object velocity in Sigma_W at the knots, m/s
    human_m: jax.Array  # (2,) human impedance M per axis, kg
    human_d: jax.Array  # (2,) D, N s/m
    human_k: jax.Array  # (2,) K, N/m
    object_weight: jax.Array  # N
    yaw_k: jax.Array  # N m/rad: the human's hold on the object's direction
    yaw_d: jax.Array  # N m s/rad


def _arr(x) -> jax.Array:
    return jnp.asarray(x, jnp.result_type(float))


def make_scenario(
    t_knots, v_knots, *, human_m=TSUJI_M, human_d=TSUJI_D, human_k=TSUJI_K, object_weight=OBJECT_WEIGHT,
    yaw_k=HUMAN_YAW_K, yaw_d=HUMAN_YAW_D,
) -> Scenario:
    """A validated Scenario; a one-line ValueError names what is wrong."""
    t = np.asarray(t_knots, float)
    v = np.asarray(v_knots, float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"scenario t_knots must be a list of at least 2 times, got {t_knots!r}")
    if t[0] != 0.0:
        raise ValueError(f"scenario t_knots must start at 0, got {t[0]:g}")
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"scenario t_knots are not increasing at index {i + 1}: {t[i]:g} then {t[i + 1]:g}")
    if v.shape != (t.size, 2):
        raise ValueError(f"scenario v_knots must have shape ({t.size}, 2), got {v.shape}")
    for name, val in (("human_m", human_m), ("human_d", human_d), ("human_k", human_k)):
        a = np.asarray(val, float)
        if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"scenario {name} must be 2 finite non-negative values, got {val!r}")
    for name, val in (("object_weight", object_weight), ("yaw_k", yaw_k), ("yaw_d", yaw_d)):
        if not np.isfinite(val) or val < 0:
            raise ValueError(f"scenario {name} must be finite and >= 0, got {val!r}")
    return Scenario(_arr(t), _arr(v), _arr(human_m), _arr(human_d), _arr(human_k), _arr(object_weight), _arr(yaw_k),
                    _arr(yaw_d))


def duration(sc: Scenario) -> float:
    """The scenario's length, s: its last knot (the largest over a batch). Not jit-able."""
    return float(np.max(np.asarray(sc.t_knots)[..., -1]))


def transport(
    distance: float = 1.0, speed: float = 0.3, *, t_rest: float = 1.0, t_ramp: float = 1.0, t_hold: float = 4.0,
    heading: float = 0.0, **human,
) -> Scenario:
    """The paper's task: at rest, speed up past v_a to `speed`, travel `distance` along a line, stop, hold.

    The velocity is trapezoidal (ramps of t_ramp); the hold lets the platform reconfigure.
    heading: direction of travel in Sigma_W (0 = along W X, as in the paper), rad.
    """
    if speed <= 0 or distance <= 0:
        raise ValueError(f"transport needs distance > 0 and speed > 0, got {distance:g}, {speed:g}")
    t_cruise = distance / speed - t_ramp  # trapezoid: distance = speed (t_cruise + t_ramp)
    if t_cruise < 0:
        raise ValueError(f"transport: distance {distance:g} m is too short for speed {speed:g} m/s and ramp {t_ramp:g} s")
    u = np.array([np.cos(heading), np.sin(heading)])
    t = np.cumsum([0.0, t_rest, t_ramp, t_cruise, t_ramp, t_hold])
    s = np.array([0, 0, speed, speed, 0, 0])
    return make_scenario(t, s[:, None] * u[None, :], **human)


def segments(*pieces) -> tuple[np.ndarray, np.ndarray]:
    """Knots from (duration, velocity) pieces, each ramping linearly to its velocity."""
    t, v = [0.0], [np.zeros(2)]
    for dur, vel in pieces:
        t.append(t[-1] + dur)
        v.append(np.asarray(vel, float))
    return np.array(t), np.array(v)


def _stop_and_go(heading: float = -0.1) -> Scenario:
    u = np.array([np.cos(heading), np.sin(heading)])
    t, v = segments((1.0, 0 * u), (1.0, 0.3 * u), (1.5, 0.3 * u), (1.0, 0 * u), (2.0, 0 * u),
                    (1.0, 0.3 * u), (1.5, 0.3 * u), (1.0, 0 * u), (6.0, 0 * u))
    return make_scenario(t, v)


def _turn() -> Scenario:
    t, v = segments((1.0, (0, 0)), (1.0, (0.25, 0)), (1.5, (0.25, 0)), (1.5, (0, 0.25)), (1.5, (0, 0.25)),
                    (1.0, (0, 0)), (3.0, (0, 0)))
    return make_scenario(t, v)


# The paper's task (Figs. 10-11 are lost in the text): rest 1 s, speed up past v_a to 0.3 m/s, carry
# the object 1 m along W X (PAPER_HEADING off the robot's heading), stop, then hold while the
# platform reconfigures; PAPER_HOLD is long enough for the heading and V to settle with the
# working gains (about 40 s after the stop: cost.settle_time).
PAPER_HOLD = 45.0  # s


def paper(t_hold: float = PAPER_HOLD) -> Scenario:
    """The paper's task with a hold of t_hold s after the stop (human.PAPER_HOLD: the paper's scenario)."""
    return transport(heading=PAPER_HEADING, t_hold=t_hold)


SCENARIOS = {
    "paper": paper,
    "stop_and_go": _stop_and_go,
    "turn": _turn,
    "slow": lambda: transport(distance=0.8, speed=0.15, t_ramp=1.5, heading=-0.15, t_hold=6.0),
    "fast": lambda: transport(distance=1.5, speed=0.5, t_ramp=1.0, heading=0.15, t_hold=6.0),
    # the paper's task in 3 s (a CPU-sized tuning run): 0.3 m at 0.3 m/s, then a 1.3 s hold
    "short": lambda: transport(distance=0.3, speed=0.3, t_rest=0.3, t_ramp=0.4, t_hold=1.3),
}


def scenario(name: str) -> Scenario:
    """A named scenario; an unknown name is a one-line error listing the known ones."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
    return SCENARIOS[name]()


def desired(sc: Scenario, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Desired displacement, velocity and acceleration of the object at time t (from its start).

    Exact for piecewise-linear velocity: the position is the integral, the acceleration the slope.
    Each segment k contributes its time spent so far, c_k = clip(t - t_k, 0, dt_k): the velocity
    v_0 + sum_k slope_k c_k, the position sum_k v_k c_k + slope_k c_k^2 / 2, the acceleration the
    slope of the segment t is in (the last one from its start on). Sums over the knots, not a search
    and a gather: elementwise under vmap.
    """
    tk, vk = sc.t_knots, sc.v_knots
    t = jnp.clip(t, tk[0], tk[-1])
    dt_seg = tk[1:] - tk[:-1]
    slope = (vk[1:] - vk[:-1]) / dt_seg[:, None]
    spent = jnp.clip(t - tk[:-1], 0.0, dt_seg)[:, None]
    last = jnp.arange(dt_seg.shape[0]) == dt_seg.shape[0] - 1
    inside = ((t >= tk[:-1]) & ((t < tk[1:]) | last))[:, None]
    vel = vk[0] + (slope * spent).sum(0)
    pos = (vk[:-1] * spent + 0.5 * slope * spent**2).sum(0)
    return pos, vel, jnp.where(inside, slope, 0.0).sum(0)


def hand_mass(sc: Scenario) -> jax.Array:
    """Mass of the simulated hand body: the human's M along W X (the y-axis's excess is a force)."""
    return sc.human_m[0]


def human_force(
    sc: Scenario, t: jax.Array, origin: jax.Array, x: jax.Array, x_dot: jax.Array, x_ddot: jax.Array, gravity: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The human's force on the handled object, eq. (39), and the force to apply to the hand body.

    The human's inertia M is simulated as the hand, a body of mass m_h = hand_mass(sc) on the
    handled point: an acceleration fed back one step late with M larger than the light wrist's
    effective mass diverges. So the hand body is pushed by M x_d'' + (m_h - M) x'' + D (x_d' - x')
    + K (x_d - x) + m_h g z (the human holds up their own hand), and the object then feels
    eq. (39) exactly up to the one-step-late (m_h - M) x'' term (0 along W X).

    Args:
      sc: the scenario.
      t: time, s.
      origin: (2,) the handled point's start, where the desired trajectory begins.
      x, x_dot, x_ddot: (2,) the handled point's horizontal position, velocity and acceleration.
      gravity: magnitude of gravity, m/s^2.

    Returns:
      (f_hum, f_applied), each (3,) in Sigma_W: eq. (39) on the object, and the force on the hand.
    """
    pos, vel, acc = desired(sc, t)
    spring = sc.human_d * (vel - x_dot) + sc.human_k * (origin + pos - x)
    f_hum = sc.human_m * (acc - x_ddot) + spring
    m_h = hand_mass(sc)
    f_hand = sc.human_m * acc + (m_h - sc.human_m) * x_ddot + spring
    zero = jnp.zeros(1, f_hum.dtype)
    return jnp.concatenate([f_hum, zero]), jnp.concatenate([f_hand, (m_h * gravity)[None]])


def object_yaw(cp: jax.Array, ee: jax.Array, cp_vel: jax.Array, ee_vel: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The handled object's direction in the horizontal plane (joint 5 -> handled point) and its rate."""
    r = ee[:2] - cp[:2]
    dr = ee_vel[:2] - cp_vel[:2]
    psi = jnp.arctan2(r[1], r[0])
    return psi, (r[0] * dr[1] - r[1] * dr[0]) / jnp.maximum(r[0] * r[0] + r[1] * r[1], 1e-12)


def yaw_torque(sc: Scenario, psi0: jax.Array, psi: jax.Array, psi_dot: jax.Array) -> jax.Array:
    """The human's torque about the vertical holding the object's direction at psi0, N m."""
    err = jnp.arctan2(jnp.sin(psi0 - psi), jnp.cos(psi0 - psi))  # wrapped to (-pi, pi]
    return sc.yaw_k * err - sc.yaw_d * psi_dot


def object_roll(axis: jax.Array, up: jax.Array, omega: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The handled object's roll about its own axis, from the vertical plane through that axis, and its rate.

    axis: (3,) unit long axis of the object (Sigma_W; not vertical); up: (3,) unit vector of the
    object perpendicular to it; omega: (3,) the object's angular velocity. Roll is positive about
    +axis, 0 when `up` is as high as it can be.
    """
    z = jnp.zeros_like(axis).at[2].set(1.0)
    n = z - axis[2] * axis
    n = n / jnp.sqrt(_dot(n, n))
    return jnp.arctan2(_dot(up, jnp.cross(axis, n)), _dot(up, n)), _dot(omega, axis)


def _dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """a . b of two 3-vectors, entry by entry (elementwise under vmap)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def roll_torque(r0: jax.Array, r: jax.Array, r_dot: jax.Array) -> jax.Array:
    """The human's torque about the object's axis holding its roll at r0, N m."""
    err = jnp.arctan2(jnp.sin(r0 - r), jnp.cos(r0 - r))  # wrapped to (-pi, pi]
    return HUMAN_ROLL_K * err - HUMAN_ROLL_D * r_dot


def weight_force(sc: Scenario) -> jax.Array:
    """The object's weight at the end-effector, (3,) in Sigma_W."""
    return jnp.stack([0.0 * sc.object_weight, 0.0 * sc.object_weight, -sc.object_weight])
