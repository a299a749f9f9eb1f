"""control/params.py: defaults, bounds and validation."""
import math

import numpy as np
import pytest

from twmm_jax.control import params as P

TABLE_IV = {"posture_kp": 900.0, "posture_kv": 60.0, "wheel_kp": 900.0, "wheel_kv": 60.0, "config_kp": 1.0e6,
            "config_kv": 90.0, "g_dob": 30.0, "g_rob": 100.0, "alpha": 300.0, "v_a": 0.06, "imp_m": 1.0,
            "imp_d": 20.0, "imp_k": 100.0}


def test_defaults_are_table_iv():
    for name, value in TABLE_IV.items():
        assert getattr(P.TABLE_IV, name) == value, name
    changed = [n for n in P.FIELDS if getattr(P.PAPER, n) != getattr(P.TABLE_IV, n)]
    assert changed == ["config_kp", "config_kv"]  # the configuration pair of eq. (34) only


def test_defaults_validate():
    P.validate(P.TABLE_IV)
    P.validate(P.PAPER)
    P.validate(P.stack([P.PAPER, P.TABLE_IV]))


@pytest.mark.parametrize("name", P.FIELDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0, 1e12])
def test_validation_names_the_field(name, bad):
    with pytest.raises(ValueError) as e:
        P.validate(P.PAPER._replace(**{name: bad}))
    assert name in str(e.value) and "\n" not in str(e.value)


def test_validation_of_a_batch_finds_the_bad_row():
    batch = P.stack([P.PAPER, P.PAPER._replace(wheel_kp=-5.0)])
    with pytest.raises(ValueError, match="wheel_kp"):
        P.validate(batch)


def test_from_dict_rejects_unknown_keys():
    assert P.from_dict({"alpha": 50.0}).alpha == 50.0
    with pytest.raises(ValueError, match="'alpah'"):
        P.from_dict({"alpah": 50.0})


def test_batch_size_checks_lengths():
    b = P.stack([P.PAPER] * 3)
    assert P.batch_size(b) == 3
    bad = b._replace(alpha=np.ones(2))
    with pytest.raises(ValueError, match="alpha"):
        P.batch_size(bad)
