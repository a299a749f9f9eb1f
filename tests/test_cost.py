"""cost.py: metrics against numpy on a synthetic trace; the loss is smooth and finite."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import cost
from twmm_jax.sim import Trace

DT = 0.01


def _trace(n=200, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=(n, *shape)))  # noqa: E731
    t = jnp.arange(1, n + 1) * DT
    return Trace(t=t, q0=0.3 * f(), q0_dot=f(), q0_cmd=f(), phi=jnp.cumsum(f()) * 0.01, k=jnp.tanh(f()),
                 manipulability=0.05 + 0.01 * jnp.abs(f()), v_obj=jnp.abs(f()), f_hum=f(3), f_hat=f(3),
                 obj_pos=f(3), obj_vel=f(3), obj_des=f(2), base_pos=f(3), ctrl=f(6), x_err=f(3),
                 fallen=jnp.zeros(n, bool).at[-5:].set(True), diverged=jnp.zeros(n, bool))


def test_metrics_match_numpy():
    tr = _trace()
    m = cost.metrics(tr, DT)
    a = jax.tree.map(np.asarray, tr)
    fh = np.linalg.norm(a.f_hum[:, :2], axis=1)
    assert float(m.force_rms) == pytest.approx(np.sqrt(np.mean(fh**2)))
    assert float(m.force_peak) == pytest.approx(fh.max())
    assert float(m.human_work) == pytest.approx(np.sum(np.abs(np.sum(a.f_hum * a.obj_vel, 1))) * DT)
    assert float(m.pitch_max) == pytest.approx(np.abs(a.q0).max())
    assert float(m.pitch_rms) == pytest.approx(np.sqrt(np.mean(a.q0**2)))
    assert float(m.fell) == 1.0
    assert float(m.v_end) == pytest.approx(a.manipulability[-1])
    assert float(m.v_moving) == pytest.approx(a.manipulability[a.k > 0].max())
    assert float(m.phi_change) == pytest.approx(a.phi[-1] - a.phi[0])
    err = np.linalg.norm(a.obj_pos[:, :2] - a.obj_des, axis=1)
    assert float(m.tracking_rms) == pytest.approx(np.sqrt(np.mean(err**2)))


def test_loss_gradient_is_finite_and_matches_finite_differences():
    tr = _trace(seed=1)
    g = jax.grad(lambda q0: cost.loss(tr._replace(q0=q0)))(tr.q0)
    assert np.all(np.isfinite(np.asarray(g)))
    direction = jnp.asarray(np.random.default_rng(2).normal(size=tr.q0.shape))
    h = 1e-6
    fd = (cost.loss(tr._replace(q0=tr.q0 + h * direction)) - cost.loss(tr._replace(q0=tr.q0 - h * direction))) / (2 * h)
    assert float(g @ direction) == pytest.approx(float(fd), rel=1e-5)
    # at zero force and zero pitch (sqrt at 0) the gradient is still finite
    zero = tr._replace(f_hum=jnp.zeros_like(tr.f_hum), q0=jnp.zeros_like(tr.q0))
    g0 = jax.grad(lambda f: cost.loss(zero._replace(f_hum=f)))(zero.f_hum)
    assert np.all(np.isfinite(np.asarray(g0)))


def test_loss_terms_are_weighted():
    tr = _trace(seed=3)
    terms = cost.loss_terms(tr)
    w = cost.LossWeights(burden=2.0, stability=0.5, configuration=3.0, fall=1.0)
    expect = 2.0 * terms["burden"] + 0.5 * terms["stability"] + 3.0 * terms["configuration"] + 1.0 * terms["fall"]
    assert float(cost.loss(tr, w)) == pytest.approx(float(expect))
