"""Sweep spaces: which Params fields vary, over what range and scale, by which design.

A space is a TOML file (or the default below):

    design = "sobol"        # grid | random | sobol | lhs
    rows = 1024             # ignored by grid (the product of the points)
    seed = 0
    base = "paper"          # the values of the fields not swept: "paper" or "table-iv"
    horizon = 9.33          # s simulated (optional; default: the longest scenario)

    [params.wheel_kp]
    low = 225.0
    high = 3600.0
    scale = "log"           # linear | log
    points = 5              # grid only (default 3)

    [controller]            # as the tuner's: twmm_jax.control.Design (the controller's static choices)
    manipulability = "det"  # det | sqrt: the reading of V in eq. (33)

    [scenarios]             # as the tuner's: twmm_jax.scenarios.SetSpec
    names = ["paper"]
    n_random = 0
    seed = 0

Unit-cube samples u come from scipy.stats.qmc (Sobol scrambled, Latin hypercube) or numpy's
uniform generator, and map to a value as low + u (high - low) (linear) or
exp(log low + u (log high - log low)) (log). Grid points are evenly spaced on the same scales.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import warnings
from typing import Any, NamedTuple

import numpy as np

from twmm_jax import scenarios as S
from twmm_jax.control import params as P

DESIGNS = ("grid", "random", "sobol", "lhs")
SCALES = ("linear", "log")
_TOP_KEYS = {"design", "rows", "seed", "base", "horizon", "params", "controller", "scenarios"}
_PARAM_KEYS = {"low", "high", "scale", "points"}
_SCENARIO_KEYS = set(S.SetSpec._fields)


class Axis(NamedTuple):
    """One swept field."""

    name: str
    low: float
    high: float
    scale: str = "linear"
    points: int = 3


class Space(NamedTuple):
    """A validated sweep space."""

    axes: tuple[Axis, ...]
    design: str = "sobol"
    rows: int = 1024
    seed: int = 0
    base: str = "paper"
    horizon: float | None = None
    scenarios: S.SetSpec = S.SetSpec()
    controller: dict = {}  # control.Design fields (a plain dict: the space hashes as JSON)


# Every tunable parameter (params.TUNABLE). The gains span x1/2 to x2 of the working
# (PAPER) values on a log scale; v_a walking speeds from 2 to 20 cm/s; alpha a switch 1/alpha wide
# from 33 mm/s to 0.3 mm/s.
# A term the working gains leave off spans its params.OFF_TERM_RANGES range.
_GAINS = tuple(n for n in P.TUNABLE if n not in ("v_a", "alpha"))


def _gain_axis(name: str) -> Axis:
    if name in P.OFF_TERM_RANGES:
        return Axis(name, *P.OFF_TERM_RANGES[name], "log")
    return Axis(name, getattr(P.PAPER, name) / 2, getattr(P.PAPER, name) * 2, "log")


def default_space(rows: int = 1024) -> Space:
    axes = [_gain_axis(n) for n in _GAINS]
    axes += [Axis("v_a", 0.02, 0.2, "linear"), Axis("alpha", 30.0, 3000.0, "log")]
    return Space(axes=tuple(axes), rows=rows, controller=controller_choices({}))


def from_dict(raw: dict[str, Any]) -> Space:
    """A Space from a parsed TOML mapping; every mistake is a one-line ValueError naming it."""
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise ValueError(f"unknown space key {unknown[0]!r}; known: {', '.join(sorted(_TOP_KEYS))}")
    design = raw.get("design", "sobol")
    if design not in DESIGNS:
        raise ValueError(f"unknown design {design!r}; known: {', '.join(DESIGNS)}")
    rows = raw.get("rows", 1024)
    if not isinstance(rows, int) or isinstance(rows, bool) or rows < 1:
        raise ValueError(f"rows must be a positive integer, got {rows!r}")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    base = raw.get("base", "paper")
    if base not in P.BASES:
        raise ValueError(f"unknown base {base!r}; known: {', '.join(P.BASES)}")
    horizon = raw.get("horizon")
    if horizon is not None and (not isinstance(horizon, (int, float)) or isinstance(horizon, bool)
                                or not 0 < horizon < math.inf):
        raise ValueError(f"horizon must be a positive, finite number of seconds, got {horizon!r}")
    params = raw.get("params", {})
    if not isinstance(params, dict) or not params:
        raise ValueError("the space names no [params.<field>] to sweep")
    axes = tuple(_axis(name, spec) for name, spec in params.items())
    return Space(axes=axes, design=design, rows=rows, seed=seed, base=base,
                 horizon=None if horizon is None else float(horizon), scenarios=scenario_spec(raw.get("scenarios", {})),
                 controller=controller_choices(raw.get("controller", {})))


def controller_choices(raw: dict[str, Any]) -> dict:
    """The [controller] table as control.Design fields, validated (every field filled in)."""
    from twmm_jax.control import controller as ctl

    if not isinstance(raw, dict):
        raise ValueError("[controller] must be a table")
    unknown = sorted(set(raw) - set(ctl.Design._fields))
    if unknown:
        raise ValueError(f"unknown controller key {unknown[0]!r}; known: {', '.join(ctl.Design._fields)}")
    return ctl.check_design(ctl.Design(**raw))._asdict()


def scenario_spec(raw: dict[str, Any]) -> S.SetSpec:
    """A validated SetSpec from a [scenarios] table."""
    if not isinstance(raw, dict):
        raise ValueError("[scenarios] must be a table")
    unknown = sorted(set(raw) - _SCENARIO_KEYS)
    if unknown:
        raise ValueError(f"unknown scenarios key {unknown[0]!r}; known: {', '.join(sorted(_SCENARIO_KEYS))}")
    spec = S.SetSpec(**{**S.SetSpec()._asdict(), **raw})
    spec = spec._replace(names=tuple(spec.names), mass_range=tuple(spec.mass_range))
    return S.check_spec(spec)


def _axis(name: str, spec: Any) -> Axis:
    if name not in P.FIELDS:
        raise ValueError(f"unknown parameter {name!r} in [params]; known: {', '.join(P.FIELDS)}")
    if not isinstance(spec, dict):
        raise ValueError(f"[params.{name}] must be a table with low, high and scale")
    unknown = sorted(set(spec) - _PARAM_KEYS)
    if unknown:
        raise ValueError(f"unknown key {unknown[0]!r} in [params.{name}]; known: {', '.join(sorted(_PARAM_KEYS))}")
    for key in ("low", "high"):
        if key not in spec:
            raise ValueError(f"[params.{name}] has no {key}")
        if not isinstance(spec[key], (int, float)) or not math.isfinite(spec[key]):
            raise ValueError(f"[params.{name}] {key} must be a finite number, got {spec[key]!r}")
    low, high = float(spec["low"]), float(spec["high"])
    scale = spec.get("scale", "linear")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r} for {name}; known: {', '.join(SCALES)}")
    if not low < high:
        raise ValueError(f"range of {name} is empty or inverted: low {low:g} >= high {high:g}")
    if scale == "log" and low <= 0:
        raise ValueError(f"log range of {name} must be positive, got [{low:g}, {high:g}] (through or below zero)")
    lo, hi = P.BOUNDS[name]
    if low < lo or high > hi:
        raise ValueError(f"range of {name} [{low:g}, {high:g}] leaves its bounds [{lo:g}, {hi:g}]")
    points = spec.get("points", 3)
    if not isinstance(points, int) or points < 1:
        raise ValueError(f"points of {name} must be a positive integer, got {points!r}")
    return Axis(name, low, high, scale, points)


def to_dict(space: Space) -> dict[str, Any]:
    """The resolved space as plain TOML/JSON data (every default filled in)."""
    out: dict[str, Any] = {"design": space.design, "rows": n_rows(space), "seed": space.seed, "base": space.base}
    if space.horizon is not None:
        out["horizon"] = space.horizon
    out["params"] = {a.name: {"low": a.low, "high": a.high, "scale": a.scale, **({"points": a.points} if space.design == "grid" else {})}
                     for a in space.axes}
    sc = space.scenarios
    out["scenarios"] = {"names": list(sc.names), "n_random": sc.n_random, "seed": sc.seed,
                        "impedance_sigma": sc.impedance_sigma, "mass_range": list(sc.mass_range)}
    out["controller"] = controller_choices(dict(space.controller))
    return out


def sweep_id(space: Space) -> str:
    """A short hash of the resolved space: equal ids, equal rows."""
    return hashlib.sha256(json.dumps(to_dict(space), sort_keys=True).encode()).hexdigest()[:12]


def n_rows(space: Space) -> int:
    if space.design == "grid":
        return int(np.prod([a.points for a in space.axes]))
    return space.rows


def unit_samples(space: Space) -> np.ndarray:
    """(rows, d) points of the design in the unit cube."""
    d = len(space.axes)
    if space.design == "grid":
        grids = [np.linspace(0.0, 1.0, a.points) if a.points > 1 else np.array([0.5]) for a in space.axes]
        return np.array(list(itertools.product(*grids)), dtype=float).reshape(-1, d)
    if space.design == "random":
        return np.random.default_rng(space.seed).uniform(size=(space.rows, d))
    from scipy.stats import qmc

    if space.design == "sobol":
        with warnings.catch_warnings():  # balance properties need a power of two; any count is valid
            warnings.simplefilter("ignore", UserWarning)
            return qmc.Sobol(d, scramble=True, seed=space.seed).random(space.rows)
    return qmc.LatinHypercube(d, seed=space.seed).random(space.rows)


def values(space: Space) -> dict[str, np.ndarray]:
    """{field: (rows,) values} of the design, on each axis's scale."""
    u = unit_samples(space)
    out = {}
    for j, a in enumerate(space.axes):
        if a.scale == "log":
            out[a.name] = np.exp(np.log(a.low) + u[:, j] * (np.log(a.high) - np.log(a.low)))
        else:
            out[a.name] = a.low + u[:, j] * (a.high - a.low)
        out[a.name] = np.clip(out[a.name], a.low, a.high)  # exp(log) may round past an end
    return out


__all__ = ["Axis", "DESIGNS", "SCALES", "Space", "default_space", "from_dict", "n_rows", "scenario_spec", "sweep_id",
           "to_dict", "unit_samples", "values"]
