"""Scenario sets: named trajectories plus randomised humans and objects, stacked for vmap.

A set is what the tuner trains on and the sweeps evaluate on, so that a tuned controller is robust
to the partner rather than fitted to one human. Draws (each independent, from one seed):

- the human's impedance: each of M, D, K per axis is Tsuji's value times exp(sigma * N(0, 1))
  (log-normal, median Tsuji's value; sigma = `impedance_sigma`, 0.3 by default: about +-35 %);
- the human's hold on the object's direction (human.HUMAN_YAW_K, _D): the same log-normal factor;
- the object's mass: uniform on `mass_range` kg (the paper carries 1 kg), weight m g.

With `sampling = "stratified"` the randomised scenarios are a Latin hypercube of these same
draws: each of a partner's 15 draws (speed, heading, turn and its angle, the two cruises, the
mass, M, D, K per axis and the yaw hold's two factors) takes one of n equal-probability strata
per draw, every stratum once over the n partners, so that n = 6 partners already span each range
to its ends (the slowest creep and the lightest object among them, not only where six
independent draws happen to fall). The marginals are unchanged.

The randomised scenarios reuse the named trajectories in turn (`trajectories = "named"`), or each
draws its own carry (`"random"`, random_trajectory: a speed from a creep to a brisk carry, a
heading, half of them a turn of up to 90 degrees on the way, then a hold). Scenarios of different
lengths are padded to one knot count (knots appended past the end at the last velocity); a batch
runs to its longest, where a shorter one simply holds still longer, so the tuner and tune.evaluate
run a set in batches of similar length (length_buckets).
"""
from __future__ import annotations

import re
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from twmm_jax import human


class ScenarioSet(NamedTuple):
    """A stacked batch of scenarios (a leading axis S on every leaf) and their labels."""

    scenarios: human.Scenario
    labels: tuple[str, ...]
    duration: float  # s: the longest scenario's (padding knots lie past every scenario's end)
    durations: tuple[float, ...] = ()  # s: each scenario's own length (its last knot before padding)

    @property
    def size(self) -> int:
        return len(self.labels)


class SetSpec(NamedTuple):
    """How to build a ScenarioSet (the tuner's and the sweeps' `scenarios` config)."""

    names: tuple[str, ...] = ("paper",)
    n_random: int = 0  # randomised humans and objects on top of the named scenarios as given
    seed: int = 0
    impedance_sigma: float = 0.3
    mass_range: tuple[float, float] = (0.5, 1.5)  # kg
    trajectories: str = "named"  # of the randomised ones: "named" (in turn) or "random" (random_trajectory)
    sampling: str = "iid"  # of the randomised ones: "iid" (independent draws) or "stratified" (a Latin hypercube)


TRAJECTORIES = ("named", "random")
SAMPLINGS = ("iid", "stratified")
# random_trajectory's ranges: the partner range's creep to its carry (scenarios.partner_range)
SPEED_RANGE = (0.08, 0.45)  # m/s
HEADING_RANGE = (-0.3, 0.3)  # rad, of the first leg
TURN_RANGE = (-np.pi / 2, np.pi / 2)  # rad, the second leg's heading less the first's
CRUISE_RANGE = (1.0, 3.0)  # s per leg at speed
RANDOM_HOLD = 6.0  # s at rest after the stop (the held-out and partner sets' hold)


