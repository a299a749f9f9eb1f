"""Metrics of a rollout's Trace (the human's burden, the robot's stability, the configuration
reached, tracking) and one scalar loss, smooth where a gradient must pass.

Stability is not the lean. With the arm out and the object held, the body balances at about
-0.48 rad at rest and -0.9 rad while the platform follows the human: no gain removes that lean,
it is where the balance is. What a controls researcher calls stability is measured instead:

- balance deviation, q0 - q0_cmd: how far the pendulum is from the pitch that balances it (for
  the acceleration the following law asks for), eq. (38)'s error; 0 for a robot standing still
  in balance, however far it leans;
- pitch rate, q0': how hard the body is swinging;
- fall margin, FALL_PITCH - max |q0|: how close it came to the fall condition.

The balance deviation and the pitch rate are taken over the rows before a fall only (`_upright`):
once fallen the rollout freezes its state, and its rows repeat the fall's last values (q0_cmd
ran to hundreds of rad in one search's fallen candidate), so they say nothing about how the robot
balanced. A fall is counted and penalised by itself (`fell`, the loss's fall term).

The lean (|q0| from upright) is still reported (lean_rms, lean_max).

The loss may also guard the balance against a reference (`loss_terms(..., reference)`, weighted by
LossWeights.guard): a smooth hinge on the balance deviation's relative excess over the reference's,
the base gains' on the same scenario (tune/problem.py computes it). The stability term prices the
deviation at a rate; the guard makes "no worse than the gains we start from" a near-constraint,
which a rate cannot be without drowning the burden.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from twmm_jax.sim import FALL_PITCH, Trace

SETTLED_RATE = 0.02  # rad/s (about 1 deg/s): the heading has settled once |phi'| stays below this
STOPPED_EPS = 1e-6  # m: the desired point has stopped once it moves less than this to its end


V_POWER = 16.0  # the power mean that smooths the maximum of V while moving (LossWeights.v_power)


class Metrics(NamedTuple):
    """Scalar summaries of one rollout (each a 0-d array; batched under vmap)."""

    force_rms: jax.Array  # RMS |F_hum| (horizontal), N: the human's burden
    force_peak: jax.Array  # max |F_hum|, N
    human_work: jax.Array  # integral of |F_hum . v_obj| dt, J
    balance_rms: jax.Array  # RMS (q0 - q0_cmd) while upright (before a fall), rad: deviation from balance
    balance_max: jax.Array  # max |q0 - q0_cmd| while upright, rad
    pitch_rate_rms: jax.Array  # RMS q0' while upright, rad/s
    fall_margin: jax.Array  # FALL_PITCH - max |q0|, rad (<= 0 once fallen)
    lean_rms: jax.Array  # RMS |q0| from upright, rad (mostly the load's lean: reported, not a stability)
    lean_max: jax.Array  # max |q0|, rad
    fell: jax.Array  # 1.0 if the robot fell or diverged, else 0.0
    diverged: jax.Array  # 1.0 if the simulation produced a NaN or inf (then fell is 1.0 too)
    v_end: jax.Array  # V (33) at the end of the hold
    v_moving: jax.Array  # the largest V while the object moved faster than v_a (k > 0)
    v_ratio: jax.Array  # v_end / v_moving: < 1 where the platform reconfigured after the stop
    v_ratio_loss: jax.Array  # v_end over the power mean of V while moving: the ratio the loss's configuration term sees
    phi_change: jax.Array  # heading at the end less the heading at the start, rad
    settle_time: jax.Array  # s from the stop until |phi'| < SETTLED_RATE for good (inf: still turning)
    tracking_rms: jax.Array  # RMS distance of the object from the human's desired point, m


def stop_time(trace: Trace) -> jax.Array:
    """When the human's desired point stopped for good (the trace's first time if it never moved)."""
    moved = jnp.linalg.norm(trace.obj_des - trace.obj_des[-1], axis=1) > STOPPED_EPS
    last = jnp.max(jnp.where(moved, jnp.arange(moved.shape[0]), -1))
    return trace.t[jnp.clip(last + 1, 0, moved.shape[0] - 1)]


def settle_time(trace: Trace) -> jax.Array:
    """Seconds from the stop until the heading rate stays below SETTLED_RATE; inf if it never does."""
    t_stop = stop_time(trace)
    turning = (jnp.abs(trace.phi_dot) >= SETTLED_RATE) & (trace.t >= t_stop)
    last = jnp.max(jnp.where(turning, jnp.arange(turning.shape[0]), -1))
    n = turning.shape[0]
    settled_at = jnp.where(last < 0, t_stop, trace.t[jnp.clip(last + 1, 0, n - 1)])
    return jnp.where(last == n - 1, jnp.inf, settled_at - t_stop)


def metrics(trace: Trace, dt: float, v_power: float = V_POWER) -> Metrics:
    """Metrics of one trace; `dt` is the time between its rows, s; v_power: LossWeights.v_power (v_ratio_loss's)."""
    f = trace.f_hum[:, :2]
    f_norm2 = jnp.sum(f * f, axis=1)
    f_norm = _safe_sqrt(f_norm2)
    q0 = trace.q0
    dev = q0 - trace.q0_cmd
    upright = _upright(trace)
    moving = trace.k > 0.0
    v_moving = jnp.max(jnp.where(moving, trace.manipulability, 0.0))
    lean_max = jnp.max(jnp.abs(q0))
    return Metrics(
        force_rms=_safe_sqrt(jnp.mean(f_norm2)),
        force_peak=jnp.max(f_norm),
        human_work=jnp.sum(jnp.abs(jnp.sum(trace.f_hum * trace.obj_vel, axis=1))) * dt,
        balance_rms=_safe_sqrt(_mean_over(dev * dev, upright)),
        balance_max=jnp.max(jnp.where(upright, jnp.abs(dev), 0.0)),
        pitch_rate_rms=_safe_sqrt(_mean_over(trace.q0_dot**2, upright)),
        fall_margin=FALL_PITCH - lean_max,
        lean_rms=_safe_sqrt(jnp.mean(q0 * q0)),
        lean_max=lean_max,
        fell=trace.fallen[-1].astype(q0.dtype),
        diverged=trace.diverged[-1].astype(q0.dtype),
        v_end=trace.manipulability[-1],
        v_moving=v_moving,
        v_ratio=trace.manipulability[-1] / jnp.where(v_moving > 0, v_moving, jnp.inf),
        v_ratio_loss=trace.manipulability[-1] / _moving_v(trace, v_power),
        phi_change=trace.phi[-1] - trace.phi[0],
        settle_time=settle_time(trace),
        tracking_rms=_safe_sqrt(jnp.mean(jnp.sum((trace.obj_pos[:, :2] - trace.obj_des) ** 2, axis=1))),
    )


class LossWeights(NamedTuple):
    """Weights and scales of the scalar loss (each term is dimensionless: a value over its scale)."""

    burden: float = 1.0  # on force_rms / force_scale
    # on force_rms over the reference's force_rms (the base gains' on the same scenario; the larger
    # of it and relative_floor N): 1 at the base gains on every scenario, 0.5 at a 50 % cut, so each
    # scenario's saving counts alike, a 2 N creep's as a 17 N walk's. 0: off (the library's default);
    # without a reference the term is 0.
    relative_burden: float = 0.0
    relative_floor: float = 0.5  # N
    peak: float = 0.5  # on a smooth maximum of |F_hum| / peak_scale (the spikes RMS hides)
    stability: float = 1.0  # on RMS(q0 - q0_cmd) / balance_scale + RMS(q0') / rate_scale, while upright
    configuration: float = 1.0  # on a hinge past configuration_target of v_end / v_moving: reconfigure after the stop
    fall: float = 10.0  # on the smooth excess of |q0| over the fall margin, and the fall flag
    force_scale: float = 5.0  # N
    peak_scale: float = 20.0  # N
    peak_softness: float = 1.0  # N: resolution of the smooth maximum of |F_hum|
    balance_scale: float = 0.05  # rad (3 deg off balance)
    rate_scale: float = 0.5  # rad/s
    fall_margin: float = 0.8 * FALL_PITCH  # rad: the pitch penalty starts here
    fall_softness: float = 0.05  # rad
    v_power: float = V_POWER  # V while moving: the power mean of V over the moving rows (k > 0), a smooth max
    # "reconfigured": V at the end at most this fraction of V while moving; the hinge's width. Not
    # reconfiguring (a ratio of ~0.8) then costs ~6, more than the force it saves (~14 N RMS: ~3).
    configuration_target: float = 0.5
    configuration_softness: float = 0.05
    # Only scenarios holding still this long after their stop (s: their own hold, scenarios.holds, or
    # to the horizon where one is set) are priced for reconfiguring: on a shorter hold V is still
    # falling, and the hinge prices how fast the base reconfigures rather than whether it does
    # (reference_of: the hinge is off there). 0: every scenario is priced.
    configuration_hold: float = 0.0
    # The balance guard: the balance deviation may not grow past a reference's, the base gains' on the
    # same scenario (the tuner's Problem computes it; without one the term is 0). The term is a smooth
    # hinge of the relative excess, ~max(0, balance_rms / reference - 1), guard_softness wide. 0: off
    # (the library's default); the tuner's searches turn it on (tune.config.SEARCH_WEIGHTS says why).
    guard: float = 0.0
    guard_softness: float = 0.05


class Reference(NamedTuple):
    """What the loss holds a rollout to on its scenario: the base gains' own figures there (the
    tuner's Problem rolls them out once on each training scenario)."""

    balance: jax.Array  # RMS balance deviation, rad (Metrics.balance_rms): the guard's
    v_ratio: jax.Array  # the configuration ratio the loss sees (Metrics.v_ratio_loss)
    force: Any = None  # RMS human force, N (Metrics.force_rms): the relative burden's; None: that term is 0


def uses_reference(weights: LossWeights) -> bool:
    """Whether the loss holds a rollout to a Reference: the guard or the relative burden is weighted."""
    return weights.guard > 0 or weights.relative_burden > 0


def reference_of(metrics: Metrics, weights: LossWeights = LossWeights(), holds=None) -> Reference:
    """The Reference that the base gains' metrics on each scenario give (the force only where the
    relative burden is weighted). holds: each scenario's seconds at rest after its stop
    (scenarios.holds; the metrics' last axis); where one is shorter than configuration_hold, the
    configuration hinge's target is inf there, so that scenario's configuration term is 0."""
    v_ratio = metrics.v_ratio_loss
    if weights.configuration_hold > 0:
        if holds is None:
            raise ValueError("weights.configuration_hold needs each scenario's hold (reference_of's holds)")
        short = jnp.asarray(holds) < weights.configuration_hold
        v_ratio = jnp.where(short, jnp.inf, jnp.asarray(v_ratio))
    return Reference(balance=metrics.balance_rms, v_ratio=v_ratio,
                     force=metrics.force_rms if weights.relative_burden > 0 else None)


def loss_terms(trace: Trace, weights: LossWeights = LossWeights(), reference: Reference | jax.Array | None = None
               ) -> dict[str, jax.Array]:
    """The loss's terms, each smooth in the trace (no hard max where a gradient must pass).

    reference: a Reference, or its balance alone. The guard term holds this trace's balance
    deviation under the reference's; the configuration term's hinge starts at the larger of
    configuration_target and the reference's ratio: a scenario whose hold is too short for the base
    gains to reconfigure in asks no faster reconfiguration than theirs (a drawn partner's 6 s hold:
    docs/tuning.md, "The CPU default"). None: the guard term is 0, the hinge at configuration_target."""
    f = trace.f_hum[:, :2]
    f2 = jnp.sum(f * f, axis=1)
    force_rms = _safe_sqrt(jnp.mean(f2))
    burden = force_rms / weights.force_scale
    peak = _smooth_max(_safe_sqrt(f2), 1.0 / weights.peak_softness) / weights.peak_scale
    dev = trace.q0 - trace.q0_cmd
    upright = _upright(trace)  # as metrics: a fallen rollout's frozen rows are the fall term's
    balance = _safe_sqrt(_mean_over(dev * dev, upright))
    stability = balance / weights.balance_scale + _safe_sqrt(_mean_over(trace.q0_dot**2, upright)) / weights.rate_scale
    ratio = trace.manipulability[-1] / _moving_v(trace, weights.v_power)
    configuration = configuration_hinge(ratio, reference, weights)
    excess = jax.nn.softplus((jnp.abs(trace.q0) - weights.fall_margin) / weights.fall_softness)
    fall = jnp.mean(excess) + trace.fallen[-1].astype(trace.q0.dtype)  # the flag: a constant penalty
    return {"burden": burden, "peak": peak, "stability": stability, "configuration": configuration, "fall": fall,
            "guard": balance_guard(balance, reference, weights),
            "relative_burden": relative_burden(force_rms, reference, weights)}


def relative_burden(force_rms: jax.Array, reference: Reference | jax.Array | None, weights: LossWeights = LossWeights()
                    ) -> jax.Array:
    """The relative burden term: force_rms over the reference's, floored at relative_floor N; 0
    without a reference force."""
    if not isinstance(reference, Reference) or reference.force is None:
        return jnp.zeros_like(force_rms)
    ref = jnp.maximum(jnp.asarray(reference.force, force_rms.dtype), weights.relative_floor)
    return force_rms / ref


def configuration_hinge(ratio: jax.Array, reference: Reference | jax.Array | None,
                        weights: LossWeights = LossWeights()) -> jax.Array:
    """The configuration term: softplus((ratio - target) / configuration_softness), the target
    configuration_target, or the reference's ratio where that is larger (loss_terms)."""
    target = jnp.asarray(weights.configuration_target, ratio.dtype)
    if isinstance(reference, Reference):
        target = jnp.maximum(target, jnp.asarray(reference.v_ratio, ratio.dtype))
    return jax.nn.softplus((ratio - target) / weights.configuration_softness)


def balance_guard(balance: jax.Array, reference: Reference | jax.Array | None, weights: LossWeights = LossWeights()
                  ) -> jax.Array:
    """The guard term: s softplus((balance / reference - 1) / s), s = guard_softness: about the
    relative excess of the balance deviation over the reference's where it is larger, s ln 2 at the
    reference, near 0 below it; 0 without a reference."""
    if reference is None:
        return jnp.zeros_like(balance)
    if isinstance(reference, Reference):
        reference = reference.balance
    s = weights.guard_softness
    ref = jnp.maximum(jnp.asarray(reference, balance.dtype), jnp.finfo(balance.dtype).tiny)
    return s * jax.nn.softplus((balance / ref - 1.0) / s)


def combine(terms: dict[str, jax.Array], weights: LossWeights = LossWeights()) -> jax.Array:
    """The weighted sum of loss_terms' terms."""
    return sum(getattr(weights, name) * value for name, value in terms.items())


def loss(trace: Trace, weights: LossWeights = LossWeights(), reference: jax.Array | None = None) -> jax.Array:
    """The scalar loss: weighted burden + stability + configuration + fall (+ guard) terms."""
    return combine(loss_terms(trace, weights, reference), weights)


def _moving_v(trace: Trace, power: float) -> jax.Array:
    """V while the object moved (k > 0, as metrics' v_moving), smoothly: the power mean of V over
    those rows, scaled by its (constant) maximum so that it is free of V's units and cannot
    underflow; inf where nothing moved (the ratio is then 0)."""
    moving = (trace.k > 0.0).astype(trace.manipulability.dtype)
    scale = jax.lax.stop_gradient(jnp.max(moving * trace.manipulability))
    scale = jnp.where(scale > 0, scale, 1.0)
    u = trace.manipulability / scale
    count = jnp.sum(moving)
    mean = jnp.sum(moving * u**power) / jnp.where(count > 0, count, 1.0)
    safe = jnp.where(mean > 0, mean, 1.0)
    return jnp.where((count > 0) & (mean > 0), scale * safe ** (1.0 / power), jnp.inf)


def _upright(trace: Trace) -> jax.Array:
    """The rows before the rollout fell (all rows if it never did)."""
    return ~trace.fallen


def _mean_over(x: jax.Array, rows: jax.Array) -> jax.Array:
    """The mean of x over the selected rows; 0 where none is selected (a fall in the first row)."""
    count = jnp.sum(rows)
    return jnp.sum(jnp.where(rows, x, 0.0)) / jnp.maximum(count, 1)


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt with a finite gradient at 0."""
    safe = jnp.where(x > 0, x, 1.0)
    return jnp.where(x > 0, jnp.sqrt(safe), 0.0)


def _smooth_max(x: jax.Array, sharpness: jax.Array) -> jax.Array:
    """A smooth maximum (log-sum-exp at `sharpness`), >= max(x) - log(n) / sharpness."""
    return jax.nn.logsumexp(sharpness * x) / sharpness


__all__ = ["LossWeights", "Metrics", "Reference", "SETTLED_RATE", "V_POWER", "balance_guard", "combine",
           "configuration_hinge", "loss", "loss_terms", "metrics", "reference_of", "relative_burden", "settle_time",
           "stop_time", "uses_reference"]
