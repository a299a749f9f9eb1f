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


def test_the_compass_moves_each_coordinate_both_ways():
    z = np.array([0.5, -1.0, 2.0])
    moves = M.compass(z, 0.25)
    assert moves.shape == (6, 3)
    np.testing.assert_array_equal(moves - z, np.repeat(np.eye(3), 2, axis=0) * np.tile([-0.25, 0.25], 3)[:, None])


def _quadratic_cmaes(t_over, centre, fell_beyond=np.inf):
    """A CMAES on a stub problem (3 parameters, 1 scenario) whose loss is |z - centre|^2, a candidate
    with a coordinate past fell_beyond falling (the forward of a real problem: its loss and aux)."""
    from types import SimpleNamespace

    from tune import config as C

    t = {**C.TUNE_DEFAULTS, "method": "cmaes", "popsize": 4, "budget": 4 * 3 + 2 * 2 * 3, "polish": 2,
         "covariance": "diagonal", **t_over}
    problem = SimpleNamespace(z0=np.zeros(3), scenarios=SimpleNamespace(size=1, scenarios=None), reference=None)
    cm = M.CMAES(problem, t)

    def fwd(z, scenarios, reference):
        z = np.asarray(z)
        return np.sum((z - centre) ** 2, axis=1), {"fell": (np.abs(z) > fell_beyond).any(axis=1).astype(float)}

    cm.fwd = fwd
    return cm


def test_after_the_budgets_generations_the_compass_steps_from_cmaes_best():
    """The budget buys 3 generations of 4 and 2 compass steps of 6: each step evaluates the 6
    moves of the incumbent, moves to the best where it is lower (a closed-form quadratic), else
    halves the step; the state pickles between steps."""
    centre = np.array([0.5, 0.0, 0.0])
    cm = _quadratic_cmaes({"polish_step": 0.5}, centre)
    assert cm.generations == 3 and M.iterations_for("cmaes", cm.t, 3, 1) == 5
    state = cm.init(np.random.default_rng(0))
    for _ in range(3):
        state, z, *_ = cm.advance(state)
        assert z.shape == (4, 3) and "polish" not in state
    start, start_loss = np.asarray(state["es"].result.xbest), state["es"].result.fbest
    state = pickle.loads(pickle.dumps(state))
    state, z, loss, aux, gnorm, finite = cm.advance(state)
    np.testing.assert_allclose(z, M.compass(start, 0.5))
    np.testing.assert_allclose(loss, np.sum((z - centre) ** 2, axis=1))
    best = int(np.argmin(loss))
    moved = loss[best] < start_loss
    np.testing.assert_array_equal(state["polish"]["z"], z[best] if moved else start)
    assert state["polish"]["step"] == (0.5 if moved else 0.25)
    assert state["polish"]["loss"] == pytest.approx(min(loss[best], start_loss))


def test_a_compass_step_that_finds_nothing_lower_halves_the_step_and_never_takes_a_fall():
    """From the optimum no move is lower: the incumbent stays and the step halves. A move that
    falls is never taken, however low its loss (the stub falls past |z| 0.3: every move of 0.5)."""
    cm = _quadratic_cmaes({"polish_step": 0.5}, np.zeros(3))
    state = cm.init(np.random.default_rng(1))
    state["es"].countiter = cm.generations  # as if CMA-ES's generations were spent
    state["polish"] = {"z": np.zeros(3), "loss": 0.0, "step": 0.5}
    state, *_ = cm.advance(state)
    assert state["polish"] == {"z": pytest.approx(np.zeros(3)), "loss": 0.0, "step": 0.25}
    cm = _quadratic_cmaes({"polish_step": 0.5}, np.array([0.5, 0.0, 0.0]), fell_beyond=0.3)
    state["polish"] = {"z": np.zeros(3), "loss": 0.25, "step": 0.5}
    state, z, loss, aux, *_ = cm.advance(state)
    assert loss.min() == 0.0 and aux["fell"][np.argmin(loss)] == 1.0  # the lowest move fell
    assert state["polish"]["step"] == 0.25 and state["polish"]["loss"] == 0.25
