"""control/: every part and the whole controller under jit and vmap, with finite gradients with
respect to every Params field at the defaults, at rest and at object speed exactly v_a."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from twmm_jax import kinematics as K
from twmm_jax import robot as rb
from twmm_jax.control import arm, base, observers
from twmm_jax.control import controller as controller_lib
from twmm_jax.control import params as P


def _sensors(robot, object_speed):
    """Sensors of the robot at rest, its platform rolling so that the object moves at object_speed."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot, payload_mass=1.0)
    mujoco.mj_forward(m, d)
    s = rb.sense(robot, d)
    w = object_speed / float(robot.geometry.wheel_radius)  # v_p = R theta' (eq. 15), arm still
    return s._replace(wheel_dot=jnp.array([w, w]) - s.q0_dot)


@pytest.fixture(scope="session")
def controller(robot):
    return controller_lib.make(robot)


def _parts(robot, controller):
    """Each controller part as f(params, sensors) -> array."""
    g = robot.geometry

    def state_of(params, s):
        return controller.init(params, s, jnp.array([0.0, 0.0, -9.8]))

    def arm_part(params, s):
        q, qd = rb.chain_angles(s), rb.chain_rates(s)
        st = state_of(params, s)
        return arm.reference(g, params, q, qd, jnp.array([1.0, -0.5, 0.2]), st.x_rest - 0.01).qdd_ref

    def base_part(params, s):
        q, qd = rb.chain_angles(s), rb.chain_rates(s)
        st = state_of(params, s)
        r = base.reference(g, params, q, qd, s.wheel_dot + s.q0_dot, s.phi_dot, st.load, jnp.array([1.0, 0.3, 0.0]),
                           jnp.zeros(4))
        return jnp.concatenate([r.wheel_qdd_ref, jnp.stack([r.k, r.phi_dd_ref, r.q0_cmd])])

    def switching(params, s):
        v = base.object_speed(g, rb.chain_angles(s), rb.chain_rates(s), K.platform_velocity(g, s.wheel_dot + s.q0_dot)[0], s.phi_dot)
        return base.switching(params, v)[None]

    def whole(params, s):
        st = state_of(params, s)
        u, st, info = controller.step(params, st, s)
        u2, _, _ = controller.step(params, st, s)  # a second step: the observers' states matter
        return jnp.concatenate([u, u2, info.f_hat])

    return {"arm": arm_part, "base": base_part, "switching": switching, "controller": whole}


PARTS = ["arm", "base", "switching", "controller"]


@pytest.mark.parametrize("part", PARTS)
@pytest.mark.parametrize("speed", ["rest", "v_a"])
def test_part_jits_vmaps_and_has_finite_gradients(robot, controller, part, speed):
    f = _parts(robot, controller)[part]
    s = _sensors(robot, 0.0 if speed == "rest" else P.PAPER.v_a)
    params = P.as_arrays(P.PAPER)
    out = jax.jit(f)(params, s)
    assert np.all(np.isfinite(np.asarray(out)))
    batch = P.stack([P.PAPER, P.PAPER._replace(wheel_kp=500.0, alpha=100.0)])
    outs = jax.jit(jax.vmap(f, in_axes=(0, None)))(batch, s)
    np.testing.assert_allclose(outs[0], out, rtol=1e-9, atol=1e-9)
    grads = jax.grad(lambda p: jnp.sum(jnp.tanh(f(p, s) / 100.0)))(params)
    for name in P.FIELDS:
        assert np.isfinite(float(getattr(grads, name))), f"{part}: d/d{name} is not finite"


def test_switching_function_is_eq_35():
    params = P.PAPER
    for v in (0.0, 0.03, 0.06, 0.1, 0.5):
        e = np.exp(-params.alpha * (v - params.v_a))
        assert float(base.switching(params, jnp.asarray(v))) == pytest.approx((1 - e) / (1 + e), abs=1e-12)


