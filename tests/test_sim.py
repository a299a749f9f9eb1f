"""sim.py: closed-loop rollouts reproduce the paper's result, agree with the C engine, and guard falls."""
import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from twmm_jax import cost, human, sim
from twmm_jax import robot as rb
from twmm_jax.control import controller as C
from twmm_jax.control import params as P

DECIMATION = 10
C_VS_MJX_POS_TOL = 2e-3  # m: object and base positions, C engine vs MJX, over the whole scenario
C_VS_MJX_ANGLE_TOL = 2e-3  # rad: pitch and heading


@pytest.fixture(scope="session")
def paper_run(robot):
    """The paper's scenario with the paper's gains, in MJX (float64), and its metrics."""
    sc = human.scenario("paper")
    n = sim.n_steps_for(robot, sc)
    n -= n % DECIMATION
    trace = jax.jit(sim.make_rollout(robot, n, DECIMATION))(P.as_arrays(P.PAPER), sc)
    return sc, n, jax.tree.map(np.asarray, trace), cost.metrics(trace, robot.dt * DECIMATION)


def _c_engine_rollout(robot, params, sc, n):
    """The same closed loop around mujoco.mj_step, the JAX controller called on the CPU."""
    m = copy.deepcopy(robot.mj_model)
    i = robot.idx
    m.body_mass[i.hand_body] = float(human.hand_mass(sc))
    d = mujoco.MjData(m)
    d.qpos[:] = rb.rest_qpos(robot, payload_mass=human.OBJECT_WEIGHT / float(robot.geometry.gravity))
    mujoco.mj_forward(m, d)
    ctl = C.make(robot)
    s0 = rb.sense(robot, d)
    t0 = rb.truth(robot, d)
    state = ctl.init(params, s0, sim._to_robot_frame(s0.phi, human.weight_force(sc)))
    step = jax.jit(ctl.step)
    force = jax.jit(lambda t, x, xd, xdd: human.human_force(sc, t, t0.ee_pos[:2], x, xd, xdd, robot.geometry.gravity))
    acc = np.zeros(3)
    rows = []
    for k in range(n):
        s = rb.sense(robot, d)
        tr = rb.truth(robot, d)
        u, state, _ = step(params, state, s)
        _, f_hand = force(d.time, tr.ee_pos[:2], tr.ee_vel[:2], acc[:2])
        d.ctrl[:] = np.asarray(u)
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[i.hand_body, :3] = np.asarray(f_hand + human.weight_force(sc))
        mujoco.mj_step(m, d)
        acc = (np.asarray(rb.truth(robot, d).ee_vel) - np.asarray(tr.ee_vel)) / m.opt.timestep
        if (k + 1) % DECIMATION == 0:
            s1 = rb.sense(robot, d)
            rows.append((float(s1.q0), float(s1.phi), *d.site_xpos[i.ee_site], *d.qpos[:3]))
    return np.array(rows)


def test_paper_scenario_reproduces_figs_11_to_14(paper_run):
    """Table IV (K_p^phi scaled) carries the object without a fall; after the stop the platform
    turns to the hard-to-move configuration, V falls, and the human's force rises (Figs. 11-14)."""
    sc, n, tr, m = paper_run
    assert float(m.fell) == 0.0
    assert float(m.pitch_max) < 0.8 * sim.FALL_PITCH
    assert float(m.tracking_rms) < 0.05  # the robot carries the object with the human
    moving = np.linalg.norm(tr.obj_vel[:, :2], axis=1) > 0.1
    assert moving.sum() > 50 and np.all(tr.k[moving] > 0.9)  # k follows the speed
    t_stop = float(np.asarray(sc.t_knots)[-2])
    hold = tr.t > t_stop + 0.5
    assert abs(float(tr.phi[-1] - tr.phi[hold][0])) > 0.5  # the platform turns after the stop
    assert float(m.v_end) < 0.6 * float(m.v_moving)  # V falls to a fraction of its moving value
    f = np.linalg.norm(tr.f_hum[:, :2], axis=1)
    assert f[-1] > 2.0 * f[hold][0]  # the human's force rises while the platform turns


def test_closed_loop_c_engine_matches_mjx(robot, paper_run):
    sc, n, tr, _ = paper_run
    ref = _c_engine_rollout(robot, P.as_arrays(P.PAPER), sc, n)
    np.testing.assert_allclose(tr.q0, ref[:, 0], atol=C_VS_MJX_ANGLE_TOL)
    np.testing.assert_allclose(tr.phi, ref[:, 1], atol=C_VS_MJX_ANGLE_TOL)
    np.testing.assert_allclose(tr.obj_pos, ref[:, 2:5], atol=C_VS_MJX_POS_TOL)
    np.testing.assert_allclose(tr.base_pos, ref[:, 5:8], atol=C_VS_MJX_POS_TOL)


@pytest.fixture(scope="session")
def short_rollout(robot):
    """A 1 s rollout of the paper's scenario, jitted once."""
    return jax.jit(sim.make_rollout(robot, 1000, 50))


def test_fall_is_flagged_and_frozen(robot, short_rollout):
    """Gains of the wrong sign throw the robot over: the trace keeps its shape and finite values."""
    bad = P.as_arrays(P.PAPER._replace(wheel_kp=-900.0))  # unvalidated: the rollout must survive it
    qpos = rb.rest_qpos(robot, payload_mass=1.0)
    q0 = float(rb.pitch_yaw(jnp.asarray(qpos[3:7]))[0])
    d0 = rb.mjx_data(robot, rb.rest_qpos(robot, pitch=q0 + 0.05, payload_mass=1.0))  # a small push
    tr = short_rollout(bad, human.scenario("paper"), d0)
    assert bool(tr.fallen[-1])
    first = int(np.argmax(np.asarray(tr.fallen)))
    assert np.all(np.isfinite(np.asarray(tr.q0)))
    np.testing.assert_allclose(np.asarray(tr.q0[first:]), float(tr.q0[first]))  # frozen
    assert not bool(tr.diverged[-1])  # it fell; nothing went non-finite


def test_divergence_is_flagged_apart_from_a_fall(robot, short_rollout):
    d0 = rb.mjx_data(robot, rb.rest_qpos(robot, payload_mass=1.0))
    d0 = d0.replace(qvel=d0.qvel.at[0].set(jnp.nan))
    tr = short_rollout(P.as_arrays(P.PAPER), human.scenario("paper"), d0)
    assert bool(tr.diverged[-1]) and bool(tr.fallen[-1])
    assert np.all(np.isfinite(np.asarray(tr.q0)))


def test_rollout_vmaps_over_params(robot, short_rollout):
    sc = human.scenario("paper")
    batch = P.stack([P.PAPER, P.PAPER._replace(wheel_kp=600.0)])
    traces = jax.vmap(short_rollout, in_axes=(0, None))(batch, sc)
    single = short_rollout(P.as_arrays(P.PAPER._replace(wheel_kp=600.0)), sc)
    np.testing.assert_allclose(np.asarray(traces.q0[1]), np.asarray(single.q0), atol=1e-10)


def test_bad_horizon_is_an_error(robot):
    with pytest.raises(ValueError, match="multiple of decimation"):
        sim.make_rollout(robot, 105, 10)
