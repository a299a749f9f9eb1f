"""tune/methods.py's hybrid at the short task's size: each generation's best candidate takes the
configured optimiser's step along the windowed gradient and is a candidate of the next
generation; on MJX its windows start where the generation's own rollouts were, as from a forward
of its own; with one window as long as the task that gradient is the tuner's own. Slow: the
windowed gradient's MJX compilation takes about 6 minutes on the 2-core CPU."""
import pickle

import numpy as np
import pytest

from tests.conftest import GRAD_BATCH, SHORT_STEPS, tuner_config, tuner_set
from tune import methods as M
from tune import problem as PR


def test_a_float32_gradient_past_float32s_norm_is_clipped_not_zeroed():
    g = np.array([3e19, -4e19, 1e-3], np.float32)  # finite entries; float32's sum of squares overflows
    assert not np.isfinite(np.linalg.norm(g)) and M.norm64(g) == pytest.approx(5e19, rel=1e-6)
    c = M.clipped(g, 2.0)
    assert M.norm64(c) == pytest.approx(2.0, rel=1e-12) and np.isfinite(np.asarray(c, np.float32)).all()
    np.testing.assert_allclose(c[:2], [1.2, -1.6], rtol=1e-6)  # g's direction
    small = np.array([0.3, -0.4])
    np.testing.assert_array_equal(M.clipped(small, 1.0), small)  # within the norm: as it is


def test_the_injected_candidate_is_marked_in_its_generation():
    z = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(M.injected_among(z, z[3] + 1e-13), [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(M.injected_among(z, None), np.zeros(5))  # the first generation
    np.testing.assert_array_equal(M.injected_among(z, z[3] + 1e-3), np.zeros(5))  # none of them
    np.testing.assert_array_equal(M.injected_among(z, z[[4, 1]], [2.0, 0.5]), [0, 0.5, 0, 0, 2.0])  # their multiples


def test_a_line_of_multiples_is_injected_and_asked_as_it_is():
    """tune.step_multiples: the move z -> stepped at each multiple, every one a candidate of pycma's
    next generation, each found and marked with its multiple."""
    import cma

    z, stepped, m = np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.0, 0.5]), np.array([0.5, 1.0, 4.0])
    line = M.along(z, stepped, m)
    np.testing.assert_allclose(line, [[0.05, -0.1, 0.4], stepped, [-0.3, 0.6, 1.1]], rtol=0, atol=1e-15)
    es = cma.CMAEvolutionStrategy([0.0] * 3, 0.3, {"popsize": 7, "seed": 2, "verbose": -9})
    asked = np.asarray(es.ask())
    es.tell(list(asked), list((asked ** 2).sum(axis=1)))
    es.inject(list(line), force=True)
    mark = M.injected_among(np.asarray(es.ask()), line, m)
    assert sorted(mark[mark > 0]) == sorted(m) and np.sum(mark > 0) == 3


@pytest.fixture(scope="module")
def hybrid(tuner_problem):
    """The hybrid on the tuner's problem: 4 candidates a generation, windows of 0.1 s (4 of the
    task's 0.4 s), one plain SGD step at rate 1 without clipping (tuner_config): z - grad."""
    cfg = tuner_config(method="hybrid", popsize=4, window=0.1, refine_steps=1)
    return M.Hybrid(tuner_problem, cfg["tune"], cfg=cfg)


@pytest.mark.slow
def test_the_best_candidate_steps_down_the_windowed_gradient_into_the_next_generation(hybrid, tuner_problem):
    state = hybrid.init(np.random.default_rng(3))
    new, z, loss, aux, gnorm, finite = hybrid.advance(state)
    assert z.shape == (4, tuner_problem.z0.size) and np.all(finite)
    best = int(np.argmin(loss))
    assert np.isfinite(gnorm[best]) and np.isnan(np.delete(gnorm, best)).all()  # one gradient, the best's
    n_windows = SHORT_STEPS // 100
    assert aux["windows"][best] == tuner_problem.scenarios.size * n_windows and aux["dropped"][best] == 0
    step = hybrid.refine(z[best])  # the same program on the same candidate: the same step
    assert step.finite and step.windows == aux["windows"][best]
    np.testing.assert_allclose(step.z, z[best] - step.grad, rtol=0, atol=1e-12)  # SGD at rate 1
    assert float(np.linalg.norm(step.grad)) == pytest.approx(gnorm[best], rel=1e-12)
    nxt = np.asarray(new["es"].ask())
    mark = M.injected_among(nxt, new["injected"])  # the history's `injected` column
    assert mark.sum() == 1 and np.abs(nxt[int(np.argmax(mark))] - step.z).max() < 1e-12  # one of the next candidates
    pickle.loads(pickle.dumps(new))  # the state checkpoints


