"""engine.py: MuJoCo's C engine under jax.pure_callback steps exactly what MJX steps (float64), a
batch in one callback over threads; inactive items are left as they are, bad input comes back
non-finite, and a gradient through it is refused."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from twmm_jax import engine as E
from twmm_jax import sim
from twmm_jax.control import params as P

TRACE_TOL = 1e-9  # float64: the same closed loop, C engine against MJX, over SHORT_STEPS


def test_c_engine_closed_loop_matches_mjx(c_rollout, mjx_rollout, scenario):
    """The whole closed loop (controller, human, guards) on both engines over the short task."""
    params = P.as_arrays(P.PAPER)
    c = jax.tree.map(np.asarray, c_rollout(params, scenario))
    m = jax.tree.map(np.asarray, mjx_rollout(params, scenario))
    assert np.abs(m.f_hum).max() > 1.0  # the human pulls: the comparison is not of a robot at rest
    for name in sim.Trace._fields:
        np.testing.assert_allclose(getattr(c, name), getattr(m, name), atol=TRACE_TOL, err_msg=name)


def test_one_step_matches_mj_step(robot):
    """engine.step of a CState against mujoco.mj_step on an MjData from the same state."""
    eng = E.make(robot, "c")
    s = eng.rest(sim.rest_qpos(robot))
    ctrl = jnp.array([1.0, -2.0, 0.5, -8.0, -14.0, -5.0])
    wrench = jnp.array([3.0, -1.0, -9.8, 0.0, 0.0, 0.2])
    out = jax.jit(eng.step)(jnp.asarray(1.18), s, ctrl, wrench)
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = sim.rest_qpos(robot)
    mujoco.mj_forward(m, d)
    m.body_mass[robot.idx.hand_body], old = 1.18, float(m.body_mass[robot.idx.hand_body])
    try:
        d.ctrl[:] = np.asarray(ctrl)
        d.xfrc_applied[robot.idx.hand_body] = np.asarray(wrench)
        mujoco.mj_step(m, d)
    finally:
        m.body_mass[robot.idx.hand_body] = old
    np.testing.assert_allclose(np.asarray(out.qpos), d.qpos, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.qvel), d.qvel, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.qacc_warmstart), d.qacc_warmstart, atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.site_xpos), d.site_xpos, atol=1e-12)


def test_batch_steps_in_one_callback_inactive_and_bad_items(robot):
    eng = E.make(robot, "c", threads=2)
    s = eng.rest(sim.rest_qpos(robot))
    batch = jax.tree.map(lambda a: jnp.stack([a] * 4), s)
    batch = batch._replace(qvel=batch.qvel.at[3, 0].set(jnp.nan))  # item 3: a bad state
    ctrl = jnp.zeros((4, 6)).at[:, 0].set(jnp.array([0.0, 5.0, 5.0, 0.0]))
    active = jnp.array([True, True, False, True])  # item 2: a fallen robot, left as it is
    out = jax.jit(jax.vmap(eng.step))(jnp.full(4, 1.18), batch, ctrl, jnp.zeros((4, 6)), active)
    np.testing.assert_allclose(np.asarray(out.qpos[2]), np.asarray(s.qpos))
    np.testing.assert_allclose(np.asarray(out.time[:2]), float(s.time) + robot.dt)
    assert not np.allclose(np.asarray(out.qvel[0]), np.asarray(out.qvel[1]))  # items are stepped apart
    assert not np.all(np.isfinite(np.asarray(out.qpos[3])))


def test_gradient_through_the_c_engine_is_refused(robot):
    eng = E.make(robot, "c")
    s = eng.rest(sim.rest_qpos(robot))
    with pytest.raises(Exception, match="(?i)callback|differentiat|jvp"):
        jax.grad(lambda u: eng.step(jnp.asarray(1.18), s, u, jnp.zeros(6)).qpos.sum())(jnp.zeros(6))


def test_unknown_engine_is_an_error(robot):
    with pytest.raises(ValueError, match="unknown engine 'warp'; known: mjx, c"):
        E.make(robot, "warp")


def test_two_rollouts_at_once_each_step_their_own_data(c_rollout, scenario):
    """The C engine's stepper is shared by every execution of a rollout: two threads running it at
    once (XLA:CPU runs them side by side) each get what the rollout gives alone (one MjData shared
    between them crashed the process)."""
    from concurrent.futures import ThreadPoolExecutor

    sets = [P.as_arrays(P.PAPER), P.as_arrays(P.PAPER._replace(wheel_kp=P.PAPER.wheel_kp * 1.5))]
    alone = [jax.tree.map(np.asarray, c_rollout(p, scenario)) for p in sets]
    with ThreadPoolExecutor(2) as pool:
        both = list(pool.map(lambda p: jax.tree.map(np.asarray, jax.block_until_ready(c_rollout(p, scenario))), sets))
    assert not np.allclose(alone[0].q0, alone[1].q0)  # two different rollouts
    for a, b in zip(alone, both):
        for name in sim.Trace._fields:
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)


def test_the_batch_stepper_equals_one_mj_step_per_item(robot):
    """engine.c_stepper (mujoco.batch.Batch on two threads) against a loop of mujoco.mj_step on one
    MjData, item by item over 20 steps: each item its own hand mass, controls and wrench, one item
    inactive (left as it is), bit for bit."""
    stepper = E.c_stepper(robot, threads=2)
    m, hand = robot.mj_model, robot.idx.hand_body
    d = mujoco.MjData(m)
    d.qpos[:] = sim.rest_qpos(robot)
    mujoco.mj_forward(m, d)
    n, rng = 5, np.random.default_rng(0)
    state = np.tile(np.concatenate([[d.time], d.qpos, d.qvel, d.qacc_warmstart]), (n, 1))
    masses, active = 0.5 + rng.uniform(0, 2, n), np.array([1, 1, 0, 1, 1.0])
    nget = state.shape[1]
    loop, start = state.copy(), state.copy()
    old_mass = float(m.body_mass[hand])
    try:
        for _ in range(20):
            ctrl, wrench = rng.normal(0, 2, (n, m.nu)), rng.normal(0, 5, (n, 6))
            out = stepper(np.concatenate([state, ctrl, wrench, masses[:, None], active[:, None]], axis=1))
            for i in np.flatnonzero(active):
                m.body_mass[hand] = masses[i]
                mujoco.mj_setState(m, d, np.concatenate([loop[i], ctrl[i]]), E._SET)
                d.xfrc_applied[hand] = wrench[i]
                mujoco.mj_step(m, d)
                mujoco.mj_getState(m, d, loop[i], E._GET)
                np.testing.assert_array_equal(out[i, nget:nget + d.site_xpos.size], d.site_xpos.ravel())
            state = out[:, :nget]
            np.testing.assert_array_equal(state, loop)
    finally:
        m.body_mass[hand] = old_mass
    assert not np.allclose(state[0], state[1])  # the items moved apart
    np.testing.assert_array_equal(state[2], start[2])  # the inactive item is left as it was


def test_mjx_engine_names_an_unknown_implementation(robot):
    with pytest.raises(ValueError, match="unknown MJX implementation 'cuda'; known: jax, warp"):
        E.mjx_engine(robot, "cuda")
