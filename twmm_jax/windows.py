"""The whole task's gradient in parallel windows: the scenario cut into windows of W steps, each
differentiated from the state the forward rollout of the same parameters reached at its start
(the gradient stopped there), all windows in one vmapped program, and the whole task's loss taken
on the windows' rows put back in order. The sequential depth of the reverse pass is W, not the
scenario.

    win = windows.make(robot, n_steps, window_steps, names)           # MJX, the tuner's loss
    starts = jax.jit(win.forward)(theta, base, scenarios)             # the forward: each window's start state
    g = jax.jit(win.gradient)(theta, base, scenarios, starts)         # windows.Gradient over the stacked set

With one window as long as the task this is grad.make_gradient's full gradient; with windows of
k trace rows it is the gradient of sim.make_rollout(..., truncate_every=k) (truncated
backpropagation), computed window by window in parallel instead of in one sequence
(tests/test_windows.py checks both). A window in which the robot fell (or that starts fallen), one
that ends less than `fall_onset` seconds before the fall, or one whose gradient is not finite, is
dropped from the sum and counted (Gradient.dropped): a fall freezes the state, and the gradient
through it, or through the tipping that leads to it, says nothing about the gains (on a drawn
partner the 1 s window before a fall had a gradient norm of 2e24 where the others had 0.01 to
1.7: docs/gpu.md, "The whole task's gradient in windows"). With `outlier` > 0 a window whose
gradient norm is more than `outlier` times the median of the kept windows' norms (every
scenario's, in one program) is dropped too, and counted apart (Gradient.exploded): one exploding
window otherwise decides the mean over the scenarios. The hybrid's float32 windows exploded where
the same windows in float64 were tame, and no one factor recovered float64's steps (docs/gpu.md,
"Where the exploding gradients came from"), so the tuner's default is 0.

The forward is the gradient method's own (MJX, `forward`), or the rollouts a search runs anyway
(`evaluate`: the forward's rows reduced to each scenario's batch.Evaluation beside the starts, as
batch.make_evaluate's; tune's hybrid takes its generation's and differentiates its best
candidate's windows without a forward of its own). A start is the sim carry there with the
physics kept as an engine.CState (engine.state_of, a few hundred numbers a window) and put back
into an mjx.Data by engine.data_at; one stacked carry per window.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from mujoco import mjx

from twmm_jax import batch as B
from twmm_jax import cost, human, sim
from twmm_jax import engine as E
from twmm_jax import grad as G
from twmm_jax import robot as rb
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P


class Gradient(NamedTuple):
    """The windowed gradient of the loss over a scenario set, with respect to the differentiated vector."""

    loss: jax.Array  # mean over the scenarios of the whole task's loss (on the windows' rows)
    grad: jax.Array  # (n,) mean over the scenarios of the sum of their kept windows' gradients
    finite: jax.Array  # bool: at least one window was kept (grad is then finite)
    windows: jax.Array  # int: windows differentiated (scenarios x windows)
    dropped: jax.Array  # int: windows left out: fallen in, before or within fall_onset of a fall, non-finite, or exploded
    evaluation: B.Evaluation  # aggregated over the set (batch.aggregate)
    window_norms: jax.Array  # (scenarios, windows): each window's gradient norm (inf where not finite)
    window_fell: jax.Array  # (scenarios, windows) bool: the robot fell in or before the window
    window_kept: jax.Array  # (scenarios, windows) bool: the window's gradient is in the sum
    exploded: Any = 0  # int: of the dropped, windows whose norm passed `outlier` times the kept windows' median


class Windowed(NamedTuple):
    """forward(x, base, scenarios) -> starts; evaluate(x, base, scenarios, reference=None) -> (starts,
    batch.Evaluation of each scenario); gradient(x, base, scenarios, starts, reference=None) ->
    Gradient; per_window(x, base, scenarios, starts, reference=None) -> (each scenario's
    batch.Evaluation, every window's gradient (scenarios, windows, n), its rows' fall flags), which
    reduce(evaluations, grads, fallen, outlier) makes into gradient's Gradient. x is the
    differentiated vector (theta, or the tuner's coordinates through `transform`)."""

    forward: Callable[..., Any]
    gradient: Callable[..., Gradient]
    evaluate: Callable[..., tuple]
    n_windows: int
    window_steps: int
    per_window: Callable[..., tuple] = None
    reduce: Callable[..., Gradient] = None


def n_windows_for(n_steps: int, window_steps: int) -> int:
    """Windows covering n_steps (the last one may run past the task's end: its extra rows are not used)."""
    return -(-n_steps // window_steps)


def make(
    robot: rb.Robot, n_steps: int, window_steps: int, names: Sequence[str], *, decimation: int = sim.DECIMATION,
    weights: cost.LossWeights = cost.LossWeights(), design: ctl.Design = ctl.Design(), fall_pitch: float = sim.FALL_PITCH,
    transform: Callable[[jax.Array], jax.Array] | None = None, checkpoint: bool = True, engine: str | E.Engine = "mjx",
    fall_onset: float = 1.0, outlier: float = 0.0,
) -> Windowed:
    """The windowed gradient of the loss of n_steps (a multiple of decimation) in windows of
    window_steps (a multiple of decimation; a window >= n_steps: the full gradient).

    transform: maps the differentiated vector to the tuned parameters' values (default: identity;
    the tuner passes its coordinates' map). checkpoint: rematerialise each trace row's segment in
    the reverse pass (memory per row, not per step), as grad.make_loss. fall_onset: seconds before
    a fall whose windows are dropped too (kept_windows). outlier: a window whose gradient norm passes
    this many times the median of the kept windows' is dropped too (outlying; 0: none is)."""
    names = G.check_tunable(names)
    if n_steps <= 0 or n_steps % decimation:
        raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of decimation ({decimation})")
    if window_steps <= 0 or window_steps % decimation:
        raise ValueError(f"window_steps ({window_steps}) must be a positive multiple of decimation ({decimation})")
    window_steps = min(window_steps, n_steps)
    n_windows = n_windows_for(n_steps, window_steps)
    segments = window_steps // decimation  # trace rows a window
    n_rows = n_steps // decimation
    eng = engine if isinstance(engine, E.Engine) else E.make(robot, engine)
    loop = sim.closed_loop(robot, eng, controller=ctl.make(robot, design), fall_pitch=fall_pitch)
    to_theta = transform or (lambda x: x)
    dt = robot.dt * decimation
    if not fall_onset >= 0:
        raise ValueError(f"fall_onset must be a non-negative number of seconds, got {fall_onset}")
    onset_rows = int(round(fall_onset / dt))
    if not outlier >= 0:
        raise ValueError(f"outlier must be a non-negative factor over the windows' median gradient norm (0: off), got {outlier}")

    def params_of(x, base):
        return G.with_values(base, names, to_theta(x))

    def compact(c):  # a carry with its physics as the state a step reads (engine.state_of)
        return c._replace(phys=E.state_of(c.phys)) if isinstance(c.phys, mjx.Data) else c

    def forward_rows(x, base, sc):
        """Each window's start (compact) and the rows of the whole task, in windows."""
        params = params_of(x, base)
        carry, const = loop.start(params, sc)

        def window(c, _):
            c_next, rows = sim.run_segments(loop, eng, params, sc, const, c, segments, decimation)
            return c_next, (compact(c), rows)

        _, (starts, rows) = jax.lax.scan(window, carry, None, length=n_windows)
        return jax.lax.stop_gradient(starts), rows

    def forward_one(x, base, sc):
        return forward_rows(x, base, sc)[0]

    def evaluate_one(x, base, sc, reference):
        starts, rows = forward_rows(x, base, sc)
        floats, flags = _split(rows)
        return starts, B.evaluation_of(_trace(floats, flags, n_rows), dt, weights, reference)

    def window_rows(x, base, sc, start, index):
        """One window's trace rows from its start state (window 0: from the rest, with the
        gradient through the controller's initial state; the others: gradient stopped)."""
        params = params_of(x, base)
        fresh, const = loop.start(params, sc)
        if isinstance(start.phys, E.CState) and isinstance(fresh.phys, mjx.Data):
            start = start._replace(phys=E.data_at(fresh.phys, start.phys))
        carry = jax.tree.map(lambda f, s: jnp.where(index == 0, f, jax.lax.stop_gradient(s)), fresh, start)
        _, rows = sim.run_segments(loop, eng, params, sc, const, carry, segments, decimation, checkpoint=checkpoint)
        return _split(rows)

    def windows_of(x, base, scenarios, starts, reference):
        """Every window of every scenario as one vmap over scenarios x windows (a copy of x each,
        for its own gradient) under one vjp; each scenario's loss on its windows' rows put back in
        order. (A vmap over scenarios of a vjp of a vmap over windows gives the same numbers, but
        its tracing batches the linearised and transposed scans a second time: benchmarks/NOTES.md 24.)"""
        n_sc = jax.tree.leaves(scenarios)[0].shape[0]
        items = n_sc * n_windows
        flat = lambda a: a.reshape((items,) + a.shape[2:])  # noqa: E731
        xs = jnp.broadcast_to(x, (n_sc, n_windows) + x.shape)
        per_window = jax.tree.map(lambda a: jnp.repeat(a, n_windows, axis=0), scenarios)
        run = jax.vmap(window_rows, in_axes=(0, None, 0, 0, 0))
        index = jnp.tile(jnp.arange(n_windows), n_sc)
        floats, pullback, flags = jax.vjp(
            lambda xs: run(flat(xs), base, per_window, jax.tree.map(flat, starts), index), xs, has_aux=True)
        unflat = lambda a: a.reshape((n_sc, n_windows) + a.shape[1:])  # noqa: E731
        floats, flags = jax.tree.map(unflat, floats), jax.tree.map(unflat, flags)

        def losses(floats):
            evs = jax.vmap(lambda f, fl, r: B.evaluation_of(_trace(f, fl, n_rows), dt, weights, r))(floats, flags, reference)
            return jnp.sum(evs.loss), evs  # separate terms: each scenario's rows get its own loss's cotangent

        (_, evs), cotangent = jax.value_and_grad(losses, has_aux=True)(floats)
        (grads,) = pullback(jax.tree.map(flat, cotangent))  # (scenarios, windows, n)
        return evs, grads, flags["fallen"]

    def forward(x, base, scenarios):
        """The start state of every window of every scenario (stacked: scenarios x windows)."""
        return jax.vmap(forward_one, in_axes=(None, None, 0))(x, base, scenarios)

    def evaluate(x, base, scenarios, reference=None):
        """forward's starts and each scenario's batch.Evaluation of the same rollouts (reference: as
        gradient's)."""
        return jax.vmap(evaluate_one, in_axes=(None, None, 0, 0))(x, base, scenarios, reference)

    def per_window(x, base, scenarios, starts, reference=None):
        return windows_of(x, base, scenarios, starts, reference)

    def reduce(evs, grads, fallen, outlier=outlier) -> Gradient:
        """The Gradient of per_window's windows (kept_mean)."""
        g, ok, norms, fell, keep, wild = kept_mean(grads, fallen, n_rows, onset_rows, outlier)
        total = keep.size
        return Gradient(loss=jnp.mean(evs.loss), grad=g, finite=jnp.any(ok), windows=jnp.asarray(total),
                        dropped=total - jnp.sum(keep), evaluation=B.aggregate(evs), window_norms=norms, window_fell=fell,
                        window_kept=keep, exploded=jnp.sum(wild))

    def gradient(x, base, scenarios, starts, reference=None) -> Gradient:
        return reduce(*windows_of(x, base, scenarios, starts, reference))

    return Windowed(forward, gradient, evaluate, n_windows, window_steps, per_window, reduce)


def kept_windows(fallen: jax.Array, finite: jax.Array, n_rows: int, onset_rows: int) -> tuple[jax.Array, jax.Array]:
    """(kept, fell) of each window from its rows' fall flags (windows, rows a window) and whether
    its gradient is finite (windows,): a window is kept when its gradient is finite and it ends at
    least onset_rows trace rows before the first row (of the task's n_rows) in which the robot has
    fallen; fell: the robot fell in or before it."""
    n_windows, segments = fallen.shape
    row = jnp.arange(n_windows)[:, None] * segments + jnp.arange(segments)[None, :]
    fallen = fallen & (row < n_rows)  # rows past the task's end are not the task's
    first_fall = jnp.min(jnp.where(fallen, row, n_windows * segments))  # no fall: the last window's end
    ends = (jnp.arange(n_windows) + 1) * segments
    clear = ~jnp.any(fallen) | (ends <= first_fall - onset_rows)
    return finite & clear, jnp.any(fallen, axis=1)


def kept_mean(grads: jax.Array, fallen: jax.Array, n_rows: int, onset_rows: int, outlier: float = 0.0) -> tuple:
    """Every window's gradient (scenarios, windows, n) with its rows' fall flags (scenarios, windows,
    rows) reduced as the windowed gradient takes them: (the mean over the scenarios with a kept
    window of the sum of their kept windows' gradients, which scenarios have one, each window's norm
    (inf where not finite), whether it fell in or before, whether it is kept, whether it is an
    outlier). Kept: clear of falls with a finite gradient (kept_windows), and not outlying among
    them (outlying, over every scenario)."""
    finite = jnp.all(jnp.isfinite(grads), axis=2)
    clear, fell = jax.vmap(kept_windows, in_axes=(0, 0, None, None))(fallen, finite, n_rows, onset_rows)
    norms = jnp.where(finite, jnp.linalg.norm(jnp.nan_to_num(grads), axis=2), jnp.inf)
    wild = outlying(norms, clear, outlier)
    keep = clear & ~wild
    ok = jnp.any(keep, axis=1)
    per_scenario = jnp.sum(jnp.where(keep[..., None], grads, 0.0), axis=1)
    g = jnp.sum(jnp.where(ok[:, None], per_scenario, 0.0), axis=0) / jnp.maximum(jnp.sum(ok), 1)
    return g, ok, norms, fell, keep, wild


def outlying(norms: jax.Array, kept: jax.Array, factor: float) -> jax.Array:
    """The kept windows (any shape, with their norms) whose norm is more than `factor` times the
    median of the kept windows' norms; factor 0, or fewer than three kept windows (no median to hold
    one to): none."""
    if not factor:
        return jnp.zeros(kept.shape, bool)
    median = jnp.nanmedian(jnp.where(kept, norms, jnp.nan))
    return kept & (jnp.sum(kept) > 2) & (norms > factor * median)


def _split(rows: sim.Trace) -> tuple[dict, dict]:
    """A Trace's floating fields (differentiated) and the rest (the fall flags)."""
    d = rows._asdict()
    floats = {k: v for k, v in d.items() if jnp.issubdtype(v.dtype, jnp.floating)}
    return floats, {k: v for k, v in d.items() if k not in floats}


def _trace(floats: dict, flags: dict, n_rows: int) -> sim.Trace:
    """The windows' rows (windows, rows a window, ...) put back in order: one Trace of n_rows."""
    flat = {k: v.reshape((-1,) + v.shape[2:])[:n_rows] for k, v in {**floats, **flags}.items()}
    return sim.Trace(**flat)


__all__ = ["Gradient", "Windowed", "kept_mean", "kept_windows", "make", "n_windows_for", "outlying"]