@pytest.mark.slow
def test_one_window_as_long_as_the_task_is_the_tuners_gradient(tuner_problem, tuner_step):
    cfg = tuner_config(method="hybrid", popsize=4, window=SHORT_STEPS / 1000, refine_steps=1)
    whole = M.windowed_gradient(tuner_problem, cfg)
    z = np.asarray(tuner_problem.z0) + 0.05 * np.random.default_rng(0).normal(size=tuner_problem.z0.size)
    loss, grad, finite, windows, dropped, exploded = whole.at(z)
    assert finite and windows == tuner_problem.scenarios.size and dropped == 0 and exploded == 0
    z_new, _, want_loss, *_ = tuner_step(np.repeat(z[None], GRAD_BATCH, axis=0))
    np.testing.assert_allclose(grad, z - np.asarray(z_new)[0], rtol=1e-7, atol=1e-10)  # SGD at rate 1: the gradient
    assert loss == pytest.approx(float(np.asarray(want_loss)[0]), rel=1e-9)


@pytest.fixture(scope="module")
def mjx_hybrid(robot):
    """hybrid's configuration on the same problem with the generations on MJX (tune.engine mjx)."""
    cfg = tuner_config(method="hybrid", popsize=4, window=0.1, refine_steps=1, engine="mjx")
    return M.Hybrid(PR.build(cfg, robot, scenarios=tuner_set()), cfg["tune"], cfg=cfg)


@pytest.mark.slow
def test_on_mjx_the_best_candidates_windows_start_where_the_generations_rollouts_were(mjx_hybrid, hybrid, tuner_problem):
    assert mjx_hybrid.shares_forward and not hybrid.shares_forward  # the C engine's generation: own forward
    new, z, loss, aux, gnorm, finite = mjx_hybrid.advance(mjx_hybrid.init(np.random.default_rng(3)))
    # the generation's record is the C engine's forward of the same candidates (float64: ~1e-12 apart)
    want_loss, want_aux = hybrid.fwd(z, tuner_problem.scenarios.scenarios, tuner_problem.reference)
    np.testing.assert_allclose(loss, want_loss, rtol=1e-9)
    np.testing.assert_allclose(aux["force_rms"], want_aux["force_rms"], rtol=1e-9)
    best = int(np.argmin(loss))
    own = mjx_hybrid.refine(z[best])  # windows started by a forward of its own
    shared = mjx_hybrid.refine(z[best], mjx_hybrid.windowed.take(mjx_hybrid.starts, best))
    assert own.finite and shared.finite and shared.windows == own.windows == aux["windows"][best]
    np.testing.assert_allclose(shared.grad, own.grad, rtol=1e-9, atol=1e-12)
    assert float(np.linalg.norm(shared.grad)) == pytest.approx(gnorm[best], rel=1e-12)  # the step advance took
    assert np.abs(np.asarray(new["es"].ask()) - shared.z).max(axis=1).min() < 1e-12


def test_the_windows_programs_are_kept_by_what_they_close_over(tuner_problem, robot):
    """windows_identity keys the windowed gradient's programs on disk (twmm_jax.exported): a run of
    another seed, budget or time limit reads the same ones; other weights, controller or bounds
    are other programs, and so is another robot variant's."""
    from twmm_jax import robot as rb

    cfg = tuner_config(method="hybrid", window=0.1)
    same = M.windows_identity(cfg, tuner_problem, robot, SHORT_STEPS, 10)
    for key, value in (("seed", 7), ("budget", 9999), ("time_limit", 60.0), ("popsize", 24)):
        other = tuner_config(method="hybrid", window=0.1, **{key: value})
        assert M.windows_identity(other, tuner_problem, robot, SHORT_STEPS, 10) == same, key
    heavier = tuner_config(method="hybrid", window=0.1)
    heavier["weights"] = {**heavier["weights"], "peak": 3.0}
    assert M.windows_identity(heavier, tuner_problem, robot, SHORT_STEPS, 10) != same
    softer = tuner_config(method="hybrid", window=0.1)
    softer["controller"] = {**softer["controller"], "turn_limit": "inf"}
    assert M.windows_identity(softer, tuner_problem, robot, SHORT_STEPS, 10) != same
    narrower = tuner_problem._replace(high=np.asarray(tuner_problem.high) * 0.5)
    assert M.windows_identity(cfg, narrower, robot, SHORT_STEPS, 10) != same
    assert M.windows_identity(cfg, tuner_problem, robot, SHORT_STEPS, 20) != same
    assert M.windows_identity(cfg, tuner_problem, rb.load(variant="ideal"), SHORT_STEPS, 10) != same
