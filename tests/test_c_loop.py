"""c_loop.py: the host-driven C-engine loop gives the trace of the rollout that runs inside XLA
(sim.make_rollout(engine="c"), the suite's c_rollout), item by item, falls included; and so does
the tuner's guard reference computed through it."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SHORT_STEPS, tuner_config
from twmm_jax import c_loop
from twmm_jax.control import params as P

TOL = 1e-8  # absolute, every field: two compilations of the same arithmetic round differently (~1e-13 seen)


def _items(scenario):
    """Three parameter sets (the working gains, 20 % spread, and wrong-signed wheel gains that fall)
    and the scenario, a 1.5 x damper of a human for the middle one."""
    rng = np.random.default_rng(3)
    spread = P.Params(*[v * s for v, s in zip(P.PAPER, np.exp(0.2 * rng.normal(size=len(P.FIELDS))))])
    params = [P.PAPER, spread, P.PAPER._replace(wheel_kp=-900.0, wheel_kv=-60.0)]
    scenarios = [scenario, scenario._replace(human_d=scenario.human_d * 1.5), scenario]
    return params, scenarios


@pytest.fixture(scope="module")
def two_part_run(robot):
    """The loop stepping a batch in two parts: one compilation for this module's batches of three."""
    return c_loop.make_batch_rollout(robot, SHORT_STEPS, groups=2)


def _stack(xs):
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *xs)


def test_host_loop_equals_the_rollout_in_xla(two_part_run, c_rollout, scenario):
    """Three items stepped in two parts (the second padded): each item's trace equals its rollout
    inside XLA's loop, the fallen one (frozen after its fall) too."""
    params, scenarios = _items(scenario)
    trace = two_part_run(_stack([P.as_arrays(p) for p in params]), _stack(scenarios))
    assert trace.t.shape == (3, SHORT_STEPS // 10)
    falls = []
    for i, (p, sc) in enumerate(zip(params, scenarios)):
        ref = c_rollout(P.as_arrays(p), sc)
        for name, a, b in zip(trace._fields, trace, ref):
            assert np.asarray(a[i]).dtype == np.asarray(b).dtype, name
            np.testing.assert_allclose(np.asarray(a[i], float), np.asarray(b, float), atol=TOL, rtol=0, err_msg=name)
        falls.append(bool(np.asarray(ref.fallen)[-1]))
    assert falls == [False, False, True]  # the check covers a fall


def test_batches_of_two_lengths_in_one_loop_give_each_ones_own_trace(two_part_run, scenario):
    """run.many steps two batches in one loop, the shorter stopping at its own end: each trace is
    the one its batch gives alone, bit for bit (the same parts and calls, interleaved)."""
    params, scenarios = _items(scenario)
    first = (_stack([P.as_arrays(p) for p in params]), _stack(scenarios), SHORT_STEPS)
    second = (_stack([P.as_arrays(p) for p in params[::-1]]), _stack(scenarios[:1] * 3), SHORT_STEPS // 2)
    together = two_part_run.many([first, second])
    for (p, sc, n), tr in zip([first, second], together):
        alone = two_part_run(p, sc, n_steps=n)
        assert tr.t.shape == (3, n // 10)
        for name, a, b in zip(tr._fields, tr, alone):
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_bad_batches_are_errors(robot, scenario):
    with pytest.raises(ValueError, match="groups must be a positive"):
        c_loop.make_batch_rollout(robot, SHORT_STEPS, groups=0)
    with pytest.raises(ValueError, match="multiple of decimation"):
        c_loop.make_batch_rollout(robot, SHORT_STEPS + 1)
    run = c_loop.make_batch_rollout(robot, SHORT_STEPS)
    two = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * 2), P.as_arrays(P.PAPER))
    three = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * 3), scenario)
    with pytest.raises(ValueError, match="one leading batch axis"):
        run(two, three)


def test_over_set_pairs_each_candidate_with_each_scenario():
    """over_set's (i, j) item is candidate i on scenario j (a stand-in run that returns its inputs)."""
    params = {"gain": np.array([10.0, 20.0])}
    scenarios = {"mass": np.array([1.0, 2.0, 3.0]), "path": np.arange(6.0).reshape(3, 2)}
    out = c_loop.over_set(lambda p, s: {"gain": p["gain"], "mass": s["mass"], "path": s["path"]}, params, scenarios)
    assert out["gain"].shape == (2, 3) and out["path"].shape == (2, 3, 2)
    np.testing.assert_array_equal(out["gain"], [[10.0] * 3, [20.0] * 3])
    np.testing.assert_array_equal(out["mass"], [[1.0, 2.0, 3.0]] * 2)
    np.testing.assert_array_equal(out["path"][1, 2], [4.0, 5.0])


