"""sim.py: closed-loop rollouts reproduce the paper's result, start in equilibrium, agree across
engines on the whole scenario, and guard falls and divergence."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SHORT_STEPS
from twmm_jax import cost, human, sim
from twmm_jax import engine as E
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

C_VS_MJX_POS_TOL = 2e-3  # m: object and base positions, C engine vs MJX, over the whole scenario
C_VS_MJX_ANGLE_TOL = 2e-3  # rad: pitch and heading
REST_WINDOW = 0.5  # s: the start is in equilibrium over this window ...
REST_SPEED = P.PAPER.v_a / 10  # ... the object slower than this (m/s) ...
REST_FORCE = 1.0  # ... and the human's force below this (N)


@pytest.fixture(scope="session")
def paper_c(robot):
    """The paper's scenario with the working gains on the C engine (float64), and its metrics."""
    sc = human.scenario("paper")
    n = sim.n_steps_for(robot, human.duration(sc))
    trace = jax.tree.map(np.asarray, jax.jit(sim.make_rollout(robot, n, engine="c"))(P.as_arrays(P.PAPER), sc))
    return sc, n, trace, cost.metrics(trace, robot.dt * sim.DECIMATION)


@pytest.mark.slow
def test_paper_scenario_reproduces_figs_11_to_14(paper_c):
    """The working gains carry the object without a fall; k follows the object's speed; after the
    stop the platform turns to the hard-to-move configuration (V falls to a small fraction of its
    moving value) and settles before the end, while the human's force rises (Figs. 11-14)."""
    sc, n, tr, m = paper_c
    assert float(m.fell) == 0.0
    assert float(m.fall_margin) > 0.2 and float(m.balance_rms) < 0.05
    moving = np.linalg.norm(tr.obj_vel[:, :2], axis=1) > 0.1
    assert moving.sum() > 50 and np.all(tr.k[moving] > 0.9)  # k follows the speed
    t_stop = float(cost.stop_time(tr))
    assert t_stop == pytest.approx(float(np.asarray(sc.t_knots)[-2]), abs=0.011)
    hold = tr.t > t_stop + 0.5
    assert abs(float(tr.phi[-1] - tr.phi[hold][0])) > 0.5  # the platform turns after the stop
    assert float(m.v_ratio) < 0.5  # V falls to a fraction of its moving value
    assert np.isfinite(float(m.settle_time))  # the heading has settled before the end
    assert t_stop + float(m.settle_time) < float(tr.t[-1]) - 1.0
    f = np.linalg.norm(tr.f_hum[:, :2], axis=1)
    assert f[-1] > 2.0 * f[hold][0]  # the human's force rises while the platform turns


def test_every_scenario_starts_in_equilibrium(robot):
    """The first REST_WINDOW s of every named scenario and of randomised partners: the object
    still and the human's force near zero (the configuration control acts from t = 0)."""
    g = float(robot.geometry.gravity)
    sets = [S.build(S.SetSpec(names=tuple(human.SCENARIOS)), g), S.partner_range(g)]
    items = [jax.tree.map(lambda a, i=i: a[i], st.scenarios) for st in sets for i in range(st.size)]
    every = S.stack(items, [f"{i}" for i in range(len(items))])
    n = sim.n_steps_for(robot, REST_WINDOW)
    roll = jax.jit(jax.vmap(sim.make_rollout(robot, n, engine="c"), in_axes=(None, 0)))
    for name, params in (("working", P.PAPER), ("table_iv", P.TABLE_IV)):
        tr = jax.tree.map(np.asarray, roll(P.as_arrays(params), every.scenarios))
        rest = tr.t <= np.minimum(REST_WINDOW, np.asarray(every.scenarios.t_knots)[:, 1:2])  # before the walk
        speed = np.linalg.norm(tr.obj_vel[..., :2], axis=-1)
        force = np.linalg.norm(tr.f_hum[..., :2], axis=-1)
        assert np.all(speed[rest] < REST_SPEED), f"{name}: object speed {speed[rest].max():.4f} m/s at rest"
        assert np.all(force[rest] < REST_FORCE), f"{name}: human force {force[rest].max():.3f} N at rest"
        assert np.all(np.abs(tr.phi[rest]) < 1e-3), name  # no turn during the rest


@pytest.mark.slow
def test_closed_loop_c_engine_matches_mjx_over_the_whole_scenario(robot, paper_c):
    sc, n, ref, _ = paper_c
    tr = jax.tree.map(np.asarray, jax.jit(sim.make_rollout(robot, n, engine="mjx"))(P.as_arrays(P.PAPER), sc))
    np.testing.assert_allclose(tr.q0, ref.q0, atol=C_VS_MJX_ANGLE_TOL)
    np.testing.assert_allclose(tr.phi, ref.phi, atol=C_VS_MJX_ANGLE_TOL)
    np.testing.assert_allclose(tr.obj_pos, ref.obj_pos, atol=C_VS_MJX_POS_TOL)
    np.testing.assert_allclose(tr.base_pos, ref.base_pos, atol=C_VS_MJX_POS_TOL)


def test_fall_is_flagged_and_frozen(robot, c_rollout, scenario):
    """Gains of the wrong sign throw the robot over: the trace keeps its shape and finite values."""
    bad = P.as_arrays(P.PAPER._replace(wheel_kp=-900.0, wheel_kv=-60.0))  # unvalidated: the rollout must survive it
    q0 = float(rb.pitch_yaw(jnp.asarray(sim.rest_qpos(robot)[3:7]))[0])
    state0 = E.make(robot, "c").rest(rb.rest_qpos(robot, pitch=q0 + 0.2, payload_mass=1.0))  # a push
    tr = jax.tree.map(np.asarray, c_rollout(bad, scenario, state0))
    assert bool(tr.fallen[-1])
    first = int(np.argmax(tr.fallen))
    assert np.all(np.isfinite(tr.q0))
    np.testing.assert_allclose(tr.q0[first:], float(tr.q0[first]))  # frozen
    assert not bool(tr.diverged[-1])  # it fell; nothing went non-finite


def test_divergence_is_flagged_apart_from_a_fall(robot, c_rollout, scenario):
    state0 = E.make(robot, "c").rest(sim.rest_qpos(robot))
    state0 = state0._replace(qvel=state0.qvel.at[0].set(jnp.nan))
    tr = c_rollout(P.as_arrays(P.PAPER), scenario, state0)
    assert bool(tr.diverged[-1]) and bool(tr.fallen[-1])
    assert np.all(np.isfinite(np.asarray(tr.q0)))


def test_bad_horizon_is_an_error(robot):
    with pytest.raises(ValueError, match="multiple of decimation"):
        sim.make_rollout(robot, 105, 10)
    with pytest.raises(ValueError, match="horizon must be positive"):
        sim.n_steps_for(robot, 0.0)


def test_an_unrolled_segment_is_the_same_rollout(robot, c_rollout, scenario):
    """make_rollout(unroll=2): the segment's ten steps two a loop iteration, the same arithmetic."""
    eng = E.make(robot, "c")
    state0 = eng.rest(rb.rest_qpos_fn(robot)(scenario.object_weight / robot.geometry.gravity))
    params = P.as_arrays(P.PAPER)
    unrolled = jax.jit(sim.make_rollout(robot, SHORT_STEPS, engine=eng, unroll=2))(params, scenario, state0)
    for a, b in zip(jax.tree.leaves(unrolled), jax.tree.leaves(c_rollout(params, scenario, state0))):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert np.ptp(np.asarray(unrolled.q0)) > 0  # the robot moved: the comparison sees the loop
