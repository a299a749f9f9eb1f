"""turning.py: the wheels' floor contact read from a qpos (against
mj_forward's contacts), the roll of the body, and bad input answered by a one-line error; the
controller's turn bound (Design.turn_limit) and rated torques (Design.torque_limit), each on a
carry that diverges without it."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from twmm_jax import c_loop, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax import turning as TU
from twmm_jax.control import controller as ctl
from twmm_jax.control import params as P


def test_the_turn_bound_keeps_the_ideal_robot_from_diverging():
    """Table IV's gains through the stiff partner's 0.5 kg turn on the ideal robot: with eq. (34) as
    printed (turn_limit inf) the stop's flip of k asks for a turn no wheel can make without lifting,
    and the simulation diverges (NaN) near 7.1 s; with the default bound it carries on, upright, to 8 s."""
    robot = rb.load(variant="ideal")
    sc = S.named("turning:0.5kg-x2.0-0.30", float(robot.geometry.gravity))
    n = sim.n_steps_for(robot, 8.0)
    one = lambda tree: jax.tree.map(lambda x: jnp.asarray(x)[None], tree)  # noqa: E731
    out = {}
    for limit in (float("inf"), "auto"):
        design = ctl.Design(turn_limit=limit, torque_limit="plant")  # the paper's unlimited torques either way
        run = c_loop.make_batch_rollout(robot, n, controller=ctl.make(robot, design))
        out[limit] = jax.tree.map(lambda x: np.asarray(x)[0], run(one(P.as_arrays(P.TABLE_IV)), one(sc)))
    assert out[float("inf")].diverged[-1]
    assert not out["auto"].fallen.any()
    assert np.all(np.isfinite(out["auto"].qpos))


def test_rated_torques_keep_the_ideal_robot_from_diverging_in_the_air():
    """The working gains through the stiff partner's 2 kg, 3 s turn on the ideal robot: the pull
    lifts both wheels, and with the plant's unlimited torques (the paper's model) the wheels' and
    the arm's torques grow every step until the simulation diverges (NaN) near 8.6 s; saturated at
    the rated torques (the default) the robot falls instead, its state finite."""
    robot = rb.load(variant="ideal")
    sc = S.named("turning:2.0kg-x2.0-0.30-turn3s", float(robot.geometry.gravity))
    n = sim.n_steps_for(robot, 9.0)
    one = lambda tree: jax.tree.map(lambda x: jnp.asarray(x)[None], tree)  # noqa: E731
    out = {}
    for torques in ("plant", "rated"):
        run = c_loop.make_batch_rollout(robot, n, controller=ctl.make(robot, ctl.Design(torque_limit=torques)))
        out[torques] = jax.tree.map(lambda x: np.asarray(x)[0], run(one(P.as_arrays(P.PAPER)), one(sc)))
    assert out["plant"].diverged[-1]
    assert not out["rated"].diverged.any()
    assert np.all(np.isfinite(out["rated"].qpos))
    assert np.abs(out["rated"].ctrl).max() <= robot.mj_model.actuator_ctrlrange.max()


def test_wheel_contacts_at_rest_and_lifted(robot):
    q = np.asarray(sim.rest_qpos(robot), float)
    lifted = q.copy()
    lifted[2] += 0.01  # the whole robot 1 cm up: neither wheel touches
    depth = TU.wheel_contacts(robot, np.stack([q, lifted]))
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    wheels = {m.geom("wheel_r").id, m.geom("wheel_l").id}
    expected = min(c.dist for c in d.contact[:d.ncon] if {c.geom1, c.geom2} & wheels)
    np.testing.assert_allclose(depth[0], expected, atol=1e-12)  # both wheels at the same depth
    assert np.isnan(depth[1]).all()


def test_roll_of_a_body_turned_about_its_x_axis():
    q = np.zeros((1, 15))
    a = 0.2
    q[0, 3:7] = [np.cos(a / 2), np.sin(a / 2), 0.0, 0.0]
    assert TU.roll_of(q)[0] == pytest.approx(a)


@pytest.mark.parametrize("argv, message", [
    (["--trace", "9kg"], "unknown carry '9kg'; known: 0.5kg-x0.5-0.30"),
    (["--tuned", "/nonexistent/best_params.json"], "is not a file"),
    (["--set", "foo=1"], "--set takes PARAM=VALUE with PARAM one of posture_kp"),
    (["--set", "follow_m=inf"], "--set follow_m takes a finite number, got 'inf'"),
    (["--trace-span", "2,1"], "--trace-span takes FROM,TO seconds with FROM < TO, got '2,1'"),
    (["--trace-span", "a,b"], "--trace-span takes FROM,TO seconds, got 'a,b'"),
    (["--decimation", "0"], "--decimation must be a positive number of steps, got 0"),
    (["--turn-limit", "0"], "--turn-limit takes auto, inf or positive numbers (rad/s^2), comma-separated, got '0'"),
    (["--turn-limit", "20,x"], "--turn-limit takes auto, inf or positive numbers"),
    (["--rtob-gravity", "tilted"], "--rtob-gravity takes upright or roll, comma-separated, got 'tilted'"),
    (["--torque-limit", "rated,none"], "--torque-limit takes rated or plant, comma-separated, got 'rated,none'"),
])
def test_bad_input_is_one_line(capsys, argv, message):
    assert TU.main(argv) == 2
    assert message in capsys.readouterr().err


def test_overrides_reach_every_gain_set():
    sets = TU.gain_sets(TU.TUNED, TU.parse_overrides(["follow_m=1e6", "g_dob=10"]))
    assert {(float(p.follow_m), float(p.g_dob)) for p in sets.values()} == {(1e6, 10.0)}
    assert set(sets) == {"paper", "table_iv", "tuned"}
