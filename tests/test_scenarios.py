"""scenarios.py: named and randomised sets, drawn trajectories inside their ranges, one-line errors."""
import jax
import numpy as np
import pytest

from twmm_jax import human
from twmm_jax import scenarios as S

G = 9.81


def _speeds(sc):
    return np.linalg.norm(np.asarray(sc.v_knots), axis=1)


def test_randomised_partners_reuse_the_named_trajectories_in_turn():
    spec = S.SetSpec(names=("paper", "slow"), n_random=3, seed=4, mass_range=(0.5, 2.5))
    st = S.build(spec, G)
    assert st.labels == ("paper", "slow", "paper~0", "slow~1", "paper~2")
    knots = np.asarray(st.scenarios.v_knots)
    np.testing.assert_array_equal(knots[2], knots[0])  # the same trajectory, another partner
    assert not np.allclose(np.asarray(st.scenarios.human_k[2]), np.asarray(st.scenarios.human_k[0]))
    mass = np.asarray(st.scenarios.object_weight[2:]) / G
    assert np.all((mass >= 0.5) & (mass <= 2.5))
    again = S.build(spec, G)  # one seed, one set
    np.testing.assert_array_equal(np.asarray(again.scenarios.human_k), np.asarray(st.scenarios.human_k))


def test_length_buckets_group_scenarios_within_a_factor_of_two_of_the_longest():
    assert S.length_buckets([50.0, 15.0, 10.0, 26.0, 5.0]) == [(0, 3), (1, 2), (4,)]
    assert S.length_buckets([10.0, 10.0]) == [(0, 1)]
    assert S.length_buckets([4.0, 8.0, 2.0]) == [(0, 1), (2,)]  # 2 s is a quarter of the longest


def test_drawn_trajectories_stay_inside_their_ranges_and_end_at_rest():
    rng = np.random.default_rng(0)
    turns = 0
    for _ in range(200):
        sc = S.random_trajectory(rng)
        v = np.asarray(sc.v_knots)
        speed = _speeds(sc)
        moving = speed > 0
        assert np.all(speed[:2] == 0) and np.all(speed[-2:] == 0)  # at rest first, then stopped and held
        assert np.ptp(speed[moving]) < 1e-12  # one speed throughout
        assert S.SPEED_RANGE[0] <= speed[moving][0] <= S.SPEED_RANGE[1]
        headings = np.arctan2(v[moving, 1], v[moving, 0])
        assert S.HEADING_RANGE[0] <= headings[0] <= S.HEADING_RANGE[1]
        turn = headings[-1] - headings[0]
        assert S.TURN_RANGE[0] <= turn <= S.TURN_RANGE[1]
        turns += abs(turn) > 0
        t = np.asarray(sc.t_knots)
        assert t[-1] - t[-2] == pytest.approx(S.RANDOM_HOLD)
    assert 60 < turns < 140  # about half of them turn


def test_a_random_trajectory_set_draws_a_trajectory_per_partner():
    spec = S.SetSpec(names=("paper",), n_random=4, seed=1, trajectories="random")
    st = S.build(spec, G)
    assert st.labels == ("paper", "random~0", "random~1", "random~2", "random~3")
    first_legs = {round(float(_speeds(human.scenario("paper"))[2]), 6)}
    for i in range(1, 5):
        sc = human.Scenario(*[a[i] for a in st.scenarios])
        first_legs.add(round(float(_speeds(sc)[2]), 6))
    assert len(first_legs) == 5  # every partner carries at its own speed
    # the named part and the held-out set are untouched by the option
    paper = np.asarray(human.scenario("paper").v_knots)
    named = np.asarray(st.scenarios.v_knots[0])
    np.testing.assert_array_equal(named[:len(paper)], paper)
    assert np.all(named[len(paper):] == 0)  # padded at rest past its end
    assert S.held_out().trajectories == "named"


