"""The tuner's configuration: defaults, a TOML file, flags over it, and validation before any
compilation (every mistake a one-line ValueError naming the key or value).

    [tune]
    method = "gradient"          # gradient | cmaes | random | hybrid (CMA-ES + windowed gradient steps)
    params = ["wheel_kp", ...]   # what is tuned (default: Table IV's gains, v_a and alpha)
    base = "paper"               # the untuned fields and the start: "paper" or "table-iv"
    optimizer = "adam"           # any of OPTIMIZERS, wrapped in global-norm clipping
    learning_rate = 0.05         # in the transformed (unbounded) coordinates
    schedule = "cosine"          # constant | cosine (warm-up, then cosine decay)
    clip_norm = 1.0
    iterations = 40
    starts = 8                   # population of independent starts (vmapped)
    start_spread = 0.3           # their spread around the start, in transformed coordinates
    seed = 0
    horizon = 0.0                # s trained on; 0: the scenarios' whole length (tune.evaluate judges on the whole)
    figure_horizon = 0.0         # s of the paper's scenario in paper_vs_tuned.png; 0: the whole scenario
    precision = "float32"
    checkpoint_every = 1
    budget = 0                   # cmaes / random: rollouts; 0: the gradient run's (iterations x starts x scenarios)
    popsize = 0                  # cmaes / random: candidates per iteration; 0: CMA-ES's default 4 + 3 ln d
    covariance = "full"          # cmaes / hybrid: full | diagonal (sep-CMA-ES: faster to learn in a short search)
    polish = 0                   # cmaes: compass steps from CMA-ES's best after its generations (2 x params candidates each, in the budget)
    polish_step = 0.5            # cmaes: the compass step's first size, in transformed coordinates (halved where no move helps)
    engine = "auto"              # forward rollouts (cmaes, random, evaluation): mjx | c | auto (c on a CPU)
    gradient_mode = "reverse"    # reverse | forward (the gradient always runs on MJX)
    truncate_every = 0           # stop gradients through the state every N trace rows (0: never)
    deterministic = false        # XLA's deterministic GPU kernels: the same run gives the same bits (cost: docs/gpu.md)
    streams = 1                  # cmaes / random on a CPU: processes a generation's rollouts run in at once
    window = 1.0                 # hybrid: s of each window of the windowed gradient (twmm_jax.windows)
    refine_steps = 1             # hybrid: optimiser steps along it on each generation's best candidate
    step_multiples = [1.0]       # hybrid: the candidates it injects, at these multiples of the steps' move (a line)
    window_outlier = 0.0         # hybrid: drop windows whose gradient norm passes this many times the kept ones' median (0: none)
    time_limit = 0.0             # s of search (the history's elapsed_s): the run ends after the iteration that passes it; 0: none

    [bounds]                     # per tuned parameter, [low, high] (default: DEFAULT_BOUNDS)
    wheel_kp = [90.0, 9000.0]

    [weights]                    # cost.LossWeights fields
    burden = 1.0

    [controller]                 # twmm_jax.control.Design: the controller's static choices
    manipulability = "det"       # det | sqrt: the reading of V in eq. (33)
    saturation = "balance_first" # balance_first | per_joint
    turn_limit = "auto"          # auto | inf | rad/s^2: the bound on eq. (34)'s phi''_ref (auto: 20 on unlimited wheels)
    rtob_gravity = "upright"     # upright | roll: the gravity in the RTOB's model (roll: the body rolled by the IMU's roll)
    torque_limit = "rated"       # rated | plant: the torques the controller saturates at (plant: none on the ideal robot)
    yaw_following = "always"     # always | moving: the yaw following after the stop too, or only while the object moves ((1 + k) / 2)

    [scenarios]                  # twmm_jax.scenarios.SetSpec fields: what is trained on
    names = ["paper"]
    n_random = 15

    [evaluate]                   # the held-out set of tune.evaluate (SetSpec fields)
    names = ["stop_and_go", "turn", "slow", "fast"]
    n_random = 8
"""
from __future__ import annotations

import math
from typing import Any

from tune import transform as T
from twmm_jax import cost
from twmm_jax import engine as E
from twmm_jax import grad as G
from twmm_jax import scenarios as S
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P

METHODS = ("gradient", "cmaes", "random", "hybrid")
OPTIMIZERS = ("adam", "adamw", "adabelief", "lion", "rmsprop", "sgd", "nadam", "lamb")
SCHEDULES = ("constant", "cosine")
COVARIANCES = ("full", "diagonal")  # CMA-ES's covariance matrix: pycma's full one, or only its diagonal (CMA_diagonal)
DEFAULT_PARAMS = P.DEFAULT_TUNED  # every tunable gain (params.py says why)


