"""batch.py: vmapped batches equal unbatched rollouts; chunking pads without changing results;
failing items are flagged and leave the healthy items' metrics and gradients unchanged."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import batch as B
from twmm_jax import grad as G
from twmm_jax.control import params as P

from conftest import GRAD_BATCH, GRAD_NAMES, GRAD_STEPS


N_STEPS = GRAD_STEPS
METRIC_TOL = 1e-9  # float64: the same arithmetic, batched or not


@pytest.fixture(scope="session")
def scenario(grad_scenario):
    return grad_scenario


@pytest.fixture(scope="session")
def evaluate(robot):
    return B.make_evaluate(robot, N_STEPS, 10)


def _batch(n, seed=0):
    """n parameter sets scattered around the paper's gains (log-normal, 20%)."""
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        scale = np.exp(0.2 * rng.normal(size=len(P.FIELDS)))
        items.append(P.Params(*[v * s for v, s in zip(P.PAPER, scale)]))
    return items


def test_batch_of_8_equals_unbatched(evaluate, scenario):
    items = _batch(8)
    out = B.evaluate_batch(evaluate, P.stack(items), scenario, chunk_size=3)  # 3 chunks, the last padded
    single = jax.jit(evaluate)
    for i in (0, 4, 7):
        ref = single(P.as_arrays(items[i]), scenario)
        for name, value in ref.metrics._asdict().items():
            np.testing.assert_allclose(getattr(out.metrics, name)[i], np.asarray(value), atol=METRIC_TOL, err_msg=name)
        np.testing.assert_allclose(out.loss[i], np.asarray(ref.loss), atol=METRIC_TOL)


def test_failing_items_are_flagged_and_leave_the_others_unchanged(robot, scenario, batched_gradient):
    healthy = _batch(2, seed=1)
    failing = [P.TABLE_IV, P.PAPER._replace(config_kp=3e5)]  # K_p^phi too large: thrown over at k's switch
    assert len(healthy + failing) == GRAD_BATCH
    names = GRAD_NAMES
    _, grad_fn = batched_gradient
    evaluate = jax.jit(jax.vmap(B.make_evaluate(robot, N_STEPS, 10), in_axes=(0, None)))

    def run(items):
        stacked = P.stack(items)
        return evaluate(stacked, scenario), grad_fn(jnp.stack([G.values_of(P.as_arrays(p), names) for p in items]), stacked, scenario)

    mixed_eval, mixed_grad = run(healthy + failing)
    clean_eval, clean_grad = run(healthy + healthy)  # the same shapes: one compilation
    np.testing.assert_array_equal(np.asarray(mixed_eval.metrics.fell), [0.0, 0.0, 1.0, 1.0])
    for name, value in mixed_eval.metrics._asdict().items():
        np.testing.assert_array_equal(np.asarray(value)[:2], np.asarray(getattr(clean_eval.metrics, name))[:2], err_msg=name)
    np.testing.assert_array_equal(np.asarray(mixed_grad.grad)[:2], np.asarray(clean_grad.grad)[:2])
    assert np.all(np.isfinite(np.asarray(mixed_eval.loss)))  # every item has metrics


def test_mismatched_batch_is_an_error(evaluate, scenario):
    batch = P.stack(_batch(3))._replace(alpha=jnp.ones(2))
    with pytest.raises(ValueError, match="alpha"):
        B.evaluate_batch(evaluate, batch, scenario)
