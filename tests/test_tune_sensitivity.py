"""tune.sensitivity: the one-at-a-time candidates and the CLI's refusals (the table itself is a
forward evaluation through tune.problem, tested in test_tune.py; its run is in docs/tuning.md)."""
import numpy as np
import pytest

from tune import sensitivity as SE
from twmm_jax.control import params as P


def test_one_at_a_time_divides_and_multiplies_each_parameter_inside_its_bounds():
    names = ["wheel_kp", "imp_k"]
    low, high = np.array([300.0, 10.0]), np.array([9000.0, 200.0])
    labels, thetas = SE.one_at_a_time(names, P.PAPER, low, high, 3.0)
    assert [(n, f) for n, f, _ in labels] == [("base", 1.0), ("wheel_kp", 1 / 3), ("wheel_kp", 3.0), ("imp_k", 1 / 3),
                                              ("imp_k", 3.0)]
    np.testing.assert_allclose(thetas[0], [900.0, 100.0])
    np.testing.assert_allclose(thetas[1:, 0], [300.0 * (1 + 1e-9), 2700.0, 900.0, 900.0])  # 900/3 sits on the low bound
    np.testing.assert_allclose(thetas[1:, 1], [100.0, 100.0, 100 / 3, 200.0 * (1 - 1e-9)])  # 300 leaves the box
    assert np.all((thetas > low) & (thetas < high))
    assert [v for _, _, v in labels[1:]] == [thetas[1, 0], thetas[2, 0], thetas[3, 1], thetas[4, 1]]


@pytest.mark.parametrize("argv, message", [(["--factor", "1"], "--factor must be > 1"),
                                           (["--params", "wheel_kp,q0_weight"], "unknown parameter 'q0_weight'")])
def test_bad_input_is_a_one_line_error(argv, message, capsys):
    assert SE.main(argv) == 2
    assert message in capsys.readouterr().err
