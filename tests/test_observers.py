"""control/observers.py: the DOB rejects a disturbance; the RTOB estimates a known force (C engine)."""
import jax
import mujoco
import numpy as np
import pytest

from twmm_jax import robot as rb
from twmm_jax.control import controller as controller_lib
from twmm_jax.control import observers
from twmm_jax.control import params as P

DOB_TRACK_TOL = 0.02  # relative to the disturbance's effect without the DOB
RTOB_REL_TOL = 0.10


@pytest.mark.parametrize("g_dob", [30.0, 100.0])
def test_dob_rejects_a_constant_disturbance(g_dob):
    """1-DOF joint, true inertia 1.5x nominal, 5 N m step disturbance; PD acceleration reference."""
    dt, j_true, j_n, dist = 1e-3, 0.45, 0.3, 5.0
    kp, kv = 400.0, 40.0

    def run(use_dob):
        q = qd = 0.0
        y = 0.0
        tau = 0.0
        errs = []
        for k in range(int(2.0 / dt)):
            y, tau_dis = observers.dob_update(y, tau, qd, j_n, g_dob, dt)
            qdd_ref = kp * (0.0 - q) + kv * (0.0 - qd)
            tau = float(observers.dob_torque(qdd_ref, j_n, tau_dis if use_dob else 0.0))
            qdd = (tau + dist) / j_true
            qd += qdd * dt
            q += qd * dt
            errs.append(q)
        return np.array(errs)

    with_dob, without = run(True), run(False)
    settle = int((5.0 / g_dob + 0.2) / 1e-3)
    offset = abs(without[-1])  # the steady error a PD alone leaves
    assert offset > 1e-3
    assert np.max(np.abs(with_dob[settle:])) < DOB_TRACK_TOL * offset + 1e-5


def test_rtob_estimates_a_known_force_at_the_control_point(robot):
    """The whole controller on the C engine; a constant force at the control point; its estimate."""
    m = robot.mj_model
    i = robot.idx
    # a stiff-footed platform (large virtual mass and damping) so the robot stays near its place
    params = P.as_arrays(P.PAPER._replace(follow_m=500.0, follow_d=1000.0))
    ctl = controller_lib.make(robot)
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot)
    mujoco.mj_forward(m, d)
    state = ctl.init(params, rb.sense(robot, d))
    step = jax.jit(ctl.step)
    force = np.array([4.0, -3.0, 2.0])  # N, world frame (the robot starts with heading 0)
    link3 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link3")
    for _ in range(1500):
        u, state, info = step(params, state, rb.sense(robot, d))
        d.ctrl[:] = np.asarray(u)
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[link3, :3] = force
        d.xfrc_applied[link3, 3:] = np.cross(d.site_xpos[i.cp_site] - d.xipos[link3], force)
        mujoco.mj_step(m, d)
    phi = float(rb.sense(robot, d).phi)
    c, s = np.cos(phi), np.sin(phi)
    force_r = np.array([c * force[0] + s * force[1], -s * force[0] + c * force[1], force[2]])
    np.testing.assert_allclose(np.asarray(info.f_hat), force_r, rtol=0, atol=RTOB_REL_TOL * np.linalg.norm(force))
