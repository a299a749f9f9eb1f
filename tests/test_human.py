"""human.py: desired trajectories (exact integrals) and the human impedance (39)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import human

FD_TOL = 1e-5  # m/s: central difference of the position against the velocity


@pytest.mark.parametrize("name", list(human.SCENARIOS))
def test_desired_position_is_the_integral_of_velocity(name):
    sc = human.scenario(name)
    t_end = human.duration(sc)
    ts = jnp.linspace(0.0, t_end, 2001)
    pos, vel, _ = jax.vmap(lambda t: human.desired(sc, t))(ts)
    h = 1e-5
    for t in np.linspace(0.05, t_end - 0.05, 37):
        p1, _, _ = human.desired(sc, jnp.asarray(t + h))
        p0, _, _ = human.desired(sc, jnp.asarray(t - h))
        _, v, _ = human.desired(sc, jnp.asarray(t))
        np.testing.assert_allclose((p1 - p0) / (2 * h), v, atol=FD_TOL)
    np.testing.assert_allclose(pos[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-12)  # every scenario ends at rest


def test_paper_transport_distance_and_speed():
    sc = human.transport(distance=1.2, speed=0.4)
    pos, _, _ = human.desired(sc, jnp.asarray(100.0))
    np.testing.assert_allclose(pos, [1.2, 0.0], atol=1e-12)
    _, vel, _ = human.desired(sc, jnp.asarray(2.5))
    assert float(vel[0]) == pytest.approx(0.4)


def test_human_force_is_eq_39():
    sc = human.scenario("paper")
    t = jnp.asarray(1.7)
    x, xd, xdd = jnp.array([0.3, 0.1]), jnp.array([0.2, -0.1]), jnp.array([0.5, 0.4])
    origin = jnp.array([0.25, 0.0])
    f_hum, f_hand = human.human_force(sc, t, origin, x, xd, xdd, 9.8)
    p, v, a = human.desired(sc, t)
    m, d, k = np.asarray(human.TSUJI_M), np.asarray(human.TSUJI_D), np.asarray(human.TSUJI_K)
    expect = m * (a - xdd) + d * (v - xd) + k * (origin + p - x)
    np.testing.assert_allclose(f_hum[:2], expect, rtol=1e-12)
    # the hand body of mass M_x turns the applied force into eq. (39) on the object
    np.testing.assert_allclose(f_hand[:2] - human.hand_mass(sc) * xdd, expect, rtol=1e-12)
    assert float(f_hand[2]) == pytest.approx(float(human.hand_mass(sc)) * 9.8)


@pytest.mark.parametrize("bad,match", [
    (dict(t_knots=[0.0, 1.0, 1.0], v_knots=[[0, 0]] * 3), "not increasing"),
    (dict(t_knots=[0.0, 2.0, 1.0], v_knots=[[0, 0]] * 3), "not increasing"),
    (dict(t_knots=[0.5, 1.0], v_knots=[[0, 0]] * 2), "start at 0"),
    (dict(t_knots=[0.0, 1.0], v_knots=[[0, 0]] * 3), "shape"),
])
def test_bad_scenarios_are_one_line_errors(bad, match):
    with pytest.raises(ValueError, match=match) as e:
        human.make_scenario(**bad)
    assert "\n" not in str(e.value)


def test_unknown_scenario_name():
    with pytest.raises(ValueError, match="'nope'.*paper"):
        human.scenario("nope")


def _frame(yaw, pitch, roll):
    """Rz(yaw) Ry(pitch) Rx(roll): its x axis is the object's axis, its z axis the object's up."""
    c, s = np.cos, np.sin
    rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    return rz @ ry @ rx


@pytest.mark.parametrize("yaw,pitch,roll", [(0.0, 0.0, 0.0), (0.7, -0.35, 0.4), (-2.9, 0.6, -2.5), (1.2, 1.3, 3.0)])
def test_object_roll_is_the_rotation_about_the_objects_axis(yaw, pitch, roll):
    r = _frame(yaw, pitch, roll)
    omega = np.array([0.3, -1.1, 2.0])
    got, rate = human.object_roll(jnp.asarray(r[:, 0]), jnp.asarray(r[:, 2]), jnp.asarray(omega))
    assert float(got) == pytest.approx(roll, abs=1e-12)
    assert float(rate) == pytest.approx(omega @ r[:, 0], abs=1e-12)


def test_roll_torque_holds_the_start_and_wraps():
    k, d = human.HUMAN_ROLL_K, human.HUMAN_ROLL_D
    assert float(human.roll_torque(jnp.asarray(0.1), jnp.asarray(0.3), jnp.asarray(2.0))) == pytest.approx(
        k * -0.2 - d * 2.0)
    # across the +-pi cut the error is the short way round
    assert float(human.roll_torque(jnp.asarray(3.1), jnp.asarray(-3.1), jnp.asarray(0.0))) == pytest.approx(
        k * (6.2 - 2 * np.pi))


def test_roll_hold_is_stable_in_the_explicit_step(robot):
    """The hold is an applied torque, explicit in the model's step: on link 5's roll alone (its axial
    inertia read off the model, joint 6's bearing damping implicit as in MuJoCo's Euler) a step
    from 0.1 rad decays without overshooting twice: the damping stays under 2 I / dt."""
    m = robot.mj_model
    i = robot.idx
    inertia = float(np.min(m.body_inertia[i.ee_body]))  # the capsule's axial principal moment
    bearing = float(m.dof_damping[i.arm_qvel[5]])
    dt = robot.dt
    assert human.HUMAN_ROLL_D < 2 * inertia / dt
    r, w, peaks = 0.1, 0.0, 0
    for _ in range(2000):
        w = (w + dt * float(human.roll_torque(jnp.asarray(0.0), jnp.asarray(r), jnp.asarray(w))) / inertia) / (
            1 + dt * bearing / inertia)
        r_new = r + dt * w
        peaks += np.sign(r_new) != np.sign(r)
        r = r_new
    assert abs(r) < 1e-6 and peaks <= 2