def test_the_tuners_guard_reference_is_the_base_gains_balance_on_each_scenario(tuner_problem, c_rollout, robot):
    """The tuner's Problem holds the loss's balance guard to the base gains' own balance deviation on
    each training scenario, computed through this loop; here against the scan's rollout of the same
    gains (c_rollout) and cost.metrics; and its training loss is guarded (the tuner's search weights)."""
    from twmm_jax import cost, sim

    assert tuner_problem.reference is not None and tuner_problem.reference.balance.shape == (tuner_problem.scenarios.size,)
    assert cost.LossWeights(**tuner_config()["weights"]).guard > 0
    for j in range(tuner_problem.scenarios.size):
        sc = jax.tree.map(lambda a, j=j: a[j], tuner_problem.scenarios.scenarios)
        trace = c_rollout(tuner_problem.base, sc)
        want = float(cost.metrics(trace, robot.dt * sim.DECIMATION).balance_rms)
        assert tuner_problem.reference.balance[j] == pytest.approx(want, rel=1e-9)
        assert want > 0



def test_a_set_of_two_lengths_runs_in_two_batches_each_over_its_own_horizon(robot, c_rollout):
    """A training set whose scenarios differ in length by more than twice runs in two batches
    (problem.length_buckets), each to its own end, through one compiled loop: every candidate's loss
    over the set is the mean of each scenario's alone over its own steps (here from the rollout
    inside XLA, c_rollout, over SHORT_STEPS: the short scenario's first 150 steps are those of a
    150-step rollout), with the guard's reference of each, and its peak the larger of the two."""
    from tune import problem as PR
    from twmm_jax import batch as B
    from twmm_jax import cost, human, sim
    from twmm_jax import scenarios as S

    walk = lambda *p: human.make_scenario(*human.segments(*p))  # noqa: E731
    long = walk((0.05, (0, 0)), (0.15, (0.3, 0.03)), (0.1, (0.3, 0.03)), (0.1, (0, 0)))  # 0.4 s
    short = walk((0.05, (0, 0)), (0.05, (0.2, 0.0)), (0.05, (0, 0)))  # 0.15 s
    sset = S.stack([long, short], ["long", "short"])
    cfg = tuner_config(horizon=0.0)
    problem = PR.build(cfg, robot, scenarios=sset)
    assert problem.buckets == (((0,), SHORT_STEPS), ((1,), 150)) and problem.n_steps == SHORT_STEPS
    weights = cost.LossWeights(**cfg["weights"])
    z = np.stack([problem.z0, problem.z0 + 0.3 * np.random.default_rng(0).normal(size=problem.z0.size)])
    cands = [P.as_arrays(P.PAPER._replace(**dict(zip(problem.names, map(float, th))))) for th in PR.theta_of(problem, z)]

    def alone(params, j, rows, reference=None):
        trace = c_rollout(params, jax.tree.map(lambda a: a[j], sset.scenarios))
        return B.evaluation_of(jax.tree.map(lambda a: a[:rows], trace), robot.dt * sim.DECIMATION, weights, reference)

    rows = (SHORT_STEPS // sim.DECIMATION, 150 // sim.DECIMATION)
    base = [alone(P.as_arrays(P.PAPER), j, rows[j]).metrics for j in range(2)]
    refs = [cost.Reference(balance=m.balance_rms, v_ratio=m.v_ratio_loss, force=m.force_rms) for m in base]
    np.testing.assert_allclose(problem.reference.balance, [float(r.balance) for r in refs], rtol=1e-8)
    np.testing.assert_allclose(problem.reference.v_ratio, [float(r.v_ratio) for r in refs], rtol=1e-8)
    np.testing.assert_allclose(problem.reference.force, [float(r.force) for r in refs], rtol=1e-8)  # the CPU default's relative burden
    got = jax.device_get(problem.evaluate_batch(z, sset.scenarios, problem.reference))
    for i, params in enumerate(cands):
        each = [alone(params, j, rows[j], refs[j]) for j in range(2)]
        assert float(got.loss[i]) == pytest.approx((float(each[0].loss) + float(each[1].loss)) / 2, rel=1e-8)
        assert float(got.metrics.force_peak[i]) == pytest.approx(max(float(e.metrics.force_peak) for e in each), rel=1e-8)
        assert float(each[0].metrics.force_peak) != float(each[1].metrics.force_peak)  # two different scenarios