def _default_bounds(name: str) -> tuple[float, float]:
    """A decade either side of the working value for gains (inside Params' bounds); v_a from 1 to
    30 cm/s (walking speeds), alpha from 10 to 3000 s/m (a switch 10 cm/s to 0.3 mm/s wide)."""
    if name == "v_a":
        return (0.01, 0.3)
    if name == "alpha":
        return (10.0, 3000.0)
    if name in P.OFF_TERM_RANGES:  # off in the working gains: no working value to span a decade about
        return P.OFF_TERM_RANGES[name]
    lo, hi = P.BOUNDS[name]
    v = float(getattr(P.PAPER, name))
    return (max(v / 10, lo, 1e-6), min(v * 10, hi))


DEFAULT_BOUNDS = {n: _default_bounds(n) for n in P.FIELDS}

TUNE_DEFAULTS: dict[str, Any] = {
    "method": "gradient", "params": list(DEFAULT_PARAMS), "base": "paper", "optimizer": "adam",
    "learning_rate": 0.05, "schedule": "cosine", "clip_norm": 1.0, "iterations": 40, "starts": 8,
    "start_spread": 0.3, "seed": 0, "horizon": 0.0, "figure_horizon": 0.0, "precision": "float32", "checkpoint_every": 1, "budget": 0, "popsize": 0,
    "engine": "auto", "gradient_mode": "reverse", "truncate_every": 0,
    "deterministic": False, "streams": 1, "window": 1.0, "refine_steps": 1, "step_multiples": [1.0],
    "window_outlier": 0.0,
    "time_limit": 0.0, "covariance": "full", "polish": 0, "polish_step": 0.5,
}
# Training partners drawn over the range a user meets (scenarios.partner_range's corners: impedance
# x0.5 to x2 is +-1.5 sigma at sigma 0.45; objects 0.5 to 2.5 kg).
PARTNERS = {"impedance_sigma": 0.45, "mass_range": [0.5, 2.5]}
# The CPU's size: CMA-ES (diagonal) on MuJoCo's C engine, 13 generations of 24 candidates (twice CMA-ES's own
# population), on the paper's walk with a 10 s hold after the stop (scenarios.named's
# 'paper-hold10s'), two brisk turning carries with heavy objects and stiff partners, and six
# randomised partners, each carrying its own drawn trajectory (scenarios.random_trajectory: creeps
# to 0.45 m/s carries, half of them turning), each scenario's force saving weighed alike (the
# relative burden in place of the absolute one); judged by tune.evaluate on the paper's whole
# scenario (its 45 s hold), the held-out set, the partner range and its turning carries. Why
# (docs/tuning.md, "The CPU default" and "Seeds"):
# - every training scenario about 15 s long: the paper's whole 50 s, stepped by its candidates
#   alone for 35 s after the others stopped, cost half of a generation. With its hold cut to 10 s
#   (still long enough to price the reconfiguration after the stop) a generation costs about half.
# - 24 candidates, not 12: at 12 (18 generations) two seeds of four stalled at their fourth
#   generation, most candidates falling somewhere (seeds 0 to 3 saved 50, 84, 21 and 96 % on the
#   paper's whole scenario, +27 to -73 % held out); a generation of 216 rollouts costs less per
#   robot than one of 108, so the 15 minutes hold 2,808 rollouts instead of 1,944.
# - the relative burden (cost.relative_burden, weight 2: about the absolute term's weight at the
#   working gains on this set): with the absolute one the loud scenarios (the turning carries, 17 to
#   23 N RMS) decided the search and at 24 candidates two seeds of four fell, in a turn and in a
#   partner carry; with it none of four falls anywhere, and in every group the worst seed does
#   better than the 12-candidate default's worst (docs/tune_cpu_rel24).
# - CMA-ES with a diagonal covariance (sep-CMA-ES, pycma's CMA_diagonal): pycma learns it at 0.039
#   (rank one) and 0.146 (rank mu) a generation for 17 parameters and 24 candidates, a full one at
#   0.006 and 0.029, which 13 generations barely move. Over seeds 0 to 3 the worst seed saves 77 % (full: 67 %) on the paper's scenario,
#   38 % (24 %) held out, 43 % (30 %) through the turning carries and every seed reconfigures (full:
#   three), at a worse partner range (worst +8 %, full -12 %) (docs/tune_cpu_sep).
# - the drawn partners, not the paper's walk for all: tuned on the walk, gains fell in the partner
#   range's fast 2.5 kg carry and a held-out 0.5 m/s one, which no walk asks for.
# - the two turning carries (off the grid tune.evaluate judges): heavy objects, stiff partners and
#   brisk turns are where gain sets fall, and six drawn partners meet them only by chance.
# MJX's gradient on this CPU runs at ~1 % of the C engine's speed.
# Both sizes' searches price the balance deviation 2.5x harder than LossWeights' 0.05 rad and guard
# it (cost.LossWeights.guard): each training scenario's deviation is held under the base gains'
# own, 10 % over it costing 3.2, about a whole force saving on the paper's scenario. Without them
# the searches bought force with balance (twice the working gains' deviation at 0.05 rad; a limit
# cycle in k through the hold at 0.02 rad without the guard).
SEARCH_WEIGHTS = {"balance_scale": 0.02, "guard": 30.0}
CPU_WEIGHTS = {**SEARCH_WEIGHTS, "burden": 0.0, "relative_burden": 2.0}
CPU_PARTNERS, CPU_GENERATIONS = 6, 13