def test_stratified_partners_hold_one_draw_in_each_stratum_of_every_range():
    n = 6
    spec = S.SetSpec(names=("paper",), n_random=n, seed=3, trajectories="random", sampling="stratified",
                     impedance_sigma=0.45, mass_range=(0.5, 2.5))
    st = S.build(spec, G)
    parts = [human.Scenario(*[a[i] for a in st.scenarios]) for i in range(1, n + 1)]

    def strata(values, lo, hi):  # the stratum of each value in n equal parts of [lo, hi]
        return sorted(np.floor((np.asarray(values) - lo) / (hi - lo) * n).astype(int).tolist())

    every = list(range(n))
    assert strata([_speeds(p).max() for p in parts], *S.SPEED_RANGE) == every
    assert strata([float(p.object_weight) / G for p in parts], *spec.mass_range) == every
    # the impedance factors are log-normal: their normal quantiles, one per stratum, axis by axis
    from scipy.special import ndtr
    for field, tsuji in (("human_m", human.TSUJI_M), ("human_d", human.TSUJI_D), ("human_k", human.TSUJI_K)):
        for axis in range(2):
            z = [np.log(float(np.asarray(getattr(p, field))[axis]) / tsuji[axis]) / spec.impedance_sigma for p in parts]
            assert strata(ndtr(np.asarray(z)), 0.0, 1.0) == every
    for p in parts:  # at rest first, then stopped and held
        assert np.all(_speeds(p)[:2] == 0) and np.all(_speeds(p)[-2:] == 0)
    again = S.build(spec, G)
    np.testing.assert_array_equal(np.asarray(again.scenarios.human_k), np.asarray(st.scenarios.human_k))
    # the named trajectories in turn: the draws' humans and objects only
    named = S.build(spec._replace(trajectories="named"), G)
    np.testing.assert_array_equal(np.asarray(named.scenarios.v_knots[1]), np.asarray(named.scenarios.v_knots[0]))
    assert strata(np.asarray(named.scenarios.object_weight[1:]) / G, *spec.mass_range) == every


@pytest.mark.parametrize("spec, match", [
    (S.SetSpec(trajectories="spline"), "scenarios.trajectories must be one of named, random, got 'spline'"),
    (S.SetSpec(sampling="sobol"), "scenarios.sampling must be one of iid, stratified, got 'sobol'"),
    (S.SetSpec(names=("moon",)), "unknown scenario 'moon'"),
    (S.SetSpec(names=("turning:2kg-x1.0",)), r"unknown scenario 'turning:2kg-x1.0'.*turning:<mass>kg-x<factor>-<speed>"),
    (S.SetSpec(names=("turning:0kg-x1.0-0.30",)), "unknown scenario 'turning:0kg-x1.0-0.30'"),
    (S.SetSpec(n_random=-1), "n_random must be a non-negative integer"),
    (S.SetSpec(names=("paper-hold0s",)), r"unknown scenario 'paper-hold0s'.*paper-hold<T>s"),
])
def test_bad_specs_are_one_line_errors(spec, match):
    with pytest.raises(ValueError, match=match):
        S.build(spec, G)


def test_a_turning_carry_turns_ninety_degrees_at_its_speed_then_stops():
    sc = S.turning_carry(2.0, 0.3, 2.0, 1.5, G)
    _, vel, _ = human.desired(sc, np.float64(3.0))
    np.testing.assert_allclose(np.asarray(vel), [0.3, 0.0], atol=1e-12)  # along W X before the turn
    _, vel, _ = human.desired(sc, np.float64(5.5))
    np.testing.assert_allclose(np.asarray(vel), [0.0, 0.3], atol=1e-12)  # along W Y after it
    _, vel, _ = human.desired(sc, np.float64(human.duration(sc)))
    np.testing.assert_allclose(np.asarray(vel), [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.human_k), 2.0 * np.asarray(human.TSUJI_K))
    assert float(sc.object_weight) == pytest.approx(2.0 * G)
    assert S.turning_label(2.0, 0.3, 2.0, 3.0) == "2.0kg-x2.0-0.30-turn3s"


