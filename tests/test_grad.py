"""grad.py, as the tuner runs it: the tuner's own optimiser step (tune.methods.step_fn: twmm_jax.grad
composed with tune.transform's coordinates) against central differences of the set's loss (float64)
at three parameter points, for every tunable parameter; a scenario whose gradient is not finite is
left out of its set's mean; forward mode equals reverse mode; bad input. Every MJX check runs one
of two compiled programs, the tuner's step (reverse mode) and its gradient in forward mode
(conftest). (Over the paper's whole scenario: test_grad_whole_task.py.)"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tune import transform as T
from twmm_jax import grad as G
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

from conftest import FORWARD_NAMES, GRAD_BATCH

REL_TOL = 0.05  # 5% relative ...
FLOOR = 1e-4  # ... unless |dL/dz| is below FLOOR x the largest (a near-zero sensitivity)
FD_STEP = 1e-5  # in z (the tuner's coordinates)
MODES_REL_TOL = 1e-6
POINTS = {  # "paper": the tuner's start (the working gains; follow_yaw, off in them, at its range's middle)
    "paper": P.PAPER,
    "softer": P.PAPER._replace(wheel_kp=600.0, wheel_kv=45.0, imp_k=150.0, alpha=120.0, v_a=0.1, g_dob=40.0,
                               follow_yaw=1.0),
    "stiffer": P.PAPER._replace(posture_kp=1200.0, imp_m=1.5, imp_d=30.0, follow_m=8.0, config_kp=2e4, g_rob=80.0,
                                follow_yaw=10.0),
}


def _z(problem, params):
    theta = T.start_theta(np.array([float(getattr(params, n)) for n in problem.names]), problem.low, problem.high)
    return T.to_z(theta, problem.low, problem.high)


def _points_z(problem):
    """Every point's z, a filler padding the population to the step's GRAD_BATCH."""
    items = list(POINTS.values()) + [P.PAPER] * (GRAD_BATCH - len(POINTS))
    return jnp.asarray(np.stack([_z(problem, p) for p in items]))


def _updates(z, result):
    """The gradient each start's step applied (SGD at rate 1, no clipping), and the step's outputs."""
    new_z, _, loss, aux, gnorm, finite = result
    return np.asarray(z - new_z), np.asarray(loss), aux, np.asarray(finite)


@pytest.fixture(scope="session")
def step_at_points(tuner_problem, tuner_step):
    """The tuner's step from every point at once: {point: (z, gradient, finite, loss)}."""
    z = _points_z(tuner_problem)
    grads, loss, _, finite = _updates(z, tuner_step(z))
    return {name: (np.asarray(z[i]), grads[i], bool(finite[i]), float(loss[i])) for i, name in enumerate(POINTS)}


def _set_loss(problem, zs):
    """The set's mean loss at each z: the problem's own forward (its weights and balance guard; the C
    engine, float64: MJX's to ~1e-15)."""
    ev = problem.evaluate_batch(jnp.asarray(zs), problem.scenarios.scenarios, problem.reference)
    return np.asarray(ev.loss)


@pytest.mark.slow
@pytest.mark.parametrize("point", list(POINTS))
def test_tuner_step_matches_central_differences(tuner_problem, step_at_points, point):
    z, ad, finite, loss = step_at_points[point]
    assert finite
    d = z.size
    eye = FD_STEP * np.eye(d)
    values = _set_loss(tuner_problem, np.concatenate([z[None], z + eye, z - eye]))
    assert values[0] == pytest.approx(loss, rel=1e-9)  # the step's loss is the forward loss
    fd = (values[1:d + 1] - values[d + 1:]) / (2 * FD_STEP)
    floor = FLOOR * np.max(np.abs(fd))
    for name, a, f in zip(tuner_problem.names, ad, fd):
        assert abs(a - f) <= REL_TOL * abs(f) + floor, f"{point}: d/dz[{name}]: tuner {a:.6g} vs FD {f:.6g}"


@pytest.mark.slow
def test_every_tunable_parameter_has_a_gradient(tuner_problem, step_at_points):
    """At the paper's defaults every tunable parameter, the default set's and the rest, moves the
    loss (none is dead in the tuner)."""
    _, ad, _, _ = step_at_points["paper"]
    from tune import config as C
    from twmm_jax.control import params as P

    assert tuner_problem.names == P.TUNABLE and set(C.DEFAULT_PARAMS) <= set(P.TUNABLE)
    assert np.all(np.abs(ad) > 0)


def _toy_loss(theta, base, sc):
    """A loss of the gradient's shape with a known gradient: sc.human_k[0] * |theta|^2 (NaN where
    human_k is NaN), and an Evaluation of constants."""
    from twmm_jax import batch as B
    from twmm_jax import cost

    value = sc.human_k[0] * jnp.sum(theta * theta)
    metrics = cost.Metrics(*[0.0 * value for _ in cost.Metrics._fields])
    return value, B.Evaluation(metrics=metrics, loss=value, terms={"burden": value})