def _finite_number(x) -> bool:
    """A finite int or float, not a bool (which Python counts as an int)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_)) and bool(np.isfinite(x))


def check_spec(spec: SetSpec) -> SetSpec:
    """A one-line ValueError naming what is wrong in a SetSpec."""
    if not spec.names:
        raise ValueError("scenarios.names is empty")
    for n in spec.names:
        if n not in human.SCENARIOS and parse_turning(n) is None and parse_paper_hold(n) is None:
            raise ValueError(f"unknown scenario {n!r} in scenarios.names; known: {', '.join(human.SCENARIOS)}, "
                             f"{PAPER_HOLD_PREFIX}<T>s (the paper's walk, then a hold of T s) "
                             f"or {TURNING_PREFIX}<mass>kg-x<factor>-<speed>[-turn<T>s] (a carry through a "
                             f"90-degree turn, e.g. {TURNING_PREFIX}{turning_label(*TURNING_GRID[-1])})")
    if not _finite_number(spec.n_random) or int(spec.n_random) != spec.n_random or spec.n_random < 0:
        raise ValueError(f"scenarios.n_random must be a non-negative integer, got {spec.n_random!r}")
    if not _finite_number(spec.impedance_sigma) or spec.impedance_sigma < 0:
        raise ValueError(f"scenarios.impedance_sigma must be a finite number >= 0, got {spec.impedance_sigma!r}")
    bad_range = len(spec.mass_range) != 2 or not all(_finite_number(x) for x in spec.mass_range)
    if bad_range or not (0 < spec.mass_range[0] <= spec.mass_range[1]):
        raise ValueError(f"scenarios.mass_range must be two finite numbers 0 < low <= high kg, got {list(spec.mass_range)}")
    if spec.trajectories not in TRAJECTORIES:
        raise ValueError(f"scenarios.trajectories must be one of {', '.join(TRAJECTORIES)}, got {spec.trajectories!r}")
    if spec.sampling not in SAMPLINGS:
        raise ValueError(f"scenarios.sampling must be one of {', '.join(SAMPLINGS)}, got {spec.sampling!r}")
    return spec


def random_trajectory(rng: np.random.Generator) -> human.Scenario:
    """A carry drawn over the range a user meets (Tsuji's human, the paper's object): 1 s at rest,
    a 1 s ramp to a speed in SPEED_RANGE on a heading in HEADING_RANGE, a cruise in CRUISE_RANGE;
    with probability 1/2 a 1 s turn by an angle in TURN_RANGE and a second cruise; a 1 s ramp
    down and a RANDOM_HOLD s hold."""
    speed = rng.uniform(*SPEED_RANGE)
    heading = rng.uniform(*HEADING_RANGE)
    turn = rng.uniform(*TURN_RANGE) if rng.uniform() < 0.5 else 0.0
    cruise = rng.uniform(*CRUISE_RANGE)
    return _trajectory(speed, heading, turn, cruise, rng.uniform(*CRUISE_RANGE) if turn else 0.0)


def _trajectory(speed: float, heading: float, turn: float, cruise: float, cruise2: float) -> human.Scenario:
    """random_trajectory's carry from its draws (turn 0: no turn and no second cruise)."""
    leg = lambda h: speed * np.array([np.cos(h), np.sin(h)])  # noqa: E731
    pieces = [(1.0, (0.0, 0.0)), (1.0, leg(heading)), (cruise, leg(heading))]
    if turn:
        pieces += [(1.0, leg(heading + turn)), (cruise2, leg(heading + turn))]
    pieces += [(1.0, (0.0, 0.0)), (RANDOM_HOLD, (0.0, 0.0))]
    return human.make_scenario(*human.segments(*pieces))


def randomised(base: human.Scenario, rng: np.random.Generator, spec: SetSpec, gravity: float) -> human.Scenario:
    """`base`'s trajectory with a human and an object drawn as the module docstring says."""
    def draw():
        return np.exp(spec.impedance_sigma * rng.normal(size=2))

    mass = rng.uniform(*spec.mass_range)
    yaw = draw()
    m, d, k = draw(), draw(), draw()
    return _partner(base, mass, m, d, k, yaw, gravity)


def _partner(base: human.Scenario, mass: float, m, d, k, yaw, gravity: float) -> human.Scenario:
    """`base`'s trajectory carried by Tsuji's human with M, D, K per axis (and the yaw hold's
    stiffness and damping) scaled by the given factors, holding an object of `mass` kg."""
    return human.make_scenario(
        np.asarray(base.t_knots), np.asarray(base.v_knots), human_m=np.asarray(human.TSUJI_M, float) * m,
        human_d=np.asarray(human.TSUJI_D, float) * d, human_k=np.asarray(human.TSUJI_K, float) * k,
        object_weight=mass * gravity, yaw_k=human.HUMAN_YAW_K * yaw[0], yaw_d=human.HUMAN_YAW_D * yaw[1],
    )


