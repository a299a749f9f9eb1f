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


def test_host_loop_equals_the_rollout_in_xla(robot, c_rollout, scenario):
    """Three items stepped in two parts (the second padded): each item's trace equals its rollout
    inside XLA's loop, the fallen one (frozen after its fall) too."""
    params, scenarios = _items(scenario)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *xs)  # noqa: E731
    trace = c_loop.make_batch_rollout(robot, SHORT_STEPS, groups=2)(
        stack([P.as_arrays(p) for p in params]), stack(scenarios))
    assert trace.t.shape == (3, SHORT_STEPS // 10)
    falls = []
    for i, (p, sc) in enumerate(zip(params, scenarios)):
        ref = c_rollout(P.as_arrays(p), sc)
        for name, a, b in zip(trace._fields, trace, ref):
            assert np.asarray(a[i]).dtype == np.asarray(b).dtype, name
            np.testing.assert_allclose(np.asarray(a[i], float), np.asarray(b, float), atol=TOL, rtol=0, err_msg=name)
        falls.append(bool(np.asarray(ref.fallen)[-1]))
    assert falls == [False, False, True]  # the check covers a fall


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

    assert tuner_problem.reference is not None and tuner_problem.reference.shape == (tuner_problem.scenarios.size,)
    assert cost.LossWeights(**tuner_config()["weights"]).guard > 0
    for j in range(tuner_problem.scenarios.size):
        sc = jax.tree.map(lambda a, j=j: a[j], tuner_problem.scenarios.scenarios)
        trace = c_rollout(tuner_problem.base, sc)
        want = float(cost.metrics(trace, robot.dt * sim.DECIMATION).balance_rms)
        assert tuner_problem.reference[j] == pytest.approx(want, rel=1e-9)
        assert want > 0