def test_yaw_following_adds_the_human_moment_to_eq_34(robot):
    """phi''_ref is eq. (34) plus follow_yaw times the human force's moment about the platform's
    vertical axis, (x_3rd x F)_z in Sigma_R, with x_3rd where MuJoCo puts the control point (site
    position less the axle midpoint, rotated into Sigma_R); off (0, the paper's) it is eq. (34)."""
    m, g = robot.mj_model, robot.geometry
    rng = np.random.default_rng(4)
    d = mujoco.MjData(m)
    for _ in range(3):
        phi = rng.uniform(-np.pi, np.pi)
        d.qpos[:] = rb.rest_qpos(robot, payload_mass=1.0, phi=phi)
        d.qpos[list(robot.idx.arm_qpos)] += rng.uniform(-0.4, 0.4, size=len(robot.idx.arm_qpos))
        mujoco.mj_forward(m, d)
        s = rb.sense(robot, d)
        q, qd = rb.chain_angles(s), rb.chain_rates(s)
        c, sn = np.cos(phi), np.sin(phi)
        cp = np.array([[c, sn, 0], [-sn, c, 0], [0, 0, 1]]) @ (d.site_xpos[robot.idx.cp_site] - d.qpos[:3])
        f = rng.normal(size=3) * 10.0
        moment = cp[0] * f[1] - cp[1] * f[0]
        assert float(base.human_yaw_torque(g, q, jnp.asarray(f))) == pytest.approx(moment, rel=1e-9, abs=1e-9)

        def phi_dd(follow_yaw, following="always"):
            params = P.as_arrays(P.PAPER._replace(follow_yaw=follow_yaw))
            return float(base.reference(g, params, q, qd, s.wheel_dot + s.q0_dot, s.phi_dot, jnp.zeros(4),
                                        jnp.asarray(f), jnp.zeros(4), following=following).phi_dd_ref)

        k = float(base.switching(P.PAPER, base.object_speed(
            g, q, qd, K.platform_velocity(g, s.wheel_dot + s.q0_dot)[0], s.phi_dot)))
        off = phi_dd(0.0)
        assert off == pytest.approx(float(base.configuration_acceleration(
            P.as_arrays(P.PAPER), k, K.manipulability_grad_q5(g, *K.horizontal_arm(g, q), q[1], q[5]), s.phi_dot)),
            rel=1e-12, abs=1e-12)
        assert phi_dd(2.5) - off == pytest.approx(2.5 * moment, rel=1e-9, abs=1e-9)
        # Design.yaw_following 'moving': the same moment weighted by (1 + k) / 2 of eq. (35)
        assert phi_dd(0.0, "moving") == off
        assert phi_dd(2.5, "moving") - off == pytest.approx(0.5 * (1 + k) * 2.5 * moment, rel=1e-9, abs=1e-9)


def test_moving_yaw_following_is_whole_while_moving_and_none_once_stopped():
    """(1 + k) / 2 at the switching function's ends (eq. 35): k = +1 fast, -1 at rest."""
    params = P.as_arrays(P.PAPER._replace(follow_yaw=3.0))
    fast, still = base.switching(params, jnp.asarray(1.0)), base.switching(params, jnp.asarray(0.0))
    assert float(base.yaw_following(params, jnp.asarray(0.7), fast)) == pytest.approx(3.0 * 0.7, rel=1e-12)
    assert abs(float(base.yaw_following(params, jnp.asarray(0.7), still))) < 1e-7
    assert float(base.yaw_following(params, jnp.asarray(0.7))) == pytest.approx(3.0 * 0.7, rel=1e-12)


def test_design_names_a_bad_yaw_following():
    with pytest.raises(ValueError, match="yaw_following 'sometimes'"):
        controller_lib.check_design(controller_lib.Design(yaw_following="sometimes"))


def test_controller_at_rest_holds_the_robot(robot, controller):
    """Standing still with the object: torques equal the static holding torques, no command to move."""
    s = _sensors(robot, 0.0)
    params = P.as_arrays(P.PAPER)
    st = controller.init(params, s, jnp.array([0.0, 0.0, -9.8]))
    u, _, info = controller.step(params, st, s)
    np.testing.assert_allclose(np.asarray(u[2:]), np.asarray(st.tau[2:]), atol=1e-6)
    assert abs(float(info.q0_cmd - info.q0)) < 1e-3
    np.testing.assert_allclose(np.asarray(info.f_hat), 0.0, atol=1e-9)


