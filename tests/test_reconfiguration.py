"""twmm_jax/reconfiguration.py: the yaw following against eq. (34)'s turn after the stop (C engine)."""
import math

import pytest

from twmm_jax import reconfiguration as R
from twmm_jax.after_stop import gain_sets
from twmm_jax.control import params as P

HELD = "docs/tune_cpu_chold10/seed1"  # a searched gain set whose V stays put after the stop (docs/tuning.md)


def test_the_ratio_is_follow_yaw_over_the_configuration_pull_at_rest():
    p = P.PAPER._replace(follow_yaw=12.0, config_kp=4000.0, alpha=20.0, v_a=0.08)
    assert R.k_at_rest(p) == pytest.approx(-math.tanh(0.8), rel=1e-12)  # eq. (35) at v = 0: tanh(-alpha v_a / 2)
    assert R.rest_ratio(p) == pytest.approx(12.0 / (math.tanh(0.8) * 4000.0), rel=1e-12)
    assert R.rest_ratio(P.PAPER) == 0.0  # the working gains: no yaw following


@pytest.mark.slow  # two controllers compiled and 15 s of the walk each: about a minute (the fast tier's budget)
def test_gated_following_lets_the_platform_turn_where_it_held_it(robot):
    """Those gains end the walk's 10 s hold with V near where it was while moving when the following
    acts always (0.73; still 0.73 after the paper's 45 s), and with the platform turning, V
    falling, when it acts only while moving (0.65 there; 0.04 after 45 s: docs/tuning.md)."""
    import pathlib

    sets = gain_sets([pathlib.Path(__file__).parents[1] / HELD])
    held = {d: R.scenario_metrics(robot, sets, d, "paper-hold10s") for d in R.DESIGNS}
    (name,) = [n for n in sets if n != "working"]
    assert held["always"][name][1] > 0.7
    assert held["moving"][name][1] < held["always"][name][1] - 0.05
    assert held["always"]["working"] == held["moving"]["working"]  # follow_yaw 0: the same rollout
    assert not any(fell for d in R.DESIGNS for _, _, fell in held[d].values())
