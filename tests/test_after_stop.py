"""twmm_jax/after_stop.py: scenarios run on past their own end; the working gains' fall after the
held-out turn's stop, which tune.evaluate's own-length judgement does not reach (C engine)."""
import numpy as np
import pytest

from twmm_jax import after_stop as A
from twmm_jax import human
from twmm_jax import scenarios as S
from twmm_jax.control import params as P


def test_the_set_holds_the_held_out_turns_and_the_turning_carries(robot):
    gravity = float(robot.geometry.gravity)  # the MJCF's, as the command takes it
    st = A.scenario_set(gravity)
    assert [lb for lb in st.labels if lb.startswith("held_out:")] == [f"held_out:{lb}" for lb in S.build(S.held_out(), gravity).labels
                                                                       if "turn" in lb]
    assert sum(lb.startswith("turning:") for lb in st.labels) == len(S.TURNING_GRID) == st.size - 3
    assert max(st.durations) < A.DEFAULT_SECONDS  # simulated seconds: the default horizon runs each past its end


def test_a_run_without_best_params_is_named(tmp_path):
    with pytest.raises(ValueError, match=f"{tmp_path}: no best_params.json there"):
        A.gain_sets([tmp_path])


def test_the_working_gains_fall_after_the_held_out_turns_stop(robot):
    """On the C engine the working paper gains are up at the end of the held-out turn (10.5 s: a 3 s
    hold after the stop) and fall before 14 s, the human holding still."""
    sc = S.stack([human.scenario("turn")], ["turn"], durations=[10.5])
    df = A.fall_times(robot, {"working": P.PAPER}, sc, 14.0)
    fell = float(df["working"][0])
    assert 10.5 < fell < 14.0
    assert "turn" in A.format_table(df) and f"{fell:.1f}" in A.format_table(df)