LIMITS = (jnp.array([-40.0, -40.0, -60.0, -60.0, -40.0, -20.0]), jnp.array([40.0, 40.0, 60.0, 60.0, 40.0, 20.0]))


def test_saturation_keeps_the_balance_channel_where_it_fits():
    """A turn demand far past the wheels' limit: the common (balance) torque is kept exactly and
    the differential (turn) torque gets what is left; per-joint clipping would lose the balance."""
    balance, turn = 25.0, 500.0
    tau = jnp.array([balance + turn, balance - turn, 70.0, -5.0, 1.0, -30.0])
    out = np.asarray(controller_lib.saturate(tau, *LIMITS, "balance_first"))
    assert 0.5 * (out[0] + out[1]) == pytest.approx(balance)
    assert 0.5 * (out[0] - out[1]) == pytest.approx(40.0 - balance)  # the rest of the torque turns
    np.testing.assert_allclose(out[2:], [60.0, -5.0, 1.0, -20.0])  # the arm is clipped per joint
    per_joint = np.asarray(controller_lib.saturate(tau, *LIMITS, "per_joint"))
    assert 0.5 * (per_joint[0] + per_joint[1]) == pytest.approx(0.0)  # the balance lost to the turn
    # a balance demand past the limit takes all of it; within the limits nothing changes
    assert np.asarray(controller_lib.saturate(jnp.array([90.0, 70.0, 0, 0, 0, 0.0]), *LIMITS))[:2].tolist() == [40.0, 40.0]
    small = jnp.array([3.0, -1.0, 2.0, 0.0, -1.0, 0.5])
    np.testing.assert_array_equal(np.asarray(controller_lib.saturate(small, *LIMITS)), np.asarray(small))


