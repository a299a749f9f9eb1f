"""twmm_jax/force_phases.py: a carry's force split by the phases of its desired velocity."""
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import cost, human, sim
from twmm_jax import force_phases as F
from twmm_jax import scenarios as S
from twmm_jax.control import params as P


def test_the_phases_of_a_transport_and_of_a_turning_carry(robot):
    tr = human.transport(distance=1.35, speed=0.45)
    assert F.phase_kinds(tr.t_knots, tr.v_knots) == ["rest", "speed-up", "cruise", "slow-down", "hold"]
    turn = S.turning_carry(1.0, 0.3, 1.0, 1.5, float(robot.geometry.gravity))
    assert F.phase_kinds(turn.t_knots, turn.v_knots) == ["rest", "speed-up", "cruise", "turn", "cruise", "slow-down", "hold"]


def test_the_breakdown_of_a_hand_made_force():
    """2 N through the 1 s speed-up, 1 N elsewhere (rows 0.01 s apart, a vertical part left out):
    the RMS and the shares in closed form; the RMS is cost.metrics' force_rms of the same trace."""
    tr = human.transport(distance=1.35, speed=0.45)  # rest 1 s, speed-up 1 s, cruise 2 s, slow-down 1 s, hold 4 s
    dt, n = 0.01, 900
    t = dt * np.arange(1, n + 1)
    force = np.zeros((n, 3))
    force[:, 1] = np.where((t > 1.0 + 1e-9) & (t <= 2.0 + 1e-9), 2.0, 1.0)
    force[:, 2] = 50.0
    b = F.breakdown(force, dt, tr.t_knots, tr.v_knots, n)
    assert b["rms"] == pytest.approx(np.sqrt((4 * 100 + 800) / 900), rel=1e-12)
    assert b["speed-up rms"] == pytest.approx(2.0) and b["cruise rms"] == pytest.approx(1.0)
    assert b["speed-up share"] == pytest.approx(400 / 1200) and b["hold share"] == pytest.approx(400 / 1200)
    assert sum(b[f"{k} share"] for k in F.PHASES if f"{k} share" in b) == pytest.approx(1.0)
    zeros = lambda *shape: jnp.zeros((n,) + shape)  # noqa: E731
    trace = sim.Trace(**{name: zeros(3) if name in ("f_hum", "f_hat", "obj_pos", "obj_vel", "base_pos", "x_err") else
                         zeros(2) if name == "obj_des" else zeros(6) if name == "ctrl" else zeros(15) if name == "qpos" else
                         jnp.zeros(n, bool) if name in ("fallen", "diverged") else zeros() for name in sim.Trace._fields})
    trace = trace._replace(f_hum=jnp.asarray(force), t=jnp.asarray(t))
    assert float(cost.metrics(trace, dt).force_rms) == pytest.approx(b["rms"], rel=1e-12)


def test_the_working_gains_fall_in_the_heavy_carrys_speed_up(robot):
    """The partner range's 0.45 m/s carry of 2.5 kg with a stiff partner (C engine): the working
    paper gains fall within the 1 s speed-up, which holds most of the force they are charged: from
    the fall on the trace holds 0 N, so the hold after the stop costs them nothing."""
    pr = S.partner_range(float(robot.geometry.gravity))
    j = pr.labels.index("carry-x2-2.5kg")
    import jax

    one = S.stack([jax.tree.map(lambda a: a[j], pr.scenarios)], ["carry-x2-2.5kg"], durations=[pr.durations[j]])
    df = F.table(robot, {"working": P.PAPER}, one)
    row = df.iloc[0]
    assert 1.0 < row["fell_s"] <= 2.5
    assert row["speed-up share"] > 0.5 and row["hold rms"] == 0.0
    assert "carry-x2-2.5kg" in F.format_table(df)


def test_a_bad_set_is_named(robot):
    with pytest.raises(ValueError, match="--set must be one of partners, held_out, turning, got 'bogus'"):
        F.scenario_set("bogus", float(robot.geometry.gravity))
