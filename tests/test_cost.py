"""cost.py: metrics against numpy on a synthetic trace; the stability metric scores a statically
leaning, balanced robot zero; the settling time and the loss's terms against hand-computed values;
the loss is smooth and finite."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import cost, sim
from twmm_jax.sim import Trace

DT = 0.01


def _trace(n=200, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=(n, *shape)))  # noqa: E731
    t = jnp.arange(1, n + 1) * DT
    des = jnp.stack([jnp.minimum(t, 1.0), 0.0 * t], 1)  # the desired point stops at t = 1 s
    return Trace(t=t, q0=0.3 * f(), q0_dot=f(), q0_cmd=f(), phi=jnp.cumsum(f()) * 0.01, phi_dot=0.1 * f(),
                 k=jnp.tanh(f()), manipulability=0.05 + 0.01 * jnp.abs(f()), v_obj=jnp.abs(f()), f_hum=f(3),
                 f_hat=f(3), yaw_torque=f(), obj_pos=f(3), obj_vel=f(3), obj_des=des, base_pos=f(3),
                 qpos=f(17), ctrl=f(6), x_err=f(3), fallen=jnp.zeros(n, bool).at[-5:].set(True),
                 diverged=jnp.zeros(n, bool))


def test_metrics_match_numpy():
    tr = _trace()
    m = cost.metrics(tr, DT)
    a = jax.tree.map(np.asarray, tr)
    fh = np.linalg.norm(a.f_hum[:, :2], axis=1)
    assert float(m.force_rms) == pytest.approx(np.sqrt(np.mean(fh**2)))
    assert float(m.force_peak) == pytest.approx(fh.max())
    assert float(m.human_work) == pytest.approx(np.sum(np.abs(np.sum(a.f_hum * a.obj_vel, 1))) * DT)
    up = ~a.fallen  # the balance metrics: the rows before the fall (the last 5 rows have fallen)
    dev = (a.q0 - a.q0_cmd)[up]
    assert up.sum() == len(up) - 5
    assert float(m.balance_rms) == pytest.approx(np.sqrt(np.mean(dev**2)))
    assert float(m.balance_max) == pytest.approx(np.abs(dev).max())
    assert float(m.pitch_rate_rms) == pytest.approx(np.sqrt(np.mean(a.q0_dot[up] ** 2)))
    assert float(m.lean_max) == pytest.approx(np.abs(a.q0).max())
    assert float(m.lean_rms) == pytest.approx(np.sqrt(np.mean(a.q0**2)))
    assert float(m.fall_margin) == pytest.approx(sim.FALL_PITCH - np.abs(a.q0).max())
    assert float(m.fell) == 1.0
    assert float(m.v_end) == pytest.approx(a.manipulability[-1])
    assert float(m.v_moving) == pytest.approx(a.manipulability[a.k > 0].max())
    assert float(m.v_ratio) == pytest.approx(a.manipulability[-1] / a.manipulability[a.k > 0].max())
    assert float(m.phi_change) == pytest.approx(a.phi[-1] - a.phi[0])
    err = np.linalg.norm(a.obj_pos[:, :2] - a.obj_des, axis=1)
    assert float(m.tracking_rms) == pytest.approx(np.sqrt(np.mean(err**2)))


def test_a_statically_leaning_balanced_robot_scores_zero_deviation():
    """Leaning 0.48 rad back with the object held, standing still in balance (the pitch the
    controller asks for): no balance deviation and no pitch rate, however large the lean."""
    n = 100
    tr = _trace(n)._replace(q0=jnp.full(n, -0.48), q0_cmd=jnp.full(n, -0.48), q0_dot=jnp.zeros(n),
                            fallen=jnp.zeros(n, bool))
    m = cost.metrics(tr, DT)
    assert float(m.balance_rms) == 0.0 and float(m.balance_max) == 0.0 and float(m.pitch_rate_rms) == 0.0
    assert float(m.lean_max) == pytest.approx(0.48)  # the lean is still reported
    assert float(cost.loss_terms(tr)["stability"]) == 0.0


def test_a_fallen_rollouts_frozen_rows_leave_the_balance_terms_alone():
    """After a fall the rollout repeats its frozen state (and the controller's q0_cmd, hundreds of
    rad in one search's candidate): the balance metrics and the loss's stability term are those of
    the rows before the fall, and the fall is the fall term's."""
    n = 100
    fallen = jnp.arange(n) >= 60
    q0_cmd = jnp.where(fallen, 511.0, -0.5).at[:30].set(-0.6)  # 0.1 rad off balance for 30 of 60 upright rows
    tr = _trace(n)._replace(q0=jnp.full(n, -0.5), q0_cmd=q0_cmd, q0_dot=jnp.where(fallen, 7.0, 0.2),
                            fallen=fallen)
    m = cost.metrics(tr, DT)
    assert float(m.balance_rms) == pytest.approx(np.sqrt(0.01 * 30 / 60))
    assert float(m.balance_max) == pytest.approx(0.1)
    assert float(m.pitch_rate_rms) == pytest.approx(0.2)
    assert float(m.fell) == 1.0
    w = cost.LossWeights()
    terms = cost.loss_terms(tr, w)
    assert float(terms["stability"]) == pytest.approx(np.sqrt(0.005) / w.balance_scale + 0.2 / w.rate_scale)
    assert float(terms["fall"]) >= 1.0  # the flag
    everything_fallen = cost.metrics(tr._replace(fallen=jnp.ones(n, bool)), DT)  # a fall in the first row
    assert float(everything_fallen.balance_rms) == 0.0 and float(everything_fallen.fell) == 1.0


def test_stop_and_settling_times():
    n = 300
    tr = _trace(n)
    t = np.asarray(tr.t)
    rate = np.where(t < 1.5, 0.0, np.where(t < 2.2, 0.3, 0.001))  # turns from 1.5 s to 2.2 s after a stop at 1 s
    m = cost.metrics(tr._replace(phi_dot=jnp.asarray(rate)), DT)
    assert float(cost.stop_time(tr)) == pytest.approx(1.0)  # the first row at the final point
    assert float(m.settle_time) == pytest.approx(2.2 - 1.0, abs=1e-9)
    still_turning = tr._replace(phi_dot=jnp.full(n, 0.1))
    assert float(cost.metrics(still_turning, DT).settle_time) == float("inf")


def test_loss_terms_against_hand_computed_values():
    """Each term on a trace built so that it is computed by hand."""
    n = 100
    w = cost.LossWeights()
    fx = jnp.where(jnp.arange(n) < 50, 3.0, 4.0)  # RMS sqrt((9 + 16) / 2)
    v = jnp.full(n, 0.002).at[-1].set(0.001)
    tr = _trace(n)._replace(f_hum=jnp.stack([fx, 0 * fx, 0 * fx], 1), q0=jnp.full(n, -0.5),
                            q0_cmd=jnp.full(n, -0.5).at[:25].set(-0.6), q0_dot=jnp.full(n, 0.25),
                            manipulability=v, fallen=jnp.zeros(n, bool))
    terms = cost.loss_terms(tr, w)
    assert float(terms["burden"]) == pytest.approx(np.sqrt(12.5) / w.force_scale)
    peak = w.peak_softness * np.log(50 * np.exp(3 / w.peak_softness) + 50 * np.exp(4 / w.peak_softness))
    assert float(terms["peak"]) == pytest.approx(peak / w.peak_scale)
    assert float(terms["stability"]) == pytest.approx(np.sqrt(0.25 * 0.01) / w.balance_scale + 0.25 / w.rate_scale)
    moving = np.asarray(tr.k) > 0  # V while moving: the power mean over those rows
    vm = np.asarray(v)[moving]
    v_ref = np.mean(vm**w.v_power) ** (1 / w.v_power)
    hinge = np.log1p(np.exp((0.001 / v_ref - w.configuration_target) / w.configuration_softness))
    assert float(terms["configuration"]) == pytest.approx(hinge)
    excess = np.log1p(np.exp((0.5 - w.fall_margin) / w.fall_softness))
    assert float(terms["fall"]) == pytest.approx(excess)
    assert float(terms["guard"]) == 0.0  # no reference: no guard
    total = sum(getattr(w, k) * float(x) for k, x in terms.items())
    assert float(cost.loss(tr, w)) == pytest.approx(total)


def test_balance_guard_against_hand_computed_values():
    """The guard on a trace 0.1 rad off balance for 25 of 100 rows (RMS 0.05 rad) against three
    references: 0.05 (at the reference: s ln 2), 0.04 (25 % over: about 0.25) and 0.1 (half of it:
    about 0); it enters the loss at its weight, and is 0 without a reference."""
    n = 100
    w = cost.LossWeights(guard=30.0, guard_softness=0.05)
    tr = _trace(n)._replace(q0=jnp.full(n, -0.5), q0_cmd=jnp.full(n, -0.5).at[:25].set(-0.6),
                            fallen=jnp.zeros(n, bool))
    balance = np.sqrt(0.25 * 0.01)  # 0.05 rad
    s = w.guard_softness
    for ref in (0.05, 0.04, 0.1):
        want = s * np.log1p(np.exp((balance / ref - 1.0) / s))
        terms = cost.loss_terms(tr, w, jnp.asarray(ref))
        assert float(terms["guard"]) == pytest.approx(want, rel=1e-12)
        assert float(cost.loss(tr, w, jnp.asarray(ref))) == pytest.approx(float(cost.loss(tr, w)) + w.guard * want)
    assert float(cost.loss_terms(tr, w, jnp.asarray(0.05))["guard"]) == pytest.approx(s * np.log(2.0))
    assert float(cost.loss_terms(tr, w, jnp.asarray(0.04))["guard"]) == pytest.approx(0.25, abs=2e-3)
    assert float(cost.loss_terms(tr, w, jnp.asarray(0.1))["guard"]) < 1e-4
    # the rows after a fall are left out of the guard's balance as out of the stability term's
    fallen = tr._replace(q0_cmd=tr.q0_cmd.at[-10:].set(300.0), fallen=jnp.arange(n) >= n - 10)
    dev = np.sqrt(0.25 * 0.01 * n / (n - 10))
    want = s * np.log1p(np.exp((dev / 0.05 - 1.0) / s))
    assert float(cost.loss_terms(fallen, w, jnp.asarray(0.05))["guard"]) == pytest.approx(want, rel=1e-12)


def test_configuration_hinge_starts_at_the_references_ratio_where_it_is_larger():
    """The configuration term against a cost.Reference: its hinge at the base's ratio where that is
    past configuration_target (a hold too short for the base to reconfigure in), at the target
    where the base reconfigured; the ratio is Metrics.v_ratio_loss, V at the end over the power
    mean of V while moving (hand-computed)."""
    n = 100
    w = cost.LossWeights()
    v = jnp.full(n, 0.002).at[-1].set(0.0014)
    tr = _trace(n)._replace(manipulability=v, fallen=jnp.zeros(n, bool))
    vm = np.asarray(v)[np.asarray(tr.k) > 0]
    ratio = 0.0014 / np.mean(vm**w.v_power) ** (1 / w.v_power)
    assert float(cost.metrics(tr, DT).v_ratio_loss) == pytest.approx(ratio, rel=1e-12)
    s = w.configuration_softness
    for base, target in ((0.8, 0.8), (0.2, w.configuration_target)):
        ref = cost.Reference(balance=jnp.asarray(0.05), v_ratio=jnp.asarray(base))
        want = np.log1p(np.exp((ratio - target) / s))
        assert float(cost.loss_terms(tr, w, ref)["configuration"]) == pytest.approx(want, rel=1e-12)
    plain = np.log1p(np.exp((ratio - w.configuration_target) / s))  # a balance alone, or none: the target
    assert float(cost.loss_terms(tr, w, jnp.asarray(0.05))["configuration"]) == pytest.approx(plain, rel=1e-12)
    assert float(cost.loss_terms(tr, w)["configuration"]) == pytest.approx(plain, rel=1e-12)


def test_a_hold_shorter_than_configuration_hold_prices_no_reconfiguration():
    """reference_of with holds: where a scenario holds still for less than configuration_hold its
    hinge's target is inf, so its configuration term and that term's gradient are 0; a longer hold
    keeps the base's ratio; without the weight the holds change nothing; with it, none is an error."""
    n = 100
    tr = _trace(n)._replace(fallen=jnp.zeros(n, bool))
    both = jax.tree.map(lambda a: jnp.stack([a, a]), cost.metrics(tr, DT))  # two scenarios, one metrics each
    w = cost.LossWeights(configuration_hold=15.0)
    ref = cost.reference_of(both, w, holds=np.array([6.0, 20.0]))
    assert np.isinf(ref.v_ratio[0]) and float(ref.v_ratio[1]) == float(both.v_ratio_loss[1])
    short = jax.tree.map(lambda a: a[0], ref)
    assert float(cost.loss_terms(tr, w, short)["configuration"]) == 0.0
    g = jax.grad(lambda v: cost.loss_terms(tr._replace(manipulability=v), w, short)["configuration"])(tr.manipulability)
    assert np.all(np.asarray(g) == 0.0)
    long = jax.tree.map(lambda a: a[1], ref)
    assert float(cost.loss_terms(tr, w, long)["configuration"]) > 0.0
    off = cost.reference_of(both, cost.LossWeights(), holds=np.array([6.0, 20.0]))
    assert np.array_equal(np.asarray(off.v_ratio), np.asarray(both.v_ratio_loss))
    with pytest.raises(ValueError, match="configuration_hold needs each scenario's hold"):
        cost.reference_of(both, w)


def test_relative_burden_is_the_rms_force_over_the_references():
    """The relative burden: RMS |F_hum| (horizontal, hand-computed) over the reference's force,
    floored at relative_floor; 0 without a reference force; weighted into the loss."""
    tr = _trace(seed=5)
    f = np.asarray(tr.f_hum)[:, :2]
    rms = np.sqrt(np.mean(np.sum(f * f, axis=1)))
    w = cost.LossWeights(relative_burden=2.0, relative_floor=0.5)
    for force, over in ((4.0, 4.0), (0.1, 0.5)):
        ref = cost.Reference(balance=jnp.asarray(0.05), v_ratio=jnp.asarray(0.2), force=jnp.asarray(force))
        terms = cost.loss_terms(tr, w, ref)
        assert float(terms["relative_burden"]) == pytest.approx(rms / over, rel=1e-12)
        plain = cost.loss_terms(tr, w._replace(relative_burden=0.0), ref)
        assert float(cost.combine(terms, w) - cost.combine(plain, w._replace(relative_burden=0.0))) == pytest.approx(
            2.0 * rms / over, rel=1e-12)
    assert float(cost.loss_terms(tr, w, cost.Reference(jnp.asarray(0.05), jnp.asarray(0.2)))["relative_burden"]) == 0.0
    assert float(cost.loss_terms(tr, w)["relative_burden"]) == 0.0


def test_relative_burden_gradient_matches_finite_differences():
    tr = _trace(seed=6)
    w = cost.LossWeights(relative_burden=2.0)
    ref = cost.Reference(balance=jnp.asarray(0.05), v_ratio=jnp.asarray(0.2), force=jnp.asarray(3.0))
    f = lambda fh: cost.loss(tr._replace(f_hum=fh), w, ref)  # noqa: E731
    g = jax.grad(f)(tr.f_hum)
    direction = jnp.asarray(np.random.default_rng(7).normal(size=tr.f_hum.shape))
    h = 1e-6
    fd = (f(tr.f_hum + h * direction) - f(tr.f_hum - h * direction)) / (2 * h)
    assert float(jnp.sum(g * direction)) == pytest.approx(float(fd), rel=1e-5)
    assert abs(float(fd)) > 0


def test_balance_guard_gradient_matches_finite_differences():
    tr = _trace(seed=3)
    w = cost.LossWeights(guard=30.0)
    ref = jnp.asarray(float(cost.metrics(tr, DT).balance_rms) * 0.97)  # just past the reference
    f = lambda q0: cost.loss_terms(tr._replace(q0=q0), w, ref)["guard"]  # noqa: E731
    g = jax.grad(f)(tr.q0)
    direction = jnp.asarray(np.random.default_rng(4).normal(size=tr.q0.shape))
    h = 1e-6
    fd = (f(tr.q0 + h * direction) - f(tr.q0 - h * direction)) / (2 * h)
    assert float(g @ direction) == pytest.approx(float(fd), rel=1e-5)
    assert abs(float(fd)) > 0


def test_loss_gradient_is_finite_and_matches_finite_differences():
    tr = _trace(seed=1)
    g = jax.grad(lambda q0: cost.loss(tr._replace(q0=q0)))(tr.q0)
    assert np.all(np.isfinite(np.asarray(g)))
    direction = jnp.asarray(np.random.default_rng(2).normal(size=tr.q0.shape))
    h = 1e-6
    fd = (cost.loss(tr._replace(q0=tr.q0 + h * direction)) - cost.loss(tr._replace(q0=tr.q0 - h * direction))) / (2 * h)
    assert float(g @ direction) == pytest.approx(float(fd), rel=1e-5)
    # at zero force and zero deviation (sqrt at 0) the gradient is still finite
    zero = tr._replace(f_hum=jnp.zeros_like(tr.f_hum), q0=tr.q0_cmd)
    g0 = jax.grad(lambda f: cost.loss(zero._replace(f_hum=f)))(zero.f_hum)
    assert np.all(np.isfinite(np.asarray(g0)))
    g1 = jax.grad(lambda q: cost.loss(zero._replace(q0=q)))(zero.q0)
    assert np.all(np.isfinite(np.asarray(g1)))