def test_unlimited_actuators_are_never_clipped(robot):
    from twmm_jax import robot as rb

    plant = controller_lib.plant_from_robot(rb.load(variant="ideal"))
    assert np.all(np.isinf(np.asarray(plant.ctrl_high)))
    tau = jnp.array([1e4, -1e4, 500.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(controller_lib.saturate(tau, plant.ctrl_low, plant.ctrl_high)), np.asarray(tau))


def test_the_controller_saturates_at_the_rated_torques_where_the_plant_has_none(robot):
    """Design.torque_limit: 'rated' (the default) bounds the ideal robot's torques at the MJCF's
    ctrlrange, which the modelled robot enforces; 'plant' leaves them unbounded there (the paper's
    model); on the modelled robot the two are the same limits."""
    from twmm_jax import robot as rb

    ideal = controller_lib.plant_from_robot(rb.load(variant="ideal"))
    modelled = controller_lib.plant_from_robot(robot)
    rated = controller_lib.Design()
    np.testing.assert_array_equal(np.asarray(ideal.rated_high), robot.mj_model.actuator_ctrlrange[:, 1])
    for plant in (ideal, modelled):
        low, high = controller_lib.torque_limits(plant, rated)
        np.testing.assert_array_equal(np.asarray(low), np.asarray(modelled.ctrl_low))
        np.testing.assert_array_equal(np.asarray(high), np.asarray(modelled.ctrl_high))
    low, high = controller_lib.torque_limits(ideal, controller_lib.Design(torque_limit="plant"))
    assert np.all(np.isinf(np.asarray(low))) and np.all(np.isinf(np.asarray(high)))
    tau = jnp.array([1e4, -1e4, 500.0, 0.0, 0.0, 0.0])
    clipped = np.asarray(controller_lib.saturate(tau, *controller_lib.torque_limits(ideal, rated)))
    np.testing.assert_array_equal(clipped[2:], [robot.mj_model.actuator_ctrlrange[2, 1], 0.0, 0.0, 0.0])
    assert np.abs(clipped[:2]).max() == robot.mj_model.actuator_ctrlrange[0, 1]
    with pytest.raises(ValueError, match="unknown torque_limit 'none'"):
        controller_lib.check_design(controller_lib.Design(torque_limit="none"))


def test_the_rtobs_rolled_gravity_is_mujocos_holding_torque_on_a_rolled_body(robot):
    """Design.rtob_gravity: at rest on a body rolled 0.2 rad, the torques that hold the arm
    (mj_rne's gravity, qfrc_bias at zero velocity) are what the 'roll' model explains, so its RTOB
    sees no human; the upright model (the paper's) leaves a lateral force at the control point,
    the arm's sideways weight read as a pull."""
    m, g = robot.mj_model, robot.geometry
    d = mujoco.MjData(m)
    roll = 0.2
    qpos = np.asarray(rb.rest_qpos(robot), float)
    q0, phi = (float(x) for x in rb.pitch_yaw(jnp.asarray(qpos[3:7])))
    qpos[3:7] = rb.yaw_pitch_quat(phi, q0, roll)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    s = rb.sense(robot, d)
    holding = d.qfrc_bias[list(robot.idx.arm_qvel[:4])]
    q = controller_lib.chain_angles(s)
    v = jnp.zeros(9)
    reac = {name: holding - np.asarray(controller_lib._rtob_model(g, q, v, r)[1])
            for name, r in (("upright", None), ("roll", s.roll))}
    np.testing.assert_allclose(reac["roll"], 0.0, atol=2e-5)  # the chain's and the MJCF's masses: test_kinematics
    phantom = observers.wrench_from_torques(controller_lib.wrench_jacobian(g, q), jnp.asarray(reac["upright"]))
    assert abs(float(phantom[1])) > 1.0  # N, sideways at the control point


def test_turn_limit_bounds_eq_34_on_unlimited_wheels_only(robot):
    """Design.turn_limit: 'auto' bounds |phi''_ref| at UNLIMITED_WHEELS_TURN_LIMIT on the ideal robot
    (no torque limit) and not at all on the modelled one; a number is that bound everywhere, inf is
    eq. (34) as printed; within the bound phi''_ref is eq. (34)'s own value."""
    ideal = controller_lib.plant_from_robot(rb.load(variant="ideal"))
    modelled = controller_lib.plant_from_robot(robot)
    auto = controller_lib.Design()
    assert controller_lib.turn_limit_for(ideal, auto) == controller_lib.UNLIMITED_WHEELS_TURN_LIMIT
    assert controller_lib.turn_limit_for(modelled, auto) == float("inf")
    for plant in (ideal, modelled):
        assert controller_lib.turn_limit_for(plant, controller_lib.Design(turn_limit=7.5)) == 7.5
    # the stop's reconfiguration with Table IV's K_p^phi far past the bound, and a small demand within it
    s = _sensors(robot, 0.0)
    q, qd, g = rb.chain_angles(s), rb.chain_rates(s), robot.geometry
    q = q.at[5].add(0.4)  # joint 5 turned: dV/dq5 away from 0

    def phi_dd(config_kp, limit):
        params = P.as_arrays(P.TABLE_IV._replace(config_kp=config_kp))
        return float(base.reference(g, params, q, qd, s.wheel_dot + s.q0_dot, s.phi_dot, jnp.zeros(4), jnp.zeros(3),
                                    jnp.zeros(4), turn_limit=limit).phi_dd_ref)

    literal = phi_dd(1.0e8, float("inf"))
    assert abs(literal) > 10 * controller_lib.UNLIMITED_WHEELS_TURN_LIMIT
    assert phi_dd(1.0e8, 20.0) == pytest.approx(np.sign(literal) * 20.0)
    small = phi_dd(1.0, float("inf"))
    assert 0 < abs(small) < 20.0 and phi_dd(1.0, 20.0) == small


@pytest.mark.parametrize("field,bad,match", [("manipulability", "root", "manipulability reading 'root'"),
                                             ("saturation", "none", "unknown saturation 'none'"),
                                             ("turn_limit", -1.0, "turn_limit must be 'auto', inf or a positive"),
                                             ("turn_limit", "big", "turn_limit must be 'auto', inf or a positive"),
                                             ("rtob_gravity", "tilted", "unknown rtob_gravity 'tilted'")])
def test_bad_design_is_a_one_line_error(robot, field, bad, match):
    with pytest.raises(ValueError, match=match) as e:
        controller_lib.make(robot, controller_lib.Design(**{field: bad}))
    assert "\n" not in str(e.value)