def cmaes_popsize(d: int) -> int:
    """CMA-ES's own population for d parameters, 4 + 3 ln d (tune.popsize 0)."""
    return 4 + int(3 * math.log(d))


def rollout_budget(t: dict[str, Any], n_scenarios: int) -> int:
    """The black-box methods' rollouts: tune.budget, or (0) the gradient run's iterations x starts x scenarios."""
    return t["budget"] or t["iterations"] * t["starts"] * n_scenarios


def polish_rollouts(t: dict[str, Any], d: int, n_scenarios: int) -> int:
    """The rollouts of cmaes' tune.polish compass steps (2 d candidates on every scenario each)."""
    return t["polish"] * 2 * d * n_scenarios


CPU_POPSIZE = 2 * cmaes_popsize(len(DEFAULT_PARAMS))  # 24 for the 17 default parameters
CPU_NAMES = ["paper-hold10s", "turning:2.2kg-x1.8-0.30-turn2s", "turning:1.8kg-x2.0-0.35"]
CPU_SIZE = {"tune": {"method": "cmaes", "horizon": 0.0, "precision": "float64", "popsize": CPU_POPSIZE,
                     "budget": CPU_GENERATIONS * CPU_POPSIZE * (len(CPU_NAMES) + CPU_PARTNERS), "start_spread": 0.5,
                     "covariance": "diagonal"},
            "weights": CPU_WEIGHTS,
            "scenarios": {"names": CPU_NAMES, "n_random": CPU_PARTNERS, "trajectories": "random", **PARTNERS},
            "evaluate": {"n_random": 2}}
# A GPU takes the full size: CMA-ES on MJX over the paper's whole scenario and 15 partners, 256
# candidates a generation (4,096 rollouts in one batch: 66 s a generation on one H200), 6 generations.
# The gradient over the whole scenario costs ~5 ms a step in sequence whatever the batch (over 4 h
# for 60 iterations: docs/gpu.md); a larger population is nearly free.
GPU_PARTNERS, GPU_POPSIZE, GPU_GENERATIONS = 15, 256, 6
GPU_SIZE = {"tune": {"method": "cmaes", "popsize": GPU_POPSIZE,
                     "budget": GPU_GENERATIONS * GPU_POPSIZE * (1 + GPU_PARTNERS)},  # rollouts: the paper's + partners
            "weights": SEARCH_WEIGHTS,
            "scenarios": {"names": ["paper"], "n_random": GPU_PARTNERS, **PARTNERS},
            "evaluate": {"n_random": 8}}
SECTIONS = ("tune", "bounds", "weights", "controller", "scenarios", "evaluate")


def defaults(gpu: bool) -> dict[str, Any]:
    """The resolved default configuration for a GPU or a CPU run."""
    size = GPU_SIZE if gpu else CPU_SIZE
    held = S.held_out()
    return {
        "tune": {**TUNE_DEFAULTS, **size["tune"]},
        "bounds": {},
        "weights": {**cost.LossWeights()._asdict(), **size.get("weights", {})},
        "controller": ctl.Design()._asdict(),
        "scenarios": {**S.SetSpec()._asdict(), **size["scenarios"]},
        "evaluate": {**held._asdict(), **size["evaluate"]},
    }


