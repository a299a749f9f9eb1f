"""twmm_jax.windows: the whole task's gradient in parallel windows (MJX, float64).

Fast tier (the forward alone: its gradient compiles for minutes on this CPU): each window starts
from the state the C engine's rollout of the whole task reaches there. Second tier: at the tuner's
own problem on the short task in 4 windows, the windows' rows put back in order give the C engine's
loss of the whole task, and a partner that diverges has its windows dropped and counted, the rest's
gradient what it is without it; and against the sequential programs on a tiny task: one window as
long as the task is grad.make_gradient's full gradient, windows of k rows are truncated
backpropagation (sim.make_rollout's truncate_every = k)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SHORT_STEPS, short_scenario, tuner_config, tuner_set
from twmm_jax import cost
from twmm_jax import grad as G
from twmm_jax import scenarios as S
from twmm_jax import sim
from twmm_jax import windows as W
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P

SHORT_WINDOW = SHORT_STEPS // 4  # 4 windows of 10 trace rows


def test_windows_cover_the_task():
    assert W.n_windows_for(90, 30) == 3 and W.n_windows_for(100, 30) == 4 and W.n_windows_for(90, 90) == 1


def test_bad_window_lengths_are_refused(robot):
    with pytest.raises(ValueError, match="window_steps"):
        W.make(robot, 90, 25, ("wheel_kp",))
    with pytest.raises(ValueError, match="n_steps"):
        W.make(robot, 95, 30, ("wheel_kp",))
    with pytest.raises(ValueError, match="unknown tunable parameter .wheel_kq."):
        W.make(robot, 90, 30, ("wheel_kq",))
    with pytest.raises(ValueError, match="fall_onset"):
        W.make(robot, 90, 30, ("wheel_kp",), fall_onset=-1.0)
    with pytest.raises(ValueError, match="outlier"):
        W.make(robot, 90, 30, ("wheel_kp",), outlier=-1.0)


def test_each_window_starts_where_the_whole_tasks_rollout_is(robot, tuner_problem, c_rollout):
    """The forward's start of window k is the state after k windows of the C engine's rollout of the
    whole task (the same closed loop; MJX and C agree to ~1e-12 in float64), kept as the state a
    step reads (engine.state_of); `evaluate` reduces the same rollout's rows to what
    batch.evaluation_of makes of the C engine's trace."""
    from tune import problem as PR
    from twmm_jax import batch as B
    from twmm_jax import engine as E

    win = W.make(robot, SHORT_STEPS, SHORT_WINDOW, tuner_problem.names,
                 transform=lambda z: PR.to_theta(tuner_problem, z))
    z0 = jnp.asarray(tuner_problem.z0)
    starts, ev = jax.jit(win.evaluate)(z0, tuner_problem.base, tuner_problem.scenarios.scenarios)
    assert isinstance(starts.phys, E.CState)
    params = G.with_values(tuner_problem.base, tuner_problem.names, PR.to_theta(tuner_problem, z0))
    rows = SHORT_WINDOW // 10
    for s in range(2):
        trace = c_rollout(params, jax.tree.map(lambda a: a[s], tuner_problem.scenarios.scenarios))
        got = np.asarray(starts.phys.qpos[s])  # (windows, nq)
        assert got.shape[0] == win.n_windows == 4
        np.testing.assert_allclose(got[1:], np.asarray(trace.qpos)[rows - 1:-1:rows], atol=1e-9)
        assert not np.asarray(starts.fallen[s]).any()
        want = B.evaluation_of(trace, robot.dt * sim.DECIMATION)
        np.testing.assert_allclose(float(ev.loss[s]), float(want.loss), rtol=1e-9)
        np.testing.assert_allclose(float(ev.metrics.force_rms[s]), float(want.metrics.force_rms), rtol=1e-9)


@pytest.fixture(scope="module")
def tuner_windows(robot, tuner_problem):
    """The tuner's loss (its weights, controller design and coordinates z) in SHORT_WINDOW windows,
    jitted: run(scenarios, reference) -> windows.Gradient at the tuner's start z0."""
    from tune import problem as PR

    cfg = tuner_config()
    win = W.make(robot, SHORT_STEPS, SHORT_WINDOW, tuner_problem.names, weights=cost.LossWeights(**cfg["weights"]),
                 design=ctl.Design(**cfg["controller"]), transform=lambda z: PR.to_theta(tuner_problem, z))
    forward, gradient = jax.jit(win.forward), jax.jit(win.gradient)
    z0 = jnp.asarray(tuner_problem.z0)

    def run(scenarios, reference):
        reference = jax.tree.map(jnp.asarray, reference)
        return gradient(z0, tuner_problem.base, scenarios, forward(z0, tuner_problem.base, scenarios), reference)

    run.n_windows = win.n_windows
    return run