N_DRAWS = 15  # a partner's draws: 6 for its random_trajectory, 9 for randomised (module docstring)


def latin_hypercube(rng: np.random.Generator, n: int, dims: int) -> np.ndarray:
    """(n, dims) uniforms on (0, 1): in each column every one of n equal strata holds one value."""
    strata = np.stack([rng.permutation(n) for _ in range(dims)], axis=1)
    return (strata + rng.uniform(size=(n, dims))) / n


def stratified(base: human.Scenario | None, u: np.ndarray, spec: SetSpec, gravity: float) -> human.Scenario:
    """A partner from its row u of N_DRAWS uniforms (latin_hypercube), drawn as random_trajectory
    (base None) and randomised draw it: the same ranges and distributions, by inverse transforms."""
    from scipy.special import ndtri

    def between(x, lo_hi):
        return lo_hi[0] + x * (lo_hi[1] - lo_hi[0])

    if base is None:
        turn = between(u[3], TURN_RANGE) if u[2] < 0.5 else 0.0
        base = _trajectory(between(u[0], SPEED_RANGE), between(u[1], HEADING_RANGE), turn, between(u[4], CRUISE_RANGE),
                           between(u[5], CRUISE_RANGE) if turn else 0.0)
    factor = np.exp(spec.impedance_sigma * ndtri(u[7:]))  # M, D, K per axis, then the yaw hold's two
    return _partner(base, between(u[6], spec.mass_range), factor[0:2], factor[2:4], factor[4:6], factor[6:8], gravity)


def pad_knots(sc: human.Scenario, n_knots: int) -> human.Scenario:
    """The same scenario with `n_knots` knots: extra ones 1 s apart past the end, at the last velocity."""
    t, v = np.asarray(sc.t_knots), np.asarray(sc.v_knots)
    extra = n_knots - t.size
    if extra < 0:
        raise ValueError(f"cannot pad {t.size} knots down to {n_knots}")
    t = np.concatenate([t, t[-1] + np.arange(1, extra + 1, dtype=float)])
    v = np.concatenate([v, np.repeat(v[-1:], extra, axis=0)])
    return sc._replace(t_knots=jnp.asarray(t, sc.t_knots.dtype), v_knots=jnp.asarray(v, sc.v_knots.dtype))


def stack(items: Sequence[human.Scenario], labels: Sequence[str],
          durations: Sequence[float] | None = None) -> ScenarioSet:
    """Stack scenarios (padded to one knot count) into a ScenarioSet. `durations`: the items' own
    lengths where they were padded before (default: each item's last knot)."""
    own = tuple(float(d) for d in durations) if durations is not None else tuple(human.duration(s) for s in items)
    if len(own) != len(items):
        raise ValueError(f"{len(own)} durations for {len(items)} scenarios")
    n = max(int(np.size(s.t_knots)) for s in items)
    padded = [pad_knots(s, n) for s in items]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *padded)
    return ScenarioSet(batch, tuple(labels), max(own), own)


def holds(sset: ScenarioSet, horizon: float = 0.0) -> np.ndarray:
    """Each scenario's seconds at rest after its stop: from the knot where its desired velocity
    last reaches 0 to its own end (sset.durations), or to `horizon` where one is given (> 0: the
    rows a run over a horizon judges); its whole length if it never moves, 0 if it ends moving."""
    t, v = np.asarray(sset.scenarios.t_knots), np.linalg.norm(np.asarray(sset.scenarios.v_knots), axis=-1)
    ends = (horizon,) * sset.size if horizon > 0 else sset.durations
    out = []
    for j, end in enumerate(ends):
        moving = np.flatnonzero(v[j] > 0)
        if not moving.size:
            out.append(end)
        elif moving[-1] + 1 < t.shape[1]:
            out.append(max(0.0, end - t[j, moving[-1] + 1]))
        else:
            out.append(0.0)
    return np.asarray(out, float)


