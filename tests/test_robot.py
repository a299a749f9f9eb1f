"""The MJCF model (Table III), robot.py's loading, index maps and sensing, and MJX vs MuJoCo C."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from twmm_jax import kinematics
from twmm_jax import robot as rb

# Table III of the paper: the oracle for the model file.
TABLE_III_MASS = {"link0": 5.2, "link1": 1.35, "link2": 1.35, "link3": 0.5, "link4": 0.5, "link5": 0.5,
                  "wheel_r": 4.2, "wheel_l": 4.2}
TABLE_III_LENGTH = {"l0": 0.20, "l1": 0.30, "l2": 0.30, "l3": 0.10, "l4": 0.10, "l5": 0.10, "R": 0.20}
MJX_STEPS = 500
MJX_QPOS_TOL = 1e-6  # rad or m, after 500 steps in float64
MJX_QVEL_TOL = 1e-5  # rad/s or m/s
NO_SLIP_REL_TOL = 0.02  # (13), (15) within 2% after transients
LATERAL_REL_TOL = 0.01  # lateral creep of MuJoCo's soft friction, relative to v_p


def _body(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


def _site(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)


def test_table_iii_masses(robot):
    m = robot.mj_model
    for name, mass in TABLE_III_MASS.items():
        assert m.body_mass[_body(m, name)] == pytest.approx(mass, abs=1e-12), name


def test_table_iii_lengths(robot):
    m = robot.mj_model
    pos = lambda b: m.body_pos[_body(m, b)]  # noqa: E731
    lengths = {
        "l0": pos("link1")[2],  # axle to shoulder along the body
        "l1": np.linalg.norm(pos("link2")),
        "l2": np.linalg.norm(pos("link3")),
        "l3": np.linalg.norm(m.site_pos[_site(m, "control_point")]),
        "l4": np.linalg.norm(pos("link5")),
        "l5": np.linalg.norm(m.site_pos[_site(m, "end_effector")]),
        "R": m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "wheel_r")][0],
    }
    assert np.linalg.norm(pos("link4")) == pytest.approx(lengths["l3"])  # joint 5 sits at the control point
    for name, value in TABLE_III_LENGTH.items():
        assert lengths[name] == pytest.approx(value, abs=1e-12), name
    assert robot.geometry.wheel_radius == pytest.approx(0.20)
    assert robot.geometry.tread > 0


def test_actuators_and_passive_joints(robot):
    m = robot.mj_model
    actuated = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[a, 0]) for a in range(m.nu)}
    assert actuated == {"wheel_r", "wheel_l", "q1", "q2", "q3", "q4"}
    for j in ("q5", "q6"):
        dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]
        assert m.dof_damping[dof] > 0


def test_only_wheels_touch_floor(robot):
    m = robot.mj_model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    pairs = {tuple(sorted((m.pair_geom1[i], m.pair_geom2[i]))) for i in range(m.npair)}
    assert pairs == {tuple(sorted((floor, g))) for g in robot.idx.wheel_geoms}


@pytest.mark.parametrize("bad", ["missing", "malformed"])
def test_bad_model_file_one_line_error(tmp_path, bad):
    path = tmp_path / "robot.xml"
    if bad == "malformed":
        path.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(rb.ModelError) as e:
        rb.load_mj_model(path)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg


def test_sense_reads_pitch_yaw_and_joints(robot):
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot, pitch=-0.3, phi=0.7)
    d.qpos[list(robot.idx.arm_qpos)] = [0.1, -1.2, 1.5, 0.2, -0.4, 0.3]
    d.qvel[:] = np.random.default_rng(0).normal(size=m.nv)
    mujoco.mj_forward(m, d)
    s = rb.sense(robot, d)
    assert float(s.q0) == pytest.approx(-0.3, abs=1e-12)
    assert float(s.phi) == pytest.approx(0.7, abs=1e-12)
    np.testing.assert_allclose(s.q, [0.1, -1.2, 1.5, 0.2, -0.4, 0.3])
    # IMU: body-frame angular velocity y is the pitch rate, world z the yaw rate
    i = robot.idx
    omega = d.qvel[i.root_qvel + 3 : i.root_qvel + 6]
    xmat = d.xmat[i.base_body].reshape(3, 3)
    assert float(s.q0_dot) == pytest.approx(omega[1])
    assert float(s.phi_dot) == pytest.approx((xmat @ omega)[2])
    t = rb.truth(robot, d)
    np.testing.assert_allclose(t.ee_pos, d.site_xpos[i.ee_site])
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, i.ee_site, vel, 0)
    np.testing.assert_allclose(t.ee_vel, vel[3:], atol=1e-12)
    np.testing.assert_allclose(t.cp_pos, d.site_xpos[i.cp_site])
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, i.cp_site, vel, 0)
    np.testing.assert_allclose(t.cp_vel, vel[3:], atol=1e-12)
    # the object's posture for the human's grip: link 5's x (its axis) and z axes, its angular velocity
    frame = d.xmat[i.ee_body].reshape(3, 3)
    np.testing.assert_allclose(t.obj_axis, frame[:, 0], atol=1e-12)
    np.testing.assert_allclose(t.obj_up, frame[:, 2], atol=1e-12)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, i.ee_body, vel, 0)
    np.testing.assert_allclose(t.obj_omega, vel[:3], atol=1e-12)


def _torques(xp, t, qpos, qvel, hold, robot):
    """A non-trivial torque law: sinusoids on every motor over a PD hold of the arm (N m).

    Pure open-loop torques let the arm fall and its passive joints spin, which is chaotic: the
    two engines' round-off then grows without bound. The hold keeps the motion regular.
    """
    i = robot.idx
    aq, av = np.array(i.arm_qpos[:4]), np.array(i.arm_qvel[:4])
    arm = 80.0 * (hold - qpos[aq]) - 6.0 * qvel[av]
    waves = xp.stack([3 * xp.sin(7 * t) + 1.0, 2 * xp.cos(5 * t), 5 * xp.sin(3 * t), 8 * xp.sin(4 * t) - 2,
                      4 * xp.cos(6 * t), 1.5 * xp.sin(9 * t)])
    return waves + xp.concatenate([xp.zeros(2), arm])


def test_mjx_step_matches_mj_step(robot):
    m = robot.mj_model
    dt = m.opt.timestep
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot, pitch=0.15)  # tilted start
    mujoco.mj_forward(m, d)
    hold = np.array(d.qpos[list(robot.idx.arm_qpos[:4])])
    dx0 = rb.mjx_data(robot, d.qpos, d.qvel)
    qpos_c, qvel_c = [], []
    for k in range(MJX_STEPS):
        d.ctrl[:] = _torques(np, k * dt, d.qpos, d.qvel, hold, robot)
        mujoco.mj_step(m, d)
        qpos_c.append(d.qpos.copy())
        qvel_c.append(d.qvel.copy())

    @jax.jit
    def run(dx):
        def body(dx, k):
            u = _torques(jnp, k * dt, dx.qpos, dx.qvel, jnp.asarray(hold), robot)
            dx = mjx.step(robot.mjx_model, dx.replace(ctrl=u))
            return dx, (dx.qpos, dx.qvel)

        return jax.lax.scan(body, dx, jnp.arange(MJX_STEPS))[1]

    qpos_x, qvel_x = run(dx0)
    assert np.max(np.abs(np.asarray(qpos_x) - np.array(qpos_c))) < MJX_QPOS_TOL
    assert np.max(np.abs(np.asarray(qvel_x) - np.array(qvel_c))) < MJX_QVEL_TOL
    # the trajectory is not trivial: the body pitched, the robot moved, the passive joints turned
    qpos_c = np.array(qpos_c)
    assert np.ptp(qpos_c[:, 0]) > 0.01
    assert np.ptp(qpos_c[:, robot.idx.arm_qpos[4]]) > 0.01


class _State(NamedTuple):
    """What robot.sense reads of a state."""

    qpos: jax.Array
    qvel: jax.Array


def test_rolls_without_slip(robot):
    """C engine: a pitch PD plus a scripted differential torque; measure (13), (15) and the constraint."""
    m = robot.mj_model
    g = robot.geometry
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot)
    mujoco.mj_forward(m, d)
    q0_bal = float(rb.sense(robot, d).q0)
    i = robot.idx
    hold = np.array(d.qpos[list(i.arm_qpos[:4])])
    rows = []
    sense = jax.jit(lambda qpos, qvel: rb.sense(robot, _State(qpos, qvel)))
    for k in range(3000):
        s = sense(d.qpos.copy(), d.qvel.copy())
        v = d.qvel[0] * np.cos(float(s.phi)) + d.qvel[1] * np.sin(float(s.phi))
        lean = q0_bal + np.clip(0.3 * (0.5 - v), -0.1, 0.1)  # lean towards 0.5 m/s
        common = 80 * (float(s.q0) - lean) + 10 * float(s.q0_dot)
        diff = 1.0 * (0.5 - float(s.phi_dot)) if k > 500 else 0.0  # turn at 0.5 rad/s
        arm = 200 * (hold - d.qpos[list(i.arm_qpos[:4])]) - 10 * d.qvel[list(i.arm_qvel[:4])] + d.qfrc_bias[list(i.arm_qvel[:4])]
        d.ctrl[:] = np.concatenate([[common + diff, common - diff], arm])
        mujoco.mj_step(m, d)
        if k > 1500:
            s = sense(d.qpos.copy(), d.qvel.copy())
            wheel_abs = np.asarray(s.wheel_dot) + float(s.q0_dot)  # absolute wheel rates
            v_pred, phid_pred = kinematics.platform_velocity(g, jnp.asarray(wheel_abs))
            vx, vy = d.qvel[0], d.qvel[1]
            phi = float(s.phi)
            v_meas = vx * np.cos(phi) + vy * np.sin(phi)
            lateral = kinematics.nonholonomic_residual(vx, vy, phi)
            rows.append((v_meas, float(v_pred), float(s.phi_dot), float(phid_pred), float(lateral)))
    rows = np.array(rows)
    assert np.all(np.abs(rows[:, 0]) > 0.05) and np.all(np.abs(rows[:, 2]) > 0.05), "robot must move and turn"
    np.testing.assert_allclose(rows[:, 1], rows[:, 0], rtol=NO_SLIP_REL_TOL)
    np.testing.assert_allclose(rows[:, 3], rows[:, 2], rtol=NO_SLIP_REL_TOL)
    assert np.max(np.abs(rows[:, 4])) < LATERAL_REL_TOL * np.min(np.abs(rows[:, 0]))


def test_rest_qpos_balances_and_levels_link3(robot):
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot, payload_mass=0.0)
    mujoco.mj_forward(m, d)
    # the COM of the robot above its wheels' axle: no gravity torque to tip it
    assert abs(d.subtree_com[robot.idx.base_body][0] - d.qpos[0]) < 1e-6  # the hand body weighs 1e-6 kg
    s = rb.sense(robot, d)
    assert float(s.q0 + s.q[1] + s.q[2] + s.q[3]) == pytest.approx(0.0, abs=1e-9)


def test_rest_qpos_fn_is_rest_qpos_in_jax(robot):
    """The traceable rest pose (each scenario's object) against the numpy one: the same pitch and
    arm, the settled height interpolated to within a micrometre."""
    payloads = [0.5, 1.0, 2.5]
    got = np.asarray(jax.jit(jax.vmap(rb.rest_qpos_fn(robot)))(jnp.asarray(payloads)))
    height = robot.idx.root_qpos + 2
    for payload, q in zip(payloads, got):
        ref = rb.rest_qpos(robot, payload_mass=payload)
        np.testing.assert_allclose(np.delete(q, height), np.delete(ref, height), atol=1e-12)
        assert abs(q[height] - ref[height]) < 1e-6


def test_ideal_variant_has_no_limits_and_no_slip():
    ideal, modelled = rb.load(variant="ideal").mj_model, rb.load().mj_model
    assert not ideal.actuator_ctrllimited.any() and modelled.actuator_ctrllimited.all()
    mu = ideal.numeric_data[ideal.numeric_adr[mujoco.mj_name2id(ideal, mujoco.mjtObj.mjOBJ_NUMERIC, "ideal_friction")]]
    assert mu >= 10 * modelled.pair_friction[:, 0].max()
    np.testing.assert_allclose(ideal.pair_friction[:, :2], mu)
    assert ideal.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    np.testing.assert_array_equal(ideal.body_mass, modelled.body_mass)  # the robot itself is the same
    with pytest.raises(ValueError, match="unknown robot variant 'soft'"):
        rb.load(variant="soft")
