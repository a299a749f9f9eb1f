"""Every tunable number of the controller, with Table IV's values as defaults, and their bounds."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Params(NamedTuple):
    """Controller parameters (a pytree; each leaf may be batched). Defaults: Table IV."""

    posture_kp: float = 900.0  # 1/s^2, posture control of the 3rd link, eq. (23)
    posture_kv: float = 60.0  # 1/s, eq. (23)
    wheel_kp: float = 900.0  # 1/s^2, body stabilisation Kp_(r,l), eq. (38)
    wheel_kv: float = 60.0  # 1/s, Kv_(r,l), eq. (38)
    config_kp: float = 1.0e6  # rad/s^2 per unit of dV/dq5 (1/(s^2 m^4) with V = det, eq. 33), K_p^phi, eq. (34)
    config_kv: float = 90.0  # 1/s, K_v^phi, eq. (34)
    g_dob: float = 30.0  # rad/s, disturbance observer cut-off
    g_rob: float = 100.0  # rad/s, reaction torque observer cut-off
    alpha: float = 300.0  # s/m, steepness of the switching function, eq. (35)
    v_a: float = 0.06  # m/s, threshold velocity, eq. (35)
    imp_m: float = 1.0  # kg, target impedance Me, eq. (21)
    imp_d: float = 20.0  # N s/m, De, eq. (21)
    imp_k: float = 100.0  # N/m, Ke, eq. (21)
    # Not in the paper (Fig. 9 leaves open how the platform follows the human translationally):
    # the platform is an admittance driven by the RTOB's human force along the heading,
    # follow_m a_p = F_hum,x - follow_d v_p, reached by leaning the body (q0_cmd of eq. 38).
    follow_m: float = 10.0  # kg
    follow_d: float = 10.0  # N s/m
    # and, where on, in yaw: phi'' of eq. (34) gains follow_yaw (x_3rd x F_hum)_z, the platform turning
    # toward the human's lateral pull like a body of yaw inertia 1 / follow_yaw (base.yaw_following).
    # 0: off, the paper's controller (Table IV and the working gains); the tuner may turn it on.
    follow_yaw: float = 0.0  # 1/(kg m^2)
    # The load (object and human, RTOB) enters the body row g'_0 of eq. (38) through this low-pass:
    # unfiltered, the arm's inertial reaction to the wheels closes a fast loop that diverges.
    load_bandwidth: float = 5.0  # rad/s
    q0_weight: float = 1.0e4  # weight of the passive q0 in W of eq. (8) (the arm joints weigh 1)


TABLE_IV = Params()  # the paper's Table IV, as printed
# The working gains: Table IV with the configuration pair of eq. (34) lowered, the one change this
# model needs (docs/fidelity.md; `python -m twmm_jax.paper_table` shows each
# reading and limit). With Table IV's K_p^phi = 1e6 (V = det(J' J'^T)) the reconfiguration after the
# stop turns the platform at the wheels' torque limit; the turn drags the object past v_a, k flips
# back to +1 and the platform chatters between the two configurations with the human's force near
# 100 N. K_p^phi = 1e4 with K_v^phi = 60 turns it slowly enough that k stays at -1: the platform
# reaches the hard-to-move configuration and settles (about 40 s after the stop).
PAPER = TABLE_IV._replace(config_kp=1.0e4, config_kv=60.0)

# Every tunable gain: Table IV's gains, v_a and alpha (the paper's open problem) and the three gains
# this model adds where the paper is silent (the following law and the load filter). The sweeps'
# default space; each has a gradient checked against central differences (tests/test_grad.py).
# Left out: q0_weight, not a gain but the weight that keeps the passive pendulum joint out of the
# arm's redundancy resolution (eq. 8); any value >= 1e4 is effectively infinite.
TUNABLE = ("posture_kp", "posture_kv", "wheel_kp", "wheel_kv", "config_kp", "config_kv", "g_dob", "g_rob",
           "imp_m", "imp_d", "imp_k", "v_a", "alpha", "follow_m", "follow_d", "follow_yaw", "load_bandwidth")
# The tuner's default set: every tunable gain. `python -m tune.sensitivity` (each gain /3 and x3 on
# the default run's training set) shows posture_kp/kv, g_dob, g_rob and imp_m moving the loss by
# under 4 % and the wheel gains setting the balance, but the default runs that left them out did
# worse on the held-out set (docs/tuning.md, "Which parameters are tuned"), so the default keeps them all.
DEFAULT_TUNED = TUNABLE

# Where the working gains leave a term off (0), the range a search or a sweep spans instead of a
# decade about the working value: follow_yaw from a yaw inertia of 10 kg m^2 to one of 0.01 kg m^2
# (the robot's own about its axle, from the MJCF, lies between); a search starts at its geometric
# middle (tune.transform.start_theta). docs/tuning.md, "The yaw following".
OFF_TERM_RANGES: dict[str, tuple[float, float]] = {"follow_yaw": (0.1, 100.0)}

# The named starting points: the untuned fields of a tuning run or a sweep, by name.
BASES = {"paper": PAPER, "table-iv": TABLE_IV}

# Tuning bounds: (low, high) for each field, inclusive. Gains are positive; v_a and alpha stay in
# physical ranges (walking speeds; a switch that takes 1 mm/s to 1 m/s to turn over).
BOUNDS: dict[str, tuple[float, float]] = {
    "posture_kp": (1.0, 1.0e5),
    "posture_kv": (0.1, 1.0e3),
    "wheel_kp": (1.0, 1.0e5),
    "wheel_kv": (0.1, 1.0e3),
    "config_kp": (0.0, 1.0e8),
    "config_kv": (0.1, 1.0e3),
    "g_dob": (1.0, 500.0),
    "g_rob": (1.0, 500.0),
    "alpha": (1.0, 1.0e4),
    "v_a": (0.001, 1.0),
    "imp_m": (0.05, 50.0),
    "imp_d": (0.1, 1.0e3),
    "imp_k": (0.0, 1.0e4),
    "follow_m": (0.5, 500.0),
    "follow_d": (0.0, 1.0e3),
    "follow_yaw": (0.0, 1.0e3),
    "load_bandwidth": (0.01, 500.0),
    "q0_weight": (1.0, 1.0e8),
}
assert set(BOUNDS) == set(Params._fields)

FIELDS = Params._fields


def validate(params: Params) -> Params:
    """Check every field for NaN, inf and its bounds; raise a one-line ValueError naming the field.

    Works on concrete (not traced) values, scalar or batched; call it before compiling.
    """
    for name in FIELDS:
        value = getattr(params, name)
        if isinstance(value, jax.core.Tracer):
            raise TypeError(f"validate needs concrete values, got a traced {name}")
        arr = np.asarray(value, dtype=float)
        lo, hi = BOUNDS[name]
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"Params.{name} is not finite: {_show(arr)}")
        if np.any(arr < lo) or np.any(arr > hi):
            bad = arr[(arr < lo) | (arr > hi)].ravel()[0]
            raise ValueError(f"Params.{name} = {bad:g} is out of its range [{lo:g}, {hi:g}]")
    return params


def _show(arr: np.ndarray) -> str:
    """A short text of the first non-finite value."""
    return str(arr[~np.isfinite(arr)].ravel()[0])


def from_dict(values: dict, base: Params = PAPER) -> Params:
    """Params from a {field: value} mapping over `base`; an unknown key is an error naming it."""
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise ValueError(f"unknown parameter {unknown[0]!r}; known: {', '.join(FIELDS)}")
    return base._replace(**values)


def as_arrays(params: Params, dtype=None) -> Params:
    """Every field as a JAX array (float dtype by default)."""
    dtype = dtype or jnp.result_type(float)
    return jax.tree.map(lambda v: jnp.asarray(v, dtype), params)


def stack(items: list[Params]) -> Params:
    """A batch of Params (leading axis) from a list."""
    return jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x, jnp.result_type(float)) for x in v]), *items)


def batch_size(params: Params) -> int:
    """Leading size of a batched Params; a one-line error when fields disagree."""
    sizes = {name: np.shape(getattr(params, name)) for name in FIELDS}
    lead = {name: s[0] if s else None for name, s in sizes.items()}
    values = {v for v in lead.values()}
    if len(values) != 1 or None in values:
        first = next(iter(lead.values()))
        bad = next(n for n, v in lead.items() if v != first)
        raise ValueError(f"Params batch: field {bad} has leading size {lead[bad]}, others {first}")
    return int(values.pop())


__all__ = ["BASES", "DEFAULT_TUNED", "OFF_TERM_RANGES", "TUNABLE", "Params", "PAPER", "TABLE_IV", "BOUNDS", "FIELDS", "validate", "from_dict", "as_arrays", "stack", "batch_size"]