def length_buckets(durations: Sequence[float]) -> list[tuple[int, ...]]:
    """Indices into `durations` grouped for batches that run to their longest: longest first, each
    group holding the scenarios within a factor of two of its first (a short scenario batched with a
    long one costs the long one's steps; a separate batch costs its own per-step overhead)."""
    order = sorted(range(len(durations)), key=lambda i: (-float(durations[i]), i))
    buckets: list[list[int]] = []
    for i in order:
        if buckets and float(durations[i]) * 2 >= float(durations[buckets[-1][0]]):
            buckets[-1].append(i)
        else:
            buckets.append([i])
    return [tuple(sorted(b)) for b in buckets]


def build(spec: SetSpec, gravity: float) -> ScenarioSet:
    """The named scenarios (scenarios.named: human.SCENARIOS, or turning:<carry>), then
    spec.n_random randomised ones (trajectories taken in turn, or drawn: spec.trajectories).

    gravity: the model's, m/s^2 (robot.geometry.gravity), for the objects' weights.
    """
    check_spec(spec)
    rng = np.random.default_rng(spec.seed)
    items = [named(n, gravity) for n in spec.names]
    labels = list(spec.names)
    cube = latin_hypercube(rng, spec.n_random, N_DRAWS) if spec.sampling == "stratified" else None
    for i in range(spec.n_random):
        name = spec.names[i % len(spec.names)] if spec.trajectories == "named" else "random"
        if cube is not None:
            items.append(stratified(named(name, gravity) if name != "random" else None, cube[i], spec, gravity))
        else:
            base = named(name, gravity) if name != "random" else random_trajectory(rng)
            items.append(randomised(base, rng, spec, gravity))
        labels.append(f"{name}~{i}")
    return stack(items, labels)


def partner_range(gravity: float) -> ScenarioSet:
    """The partners a user will meet, at the corners of their range (an evaluation set):

    humans of half and of twice Tsuji's impedance (M, D, K and the yaw hold together), objects of
    0.5 and 2.5 kg, on a 0.08 m/s creep and a 0.45 m/s carry, each with a 6 s hold: 8 scenarios.
    """
    trajectories = {"creep": dict(distance=0.4, speed=0.08, t_ramp=1.0, t_hold=6.0),
                    "carry": dict(distance=1.35, speed=0.45, t_ramp=1.0, t_hold=6.0)}
    items, labels = [], []
    for traj, kw in trajectories.items():
        for factor in (0.5, 2.0):
            for mass in (0.5, 2.5):
                items.append(human.transport(
                    **kw, heading=human.PAPER_HEADING, human_m=factor * np.asarray(human.TSUJI_M),
                    human_d=factor * np.asarray(human.TSUJI_D), human_k=factor * np.asarray(human.TSUJI_K),
                    yaw_k=factor * human.HUMAN_YAW_K, yaw_d=factor * human.HUMAN_YAW_D, object_weight=mass * gravity))
                labels.append(f"{traj}-x{factor:g}-{mass:g}kg")
    return stack(items, labels)


TURNING_PREFIX = "turning:"  # a scenarios.names entry naming a turning_carry by its turning_label
# Carries through a 90-degree turn (twmm_jax.turning): (object kg, speed m/s, impedance factor, turn s).
# The partner range's masses and impedances at 0.3 m/s, 2.5 kg at 0.2 m/s, and the 2 kg carries again
# with the turn over 3 s instead of 1.5.
TURNING_GRID = tuple([(m, 0.3, f, 1.5) for m in (0.5, 1.0, 1.5, 2.0) for f in (0.5, 1.0, 2.0)]
                     + [(2.5, 0.2, f, 1.5) for f in (0.5, 1.0, 2.0)] + [(2.0, 0.3, f, 3.0) for f in (0.5, 1.0, 2.0)])


def turning_label(mass: float, speed: float, factor: float, turn: float) -> str:
    """A turning carry's name: '2.0kg-x2.0-0.30', with '-turn3s' where the turn is not 1.5 s."""
    return f"{mass:.1f}kg-x{factor:.1f}-{speed:.2f}" + ("" if turn == 1.5 else f"-turn{turn:g}s")