@pytest.mark.parametrize("mode", G.MODES)
def test_a_non_finite_scenario_is_left_out_of_the_mean(scenario, mode):
    """A set whose second scenario is not finite (a NaN in its human): the set's gradient is the
    first scenario's, and the dropped one is counted; a set with none finite gives no update."""
    gradient = jax.jit(G.make_gradient(_toy_loss, mode))
    bad = scenario._replace(human_k=scenario.human_k.at[0].set(jnp.nan))
    other = scenario._replace(human_k=scenario.human_k.at[0].set(3.0))
    theta, base = jnp.array([0.5, -2.0]), P.as_arrays(P.PAPER)
    stacked = lambda *items: S.stack(list(items), [str(i) for i in range(len(items))]).scenarios  # noqa: E731
    both = gradient(theta, base, stacked(other, bad))
    assert bool(both.finite) and int(both.dropped) == 1
    np.testing.assert_allclose(np.asarray(both.grad), 2 * 3.0 * np.asarray(theta), rtol=1e-12)
    mean = gradient(theta, base, stacked(other, scenario))  # finite ones: the mean of both
    np.testing.assert_allclose(np.asarray(mean.grad), (3.0 + float(scenario.human_k[0])) * np.asarray(theta), rtol=1e-12)
    nothing = gradient(theta, base, stacked(bad, bad))
    assert not bool(nothing.finite) and int(nothing.dropped) == 2 and np.all(np.asarray(nothing.grad) == 0)


def test_a_set_in_parts_combines_to_the_whole_sets_gradient(scenario):
    """grad.combine (a set run in batches of different horizons) equals the gradient of the whole
    set at once: the loss the mean over all scenarios, the gradient the mean over the finite ones."""
    gradient = jax.jit(G.make_gradient(_toy_loss, "reverse"))
    items = [scenario._replace(human_k=scenario.human_k.at[0].set(k)) for k in (3.0, jnp.nan, 5.0, 7.0)]
    theta, base = jnp.array([0.5, -2.0]), P.as_arrays(P.PAPER)
    stacked = lambda xs: S.stack(xs, [str(i) for i in range(len(xs))]).scenarios  # noqa: E731
    whole = gradient(theta, base, stacked(items))
    parts = G.combine([gradient(theta, base, stacked(items[:3])), gradient(theta, base, stacked(items[3:]))], [3, 1])
    np.testing.assert_allclose(np.asarray(parts.grad), np.asarray(whole.grad), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(parts.grad), 2 * (3.0 + 5.0 + 7.0) / 3 * np.asarray(theta), rtol=1e-12)
    assert int(parts.dropped) == int(whole.dropped) == 1 and bool(parts.finite)
    assert np.isnan(float(parts.loss)) and np.isnan(float(whole.loss))  # the mean holds the NaN scenario's loss
    np.testing.assert_allclose(float(parts.evaluation.terms["burden"]), float(whole.evaluation.terms["burden"]))


@pytest.mark.slow
def test_a_diverged_rollout_is_dropped_from_the_set(tuner_problem, tuner_step, scenario):
    """The same through MJX, in the tuner's own step: a partner whose impedance is NaN makes its
    rollout diverge, and the set's gradient is the healthy scenario's."""
    z = _points_z(tuner_problem)
    bad = scenario._replace(human_k=scenario.human_k.at[0].set(jnp.nan))
    ref = jax.tree.map(lambda a: np.full(2, a[0]), tuner_problem.reference)  # the short scenario's (tuner_set's first)
    both, _, aux_both, finite_both = _updates(z, tuner_step(z, S.stack([scenario, bad], ["ok", "bad"]).scenarios, ref))
    alone, _, aux_alone, _ = _updates(z, tuner_step(z, S.stack([scenario, scenario], ["ok", "ok2"]).scenarios, ref))
    assert np.all(finite_both)
    assert np.all(np.asarray(aux_both["dropped"]) == 1) and np.all(np.asarray(aux_alone["dropped"]) == 0)
    np.testing.assert_allclose(both, alone, rtol=1e-9, atol=1e-20)


@pytest.mark.slow
def test_forward_mode_equals_reverse_mode(tuner_problem, forward_gradient, step_at_points):
    """The forward-mode gradient over FORWARD_NAMES at the paper's gains equals those entries of the
    tuner's reverse-mode step (z is per-parameter: the same coordinates in both problems)."""
    z, rev, _, loss = step_at_points["paper"]
    index = [tuner_problem.names.index(n) for n in FORWARD_NAMES]
    fwd = forward_gradient(jnp.asarray(z[index]))
    assert bool(fwd.finite) and int(fwd.dropped) == 0
    np.testing.assert_allclose(np.asarray(fwd.grad), rev[index], rtol=MODES_REL_TOL)
    assert float(fwd.loss) == pytest.approx(loss, rel=1e-12)