def library_defaults() -> dict[str, Any]:
    """Every key at its library default, without a size's overlay (CPU_SIZE, GPU_SIZE)."""
    return {"tune": dict(TUNE_DEFAULTS), "bounds": {}, "weights": cost.LossWeights()._asdict(),
            "controller": ctl.Design()._asdict(), "scenarios": S.SetSpec()._asdict(), "evaluate": S.held_out()._asdict()}


def saved(raw: dict[str, Any]) -> dict[str, Any]:
    """A configuration an earlier run wrote (config.toml, compare.toml), resolved. A key it lacks
    was added to the project after it was written and takes its library default, which keeps the
    behaviour from before the key existed (weights.guard 0: no balance guard; tune.streams 1), not
    the size's current default: a resumed or re-judged run is the run it was."""
    return resolve(merge(library_defaults(), raw))


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """base with override's sections laid over it; unknown sections or keys are errors."""
    out = {k: dict(v) for k, v in base.items()}
    for section, values in override.items():
        if section not in SECTIONS:
            raise ValueError(f"unknown config section [{section}]; known: {', '.join(SECTIONS)}")
        if not isinstance(values, dict):
            raise ValueError(f"config section [{section}] must be a table")
        for key, value in values.items():
            if section != "bounds" and key not in out[section]:
                raise ValueError(f"unknown config key {section}.{key}; known: {', '.join(out[section])}")
            out[section][key] = value
    return out


