"""batch.py: a batch through Batched equals the items one by one; chunking pads without changing
results; failing items are flagged and leave the healthy items' metrics unchanged; bad input."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import batch as B
from twmm_jax import cost
from twmm_jax.control import params as P

METRIC_TOL = 1e-9  # float64: the same arithmetic, batched or not


def _batch(n, seed=0):
    """n parameter sets scattered around the working gains (log-normal, 20%)."""
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        scale = np.exp(0.2 * rng.normal(size=len(P.FIELDS)))
        items.append(P.Params(*[v * s for v, s in zip(P.PAPER, scale)]))
    return items


def test_batch_in_chunks_equals_the_items_one_by_one(c_evaluate, c_rollout, robot, scenario):
    items = _batch(7)
    out = c_evaluate(P.stack(items), scenario, chunk_size=3)  # 3 chunks, the last padded
    assert out.loss.shape == (7,)
    for i in (0, 4, 6):
        trace = c_rollout(P.as_arrays(items[i]), scenario)
        ref = cost.metrics(trace, robot.dt * 10)
        for name, value in ref._asdict().items():
            np.testing.assert_allclose(getattr(out.metrics, name)[i], np.asarray(value), atol=METRIC_TOL, err_msg=name)
        np.testing.assert_allclose(out.loss[i], np.asarray(cost.loss(trace)), atol=METRIC_TOL)


def test_failing_items_are_flagged_and_leave_the_others_unchanged(c_evaluate, scenario):
    healthy = _batch(2, seed=1)
    failing = [P.PAPER._replace(wheel_kv=-60.0), P.PAPER._replace(wheel_kp=-900.0, wheel_kv=-60.0)]  # gains of the wrong sign
    mixed = c_evaluate(P.stack(healthy + failing), scenario, chunk_size=4)
    clean = c_evaluate(P.stack(healthy + healthy), scenario, chunk_size=4)
    np.testing.assert_array_equal(mixed.metrics.fell, [0.0, 0.0, 1.0, 1.0])
    for name, value in mixed.metrics._asdict().items():
        np.testing.assert_array_equal(np.asarray(value)[:2], np.asarray(getattr(clean.metrics, name))[:2], err_msg=name)
    assert np.all(np.isfinite(mixed.loss))  # every item has metrics


def test_aggregate_takes_the_worst_of_the_extremes():
    m = cost.Metrics(*[jnp.array([1.0, 3.0]) for _ in cost.Metrics._fields])
    ev = B.Evaluation(metrics=m, loss=jnp.array([1.0, 2.0]), terms={"burden": jnp.array([0.5, 1.5])})
    agg = B.aggregate(ev)
    for name in cost.Metrics._fields:
        expected = 3.0 if name in B.WORST else 1.0 if name in B.BEST else 2.0
        assert float(getattr(agg.metrics, name)) == expected, name
    assert float(agg.loss) == 1.5 and float(agg.terms["burden"]) == 1.0


def test_combine_of_parts_is_the_aggregate_of_the_whole_set():
    """A set evaluated in parts (batches of different horizons): combining the parts' aggregates
    equals aggregating the whole set, extremes and size-weighted means alike."""
    rng = np.random.default_rng(2)
    m = cost.Metrics(*[jnp.asarray(rng.normal(size=5)) for _ in cost.Metrics._fields])
    whole = B.Evaluation(metrics=m, loss=jnp.asarray(rng.normal(size=5)), terms={"burden": jnp.asarray(rng.normal(size=5))})
    cut = lambda ev, s: jax.tree.map(lambda a: a[s], ev)  # noqa: E731
    parts = [B.aggregate(cut(whole, slice(0, 2))), B.aggregate(cut(whole, slice(2, 5)))]
    got, want = B.combine(parts, [2, 3]), B.aggregate(whole)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)


def test_mismatched_batch_is_an_error(c_evaluate, scenario):
    batch = P.stack(_batch(3))._replace(alpha=jnp.ones(2))
    with pytest.raises(ValueError, match="alpha"):
        c_evaluate(batch, scenario)
    with pytest.raises(ValueError, match="chunk_size must be a positive"):
        c_evaluate(P.stack(_batch(2)), scenario, chunk_size=0)


def test_evaluation_over_rows_judges_each_scenario_over_its_own_length():
    from test_cost import _trace

    traces = [[_trace(n=120, seed=3 * c + j) for j in range(3)] for c in range(2)]  # 2 candidates x 3 scenarios
    batched = jax.tree.map(lambda *a: jnp.stack(a), *[jax.tree.map(lambda *b: jnp.stack(b), *row) for row in traces])
    rows = [120, 50, 80]
    ev = B.evaluation_over_rows(batched, 0.01, rows)
    for c in range(2):
        for j, n in enumerate(rows):
            alone = B.evaluation_of(jax.tree.map(lambda a: a[:n], traces[c][j]), 0.01)
            assert ev.loss[c, j] == pytest.approx(float(alone.loss), rel=1e-12)
            assert ev.metrics.force_rms[c, j] == pytest.approx(float(alone.metrics.force_rms), rel=1e-12)
            assert ev.metrics.fell[c, j] == float(alone.metrics.fell)
    assert ev.metrics.fell[0, 1] == 0.0 and ev.metrics.fell[0, 0] == 1.0  # the fall lies in the last rows only
    with pytest.raises(ValueError, match="do not fit"):
        B.evaluation_over_rows(batched, 0.01, [121, 50, 80])


def test_guarded_is_the_evaluation_with_that_reference():
    """batch.guarded (the guard added from the metrics, for a reference known after the rollouts:
    tune.evaluate's) equals evaluation_of given the same reference: the same term and loss."""
    from test_cost import _trace

    w = cost.LossWeights(guard=30.0, relative_burden=2.0)
    traces = [_trace(n=120, seed=s) for s in range(3)]
    batched = jax.tree.map(lambda *a: jnp.stack(a), *traces)
    ref = cost.Reference(balance=jnp.asarray([0.5, 1.0, 2.0]), v_ratio=jnp.asarray([0.9, 0.2, 0.7]),
                         force=jnp.asarray([0.1, 3.0, 12.0]))
    plain = jax.vmap(lambda t: B.evaluation_of(t, 0.01, w))(batched)
    after = B.guarded(plain, ref, w)
    for j, tr in enumerate(traces):
        direct = B.evaluation_of(tr, 0.01, w, jax.tree.map(lambda a, j=j: a[j], ref))
        assert float(after.loss[j]) == pytest.approx(float(direct.loss), rel=1e-12)
        for term in ("guard", "configuration", "relative_burden"):
            assert float(after.terms[term][j]) == pytest.approx(float(direct.terms[term]), rel=1e-12)
        assert float(direct.terms["guard"]) > 0 and float(direct.terms["relative_burden"]) > 0