@pytest.mark.slow
def test_the_windows_rows_give_the_whole_tasks_loss(tuner_windows, tuner_problem):
    """Put back in order, the windows' rows are the whole task's trace: the loss and metrics the C
    engine's rollout of the task gives (the same closed loop; MJX and C agree to ~1e-12 in float64)."""
    got = tuner_windows(tuner_problem.scenarios.scenarios, tuner_problem.reference)
    want = tuner_problem.evaluate_batch(np.asarray(tuner_problem.z0)[None], tuner_problem.scenarios.scenarios,
                                        tuner_problem.reference)
    assert int(got.windows) == 2 * tuner_windows.n_windows and int(got.dropped) == 0 and bool(got.finite)
    np.testing.assert_allclose(float(got.loss), float(want.loss[0]), rtol=1e-9)
    for name in ("force_rms", "force_peak", "balance_rms", "v_ratio"):
        np.testing.assert_allclose(float(getattr(got.evaluation.metrics, name)), float(getattr(want.metrics, name)[0]),
                                   rtol=1e-9, err_msg=name)
    assert np.all(np.isfinite(np.asarray(got.grad))) and np.linalg.norm(np.asarray(got.grad)) > 0


@pytest.mark.slow
def test_a_diverged_partners_windows_are_dropped_and_counted(tuner_windows, tuner_problem):
    """A partner whose impedance is NaN diverges from its first pull: each of its windows is dropped
    and counted, and the set's gradient is the healthy scenario's own (the mean over the scenarios
    with a kept window)."""
    good = short_scenario()
    bad = good._replace(human_k=good.human_k.at[0].set(jnp.nan))
    ref = jax.tree.map(lambda a: jnp.asarray(a)[:1].repeat(2, axis=0), tuner_problem.reference)
    mixed = tuner_windows(S.stack([good, bad], ["good", "bad"]).scenarios, ref)
    alone = tuner_windows(S.stack([good, good], ["good", "good"]).scenarios, ref)
    assert bool(mixed.finite) and int(mixed.windows) == 2 * tuner_windows.n_windows
    assert int(mixed.dropped) == tuner_windows.n_windows and int(alone.dropped) == 0
    assert np.asarray(mixed.window_fell)[1].all() and not np.asarray(mixed.window_fell)[0].any()
    assert np.all(np.isfinite(np.asarray(mixed.window_norms)[0]))
    np.testing.assert_allclose(np.asarray(mixed.grad), np.asarray(alone.grad), rtol=1e-12)
    assert float(mixed.evaluation.metrics.fell) == 1.0


# --- against the sequential programs, on a tiny task --------------------------------------------

N_STEPS = 90  # 9 trace rows; the human pulls from 0.05 s
WINDOW = 30  # 3 windows of 3 rows
NAMES = ("wheel_kp", "imp_d", "v_a")


@pytest.fixture(scope="module")
def tiny_windows(robot):
    """The windowed program at WINDOW and at the whole task, jitted: (forward, gradient, n_windows) each."""
    out = {}
    for steps in (WINDOW, N_STEPS):
        win = W.make(robot, N_STEPS, steps, NAMES)
        out[steps] = (jax.jit(win.forward), jax.jit(win.gradient), win.n_windows)
    return out


def _tiny_gradient(windows, window, base, scenarios):
    forward, gradient, _ = windows[window]
    theta = G.values_of(base, NAMES)
    return gradient(theta, base, scenarios, forward(theta, base, scenarios))