def resolve(cfg: dict[str, Any]) -> dict[str, Any]:
    """Validate a merged configuration and fill the bounds of every tuned parameter."""
    t = cfg["tune"]
    if t["method"] not in METHODS:
        raise ValueError(f"unknown method {t['method']!r}; known: {', '.join(METHODS)}")
    if t["optimizer"] not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {t['optimizer']!r}; known: {', '.join(OPTIMIZERS)}")
    if t["schedule"] not in SCHEDULES:
        raise ValueError(f"unknown schedule {t['schedule']!r}; known: {', '.join(SCHEDULES)}")
    if t["covariance"] not in COVARIANCES:
        raise ValueError(f"unknown covariance {t['covariance']!r}; known: {', '.join(COVARIANCES)}")
    if t["base"] not in P.BASES:
        raise ValueError(f"unknown base {t['base']!r}; known: {', '.join(P.BASES)}")
    if t["engine"] not in ("auto",) + E.ENGINES:
        raise ValueError(f"unknown engine {t['engine']!r}; known: auto, {', '.join(E.ENGINES)}")
    if t["gradient_mode"] not in G.MODES:
        raise ValueError(f"unknown gradient_mode {t['gradient_mode']!r}; known: {', '.join(G.MODES)}")
    ctl.check_design(ctl.Design(**cfg["controller"]))
    if t["precision"] not in ("float32", "float64"):
        raise ValueError(f"tune.precision must be float32 or float64, got {t['precision']!r}")
    _number(t, "learning_rate", positive=True)
    _number(t, "clip_norm", positive=True)
    _number(t, "start_spread", positive=False)
    _number(t, "horizon", positive=False)
    _number(t, "figure_horizon", positive=False)
    _number(t, "window", positive=True)
    _number(t, "window_outlier", positive=False)
    _number(t, "time_limit", positive=False)
    _number(t, "polish_step", positive=True)
    for key in ("iterations", "starts", "checkpoint_every", "streams", "refine_steps"):
        if not isinstance(t[key], int) or isinstance(t[key], bool) or t[key] < 1:
            raise ValueError(f"tune.{key} must be a positive integer, got {t[key]!r}")
    if not isinstance(t["deterministic"], bool):
        raise ValueError(f"tune.deterministic must be true or false, got {t['deterministic']!r}")
    for key in ("seed", "budget", "popsize", "truncate_every", "polish"):
        if not isinstance(t[key], int) or isinstance(t[key], bool) or t[key] < 0:
            raise ValueError(f"tune.{key} must be a non-negative integer, got {t[key]!r}")
    if t["streams"] > 1 and t["method"] == "gradient":
        raise ValueError(f"tune.streams = {t['streams']} splits the forward rollouts of cmaes and random; "
                         f"the gradient method runs one process: leave it 1")
    if t["popsize"] == 1 and t["method"] in ("cmaes", "hybrid"):
        raise ValueError(f"tune.popsize must be at least 2 for {t['method']} (it ranks candidates), got 1")
    m = t["step_multiples"]
    if isinstance(m, (int, float)) and not isinstance(m, bool):
        m = [m]
    if (not isinstance(m, (list, tuple)) or not m or len(set(m)) != len(m)
            or any(not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0 for v in m)):
        raise ValueError(f"tune.step_multiples must be distinct positive numbers (1: the step itself), got {t['step_multiples']!r}")
    if t["method"] == "hybrid" and t["popsize"] and len(m) >= t["popsize"]:
        raise ValueError(f"tune.step_multiples injects {len(m)} candidates into generations of tune.popsize = "
                         f"{t['popsize']}: give fewer multiples than candidates")
    t["step_multiples"] = [float(v) for v in m]
    names = t["params"]
    if isinstance(names, str):
        names = [n for n in names.split(",") if n]
    if not names:
        raise ValueError("tune.params is empty: name at least one parameter to tune")
    for n in names:
        if n not in P.FIELDS:
            raise ValueError(f"unknown parameter {n!r} in tune.params; known: {', '.join(P.FIELDS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"tune.params names {next(n for n in names if names.count(n) > 1)!r} twice")
    t["params"] = list(names)
    if t["polish"] and t["method"] != "cmaes":
        raise ValueError(f"tune.polish = {t['polish']} takes compass steps after CMA-ES; method {t['method']!r} "
                         f"has none: leave it 0")
    for n in cfg["bounds"]:
        if n not in P.FIELDS:
            raise ValueError(f"unknown parameter {n!r} in [bounds]; known: {', '.join(P.FIELDS)}")
        if n not in names:
            raise ValueError(f"bounds.{n} is set but {n} is not tuned; add it to tune.params or drop the bound")
    bounds = {}
    base = P.BASES[t["base"]]
    for n in names:
        b = cfg["bounds"].get(n, DEFAULT_BOUNDS[n])
        if not (isinstance(b, (list, tuple)) and len(b) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in b)):
            raise ValueError(f"bounds.{n} must be [low, high], got {b!r}")
        lo, hi = float(b[0]), float(b[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
            raise ValueError(f"bounds.{n} = [{lo:g}, {hi:g}] is empty or inverted")
        if lo <= 0:
            raise ValueError(f"bounds.{n} low must be > 0 (tuned on a log scale), got {lo:g}")
        plo, phi = P.BOUNDS[n]
        if lo < plo or hi > phi:
            raise ValueError(f"bounds.{n} = [{lo:g}, {hi:g}] leaves the parameter's range [{plo:g}, {phi:g}]")
        start = float(getattr(base, n))
        if not lo < float(T.start_theta(start, lo, hi)) < hi:  # a term the base leaves off (0) starts at the middle
            raise ValueError(f"bounds.{n} = [{lo:g}, {hi:g}] does not hold the start value {start:g} (base {t['base']})")
        bounds[n] = [lo, hi]
    cfg["bounds"] = bounds
    for key, value in cfg["weights"].items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
            raise ValueError(f"weights.{key} must be a finite number >= 0, got {value!r}")
    for section in ("scenarios", "evaluate"):
        spec = S.SetSpec(**cfg[section])
        spec = spec._replace(names=tuple(spec.names), mass_range=tuple(spec.mass_range))
        try:
            S.check_spec(spec)
        except ValueError as e:
            raise ValueError(str(e).replace("scenarios.", f"{section}.")) from None
        cfg[section] = {**spec._asdict(), "names": list(spec.names), "mass_range": list(spec.mass_range)}
    if t["polish"]:
        n_sc = len(cfg["scenarios"]["names"]) + cfg["scenarios"]["n_random"]
        budget, polish = rollout_budget(t, n_sc), polish_rollouts(t, len(names), n_sc)
        lam = t["popsize"] or cmaes_popsize(len(names))
        if budget - polish < lam * n_sc:
            raise ValueError(f"tune.polish = {t['polish']} takes {polish} of the budget's "
                             f"{budget} rollouts ({2 * len(names)} candidates x {n_sc} scenarios a step), leaving "
                             f"CMA-ES no generation of {lam} candidates: raise tune.budget or lower tune.polish")
    return cfg


def _number(t: dict, key: str, positive: bool) -> None:
    v = t[key]
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"tune.{key} must be a {'positive' if positive else 'non-negative'} number, got {v!r}")


def set_spec(section: dict[str, Any]) -> S.SetSpec:
    return S.SetSpec(**{**section, "names": tuple(section["names"]), "mass_range": tuple(section["mass_range"])})


__all__ = ["DEFAULT_BOUNDS", "DEFAULT_PARAMS", "METHODS", "OPTIMIZERS", "SCHEDULES", "defaults", "library_defaults",
           "merge", "polish_rollouts", "resolve", "rollout_budget", "saved", "set_spec"]