def test_the_turning_set_holds_the_grid_each_carry_over_its_own_length():
    ts = S.turning_carries(G)
    assert ts.size == len(S.TURNING_GRID) == 18 and len(set(ts.labels)) == 18
    for i, (mass, speed, factor, turn) in enumerate(S.TURNING_GRID):
        assert ts.durations[i] == pytest.approx(8.5 + turn)  # 1 + 1 + 1.5 + turn + 1 + 1 + 3 s
        assert float(ts.scenarios.object_weight[i]) == pytest.approx(mass * G)
        np.testing.assert_allclose(np.asarray(ts.scenarios.human_m[i]), factor * np.asarray(human.TSUJI_M))
        assert float(_speeds(jax.tree.map(lambda a, i=i: a[i], ts.scenarios)).max()) == pytest.approx(speed)
    # the partner range's corners: 0.5 to 2.5 kg, half to twice Tsuji's impedance
    assert {m for m, *_ in S.TURNING_GRID} == {0.5, 1.0, 1.5, 2.0, 2.5}
    assert {f for _, _, f, _ in S.TURNING_GRID} == {0.5, 1.0, 2.0}


def test_a_training_set_names_a_turning_carry_with_its_own_partner_and_object():
    st = S.build(S.SetSpec(names=("paper", "turning:2.5kg-x2.0-0.20"), n_random=1, trajectories="named"), G)
    assert st.labels == ("paper", "turning:2.5kg-x2.0-0.20", "paper~0")
    carry = S.turning_carry(2.5, 0.2, 2.0, 1.5, G)
    assert float(st.scenarios.object_weight[1]) == pytest.approx(2.5 * G)
    np.testing.assert_allclose(np.asarray(st.scenarios.human_k[1]), np.asarray(carry.human_k))
    assert st.durations[1] == pytest.approx(human.duration(carry))


def test_any_turning_carry_is_named_by_its_label():
    for c in S.TURNING_GRID:
        assert S.parse_turning(S.TURNING_PREFIX + S.turning_label(*c)) == c
    assert S.parse_turning("turning:2.2kg-x1.8-0.30-turn2s") == (2.2, 0.3, 1.8, 2.0)
    assert S.parse_turning("turning:2kg-x1-0.3") == (2.0, 0.3, 1.0, 1.5)
    assert S.parse_turning("paper") is None and S.parse_turning("turning:2.2kg") is None


def test_the_papers_walk_is_named_with_a_hold_of_its_own():
    whole, short = S.named("paper", G), S.named("paper-hold10s", G)
    walk = float(human.duration(whole)) - human.PAPER_HOLD
    assert float(human.duration(short)) == pytest.approx(walk + 10.0)
    for a, b in zip(jax.tree.leaves(S.named(f"paper-hold{human.PAPER_HOLD:g}s", G)), jax.tree.leaves(whole)):
        np.testing.assert_array_equal(a, b)
    # the same walk, the same stop: only the last knot, the hold's end, moves
    np.testing.assert_array_equal(np.asarray(short.v_knots), np.asarray(whole.v_knots))
    np.testing.assert_array_equal(np.asarray(short.t_knots)[:-1], np.asarray(whole.t_knots)[:-1])
    assert S.parse_paper_hold("paper-hold7.5s") == 7.5
    assert S.parse_paper_hold("paper") is None and S.parse_paper_hold("paper-hold10") is None


def test_holds_are_the_seconds_at_rest_after_the_stop():
    """scenarios.holds: a transport's t_hold, the paper's 45 s (human.PAPER_HOLD), a paper-hold<T>s
    walk's T, a turning carry's 3 s; a scenario that never moves holds its whole length, one that
    ends moving none."""
    still = human.make_scenario(np.array([0.0, 4.0]), np.zeros((2, 2)))
    moving = human.make_scenario(np.array([0.0, 1.0, 3.0]), np.array([[0.0, 0.0], [0.2, 0.0], [0.2, 0.0]]))
    sset = S.stack([human.transport(distance=1.35, speed=0.45, t_hold=6.0), S.named("paper", G), S.named("paper-hold20s", G),
                    S.turning_carry(1.0, 0.3, 1.0, 1.5, G), still, moving], ["carry", "paper", "hold20", "turning", "still", "moving"])
    assert S.holds(sset) == pytest.approx([6.0, human.PAPER_HOLD, 20.0, 3.0, 4.0, 0.0], abs=1e-5)
    assert S.holds(sset, horizon=12.0)[:2] == pytest.approx([12.0 - 5.0, 12.0 - 5.333333], abs=1e-5)  # to the horizon