def turning_carry(mass: float, speed: float, factor: float, turn: float, gravity: float) -> human.Scenario:
    """At rest 1 s, speed up over 1 s to `speed` along W X, 1.5 s on, turn to W Y over `turn` s, 1 s
    on, stop over 1 s, hold 3 s; the partner's M, D and K `factor` times Tsuji's, the object `mass` kg."""
    t, v = human.segments((1.0, (0, 0)), (1.0, (speed, 0)), (1.5, (speed, 0)), (turn, (0, speed)),
                          (1.0, (0, speed)), (1.0, (0, 0)), (3.0, (0, 0)))
    return human.make_scenario(t, v, human_m=factor * np.asarray(human.TSUJI_M), human_d=factor * np.asarray(human.TSUJI_D),
                               human_k=factor * np.asarray(human.TSUJI_K), object_weight=mass * gravity)


_TURNING_LABEL = re.compile(r"(\d+(?:\.\d+)?)kg-x(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)(?:-turn(\d+(?:\.\d+)?)s)?")


def parse_turning(name: str) -> tuple[float, float, float, float] | None:
    """(mass kg, speed m/s, impedance factor, turn s) of 'turning:<mass>kg-x<factor>-<speed>[-turn<T>s]'
    (turning_label's form, any numbers > 0; the turn 1.5 s where not given), else None."""
    if not name.startswith(TURNING_PREFIX):
        return None
    m = _TURNING_LABEL.fullmatch(name[len(TURNING_PREFIX):])
    if m is None:
        return None
    mass, factor, speed = (float(x) for x in m.group(1, 2, 3))
    turn = float(m.group(4)) if m.group(4) else 1.5
    return (mass, speed, factor, turn) if min(mass, factor, speed, turn) > 0 else None


PAPER_HOLD_PREFIX = "paper-hold"  # 'paper-hold10s': the paper's walk with a hold of 10 s, not human.PAPER_HOLD
_PAPER_HOLD = re.compile(re.escape(PAPER_HOLD_PREFIX) + r"(\d+(?:\.\d+)?)s")


def parse_paper_hold(name: str) -> float | None:
    """The hold, s, of 'paper-hold<T>s' (T > 0), else None."""
    m = _PAPER_HOLD.fullmatch(name)
    return float(m.group(1)) if m and float(m.group(1)) > 0 else None


def named(name: str, gravity: float) -> human.Scenario:
    """A scenario of scenarios.names: a human.SCENARIOS name; 'paper-hold<T>s', the paper's walk
    with a hold of T s after the stop instead of human.PAPER_HOLD; or 'turning:<carry>', a
    turning_carry with its own partner and object (e.g. 'turning:2.0kg-x2.0-0.30', or
    'turning:2.2kg-x1.8-0.30-turn2s': 2.2 kg, 1.8 times Tsuji's impedance, 0.3 m/s, a 2 s turn)."""
    carry, hold = parse_turning(name), parse_paper_hold(name)
    if carry is not None:
        return turning_carry(*carry, gravity)
    return human.scenario(name) if hold is None else human.paper(hold)


def turning_carries(gravity: float) -> ScenarioSet:
    """TURNING_GRID's 18 carries through a 90-degree turn (an evaluation set: tune.evaluate's `turning`)."""
    return stack([turning_carry(*c, gravity) for c in TURNING_GRID], [turning_label(*c) for c in TURNING_GRID])


def held_out(seed: int = 1000, n_random: int = 8) -> SetSpec:
    """The evaluation set: the other trajectories, and humans and objects not trained on."""
    return SetSpec(names=("stop_and_go", "turn", "slow", "fast"), n_random=n_random, seed=seed,
                   impedance_sigma=0.4, mass_range=(0.5, 1.5))


__all__ = ["ScenarioSet", "SetSpec", "build", "check_spec", "held_out", "holds", "latin_hypercube", "length_buckets", "partner_range", "pad_knots",
           "named", "parse_turning", "random_trajectory", "randomised", "stack", "TURNING_GRID", "TURNING_PREFIX",
           "turning_carries", "turning_carry", "turning_label"]