@pytest.mark.slow
@pytest.mark.parametrize("window, truncate_every", [(N_STEPS, None), (WINDOW, WINDOW // 10)])
def test_windowed_gradient_equals_the_sequential_one(robot, tiny_windows, window, truncate_every):
    """W = the task: the full gradient; W = 3 rows: truncate_every = 3, differentiated in sequence."""
    base = P.as_arrays(P.PAPER)
    scenarios = tuner_set().scenarios
    got = _tiny_gradient(tiny_windows, window, base, scenarios)
    loss = G.make_loss(robot, N_STEPS, NAMES, truncate_every=truncate_every)
    want = jax.jit(G.make_gradient(loss, "reverse"))(G.values_of(base, NAMES), base, scenarios)
    assert int(got.windows) == 2 * tiny_windows[window][2] and int(got.dropped) == 0 and bool(got.finite)
    np.testing.assert_allclose(float(got.loss), float(want.loss), rtol=1e-12)
    assert np.all(np.asarray(want.grad) != 0)
    np.testing.assert_allclose(np.asarray(got.grad), np.asarray(want.grad), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_an_exploded_window_is_dropped_and_counted(robot, tiny_windows):
    """reduce() of per_window's windows is gradient()'s Gradient; with an outlier factor between the
    largest window norm's ratio to the median and the next one's, that window alone is dropped,
    counted as exploded, and the gradient is the mean over the scenarios of the other kept
    windows' sums (by hand from per_window's gradients)."""
    base = P.as_arrays(P.PAPER)
    scenarios = tuner_set().scenarios
    win = W.make(robot, N_STEPS, WINDOW, NAMES)
    forward, _, _ = tiny_windows[WINDOW]
    theta = G.values_of(base, NAMES)
    evs, grads, fallen = jax.jit(win.per_window)(theta, base, scenarios, forward(theta, base, scenarios))
    whole = _tiny_gradient(tiny_windows, WINDOW, base, scenarios)
    plain = win.reduce(evs, grads, fallen)
    scale = float(np.max(np.abs(np.asarray(whole.grad))))  # components 1e7 times smaller differ at round-off
    np.testing.assert_allclose(np.asarray(plain.grad), np.asarray(whole.grad), rtol=1e-9, atol=1e-12 * scale)
    assert int(plain.exploded) == 0 and int(plain.dropped) == 0
    g = np.asarray(grads)  # (scenarios, windows, n)
    norms = np.linalg.norm(g, axis=2)
    ratios = np.sort((norms / np.median(norms)).ravel())
    assert ratios[-1] > ratios[-2] > 1  # a largest window to drop
    factor = float(np.sqrt(ratios[-1] * ratios[-2]))
    got = win.reduce(evs, grads, fallen, factor)
    wild = norms == norms.max()
    assert int(got.exploded) == 1 and int(got.dropped) == 1 and np.asarray(got.window_kept).tolist() == (~wild).tolist()
    want = np.mean(np.sum(np.where(wild[..., None], 0.0, g), axis=1), axis=0)
    np.testing.assert_allclose(np.asarray(got.grad), want, rtol=1e-9, atol=1e-12 * scale)


def test_outlying_windows_are_judged_by_the_kept_windows_median():
    """outlying on hand-made norms: the median is the kept windows' (here 2.5), a window past factor
    times it is an outlier, a window not kept never is, and with two kept windows or a factor of 0
    none is."""
    norms = jnp.array([[1.0, 2.0, 3.0], [1e6, 2.5, 1e9]])
    kept = jnp.array([[True, True, True], [True, True, False]])
    assert W.outlying(norms, kept, 100.0).tolist() == [[False, False, False], [True, False, False]]
    assert W.outlying(norms, kept, 1.1).tolist() == [[False, False, True], [True, False, False]]
    assert not W.outlying(norms, kept, 0.0).any()
    two = jnp.array([[True, False, False], [True, False, False]])
    assert not W.outlying(norms, two, 100.0).any()


@pytest.mark.slow
def test_truncation_changes_the_gradient(tiny_windows):
    """The two window lengths give different gradients (the test above compares two different things)."""
    base = P.as_arrays(P.PAPER)
    scenarios = tuner_set().scenarios
    grads = [np.asarray(_tiny_gradient(tiny_windows, w, base, scenarios).grad) for w in (WINDOW, N_STEPS)]
    assert not np.allclose(grads[0], grads[1], rtol=1e-6)


def test_the_windows_before_a_fall_are_dropped_with_it():
    """kept_windows on hand-made flags: 4 windows of 10 rows, a fall at row 25 (window 2) and an
    onset of 10 rows: windows 2 and 3 fell, window 1 ends 5 rows before the fall (dropped), window 0
    15 rows before (kept); no fall: every finite window kept, the last one past the task's end too;
    a fall in the rows past the task's end is not the task's."""
    rows = np.arange(40).reshape(4, 10)
    finite = jnp.array([True, True, True, True])
    kept, fell = W.kept_windows(jnp.asarray(rows >= 25), finite, 40, 10)
    assert kept.tolist() == [True, False, False, False] and fell.tolist() == [False, False, True, True]
    kept, _ = W.kept_windows(jnp.asarray(rows >= 25), finite, 40, 0)
    assert kept.tolist() == [True, True, False, False]
    kept, fell = W.kept_windows(jnp.zeros((4, 10), bool), finite.at[2].set(False), 35, 10)
    assert kept.tolist() == [True, True, False, True] and not fell.any()
    kept, fell = W.kept_windows(jnp.asarray(rows >= 37), finite, 35, 10)
    assert kept.all() and not fell.any()
