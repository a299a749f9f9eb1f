"""grad.py: gradients of the loss through the whole closed-loop rollout, against central finite
differences (float64) at three parameter points, forward against reverse mode, bad input."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import grad as G
from twmm_jax.control import params as P

from conftest import GRAD_BATCH, GRAD_NAMES


REL_TOL = 0.05  # the acceptance: 5% relative ...
FLOOR = 1e-4  # ... unless |theta dL/dtheta| is below FLOOR x the largest (a near-zero sensitivity)
FD_REL_STEP = 1e-5
MODES_REL_TOL = 1e-6
NAMES = tuple(n for n in P.FIELDS if n != "q0_weight")
assert NAMES == GRAD_NAMES
POINTS = {
    "paper": P.PAPER,
    "softer": P.PAPER._replace(wheel_kp=600.0, wheel_kv=45.0, imp_k=150.0, alpha=120.0, v_a=0.1, g_dob=40.0),
    "stiffer": P.PAPER._replace(posture_kp=1200.0, imp_m=1.5, imp_d=30.0, follow_m=8.0, config_kp=5e3, g_rob=80.0),
}


@pytest.fixture(scope="session")
def scenario(grad_scenario):
    return grad_scenario


@pytest.fixture(scope="session")
def gradients_at_points(batched_gradient, scenario):
    """The default (reverse) gradient at every point, in one batched call (a filler pads the batch)."""
    _, gradient = batched_gradient
    items = list(POINTS.values())
    items += [P.PAPER] * (GRAD_BATCH - len(items))
    bases = P.stack(items)
    thetas = jnp.stack([G.values_of(P.as_arrays(p), NAMES) for p in items])
    g = gradient(thetas, bases, scenario)
    return {name: (np.asarray(g.grad[i]), bool(g.finite[i])) for i, name in enumerate(POINTS)}


@pytest.fixture(scope="session")
def batched_loss(batched_gradient):
    loss, _ = batched_gradient
    return jax.jit(jax.vmap(loss, in_axes=(0, None, None)))


@pytest.mark.parametrize("point", list(POINTS))
def test_default_mode_matches_central_differences(gradients_at_points, batched_loss, scenario, point):
    base = P.as_arrays(POINTS[point])
    theta = G.values_of(base, NAMES)
    ad, finite = gradients_at_points[point]
    assert finite
    h = FD_REL_STEP * jnp.abs(theta)
    eye = jnp.diag(h)
    values = np.asarray(batched_loss(jnp.concatenate([theta + eye, theta - eye]), base, scenario))
    fd = (values[: len(NAMES)] - values[len(NAMES):]) / (2 * np.asarray(h))
    sens_fd, sens_ad = np.asarray(theta) * fd, np.asarray(theta) * ad  # dL / dlog(theta)
    floor = FLOOR * np.max(np.abs(sens_fd))
    for name, a, f in zip(NAMES, sens_ad, sens_fd):
        assert abs(a - f) <= REL_TOL * abs(f) + floor, f"{point}: d/d{name}: AD {a:.6g} vs FD {f:.6g}"


def test_forward_mode_equals_reverse_mode(robot, scenario):
    names = ("wheel_kp", "v_a", "imp_d", "follow_m")
    loss = G.make_loss(robot, 100, names, decimation=10)
    base = P.as_arrays(P.PAPER)
    theta = G.values_of(base, names)
    fwd = jax.jit(G.make_gradient(loss, "forward"))(theta, base, scenario)
    rev = jax.jit(G.make_gradient(loss, "reverse"))(theta, base, scenario)
    np.testing.assert_allclose(np.asarray(fwd.grad), np.asarray(rev.grad), rtol=MODES_REL_TOL)
    assert float(fwd.loss) == pytest.approx(float(rev.loss))


@pytest.mark.parametrize("names,match", [(("wheel_kp", "nope"), "'nope'"), (("alpha", "alpha"), "twice"), ((), "empty")])
def test_bad_tunable_subset(names, match):
    with pytest.raises(ValueError, match=match) as e:
        G.check_tunable(names)
    assert "\n" not in str(e.value)


def test_unknown_mode():
    with pytest.raises(ValueError, match="'sideways'"):
        G.make_gradient(lambda *a: 0.0, "sideways")


def test_clipping_and_reporting():
    g = jnp.array([3.0, 4.0])
    np.testing.assert_allclose(G.clip_by_global_norm(g, 1.0), [0.6, 0.8])
    np.testing.assert_allclose(G.clip_by_global_norm(g, 10.0), g)
    lines = G.report_non_finite(("a", "b"), np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[0.1, 0.2], [np.nan, 1.0]]))
    assert lines == ["non-finite gradient for parameter set 1: a=3, b=4"]
