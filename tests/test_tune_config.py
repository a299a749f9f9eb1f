"""The tuner's configuration and coordinates: defaults, file and flags, one-line errors before any
compilation, and the bounded log-sigmoid transform."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tune import config as C
from tune import methods as M
from tune import optimize as O
from tune import transform as T
from twmm_jax import cost
from twmm_jax.control import params as P


def test_defaults_resolve_for_cpu_and_gpu():
    for gpu in (False, True):
        cfg = C.resolve(C.defaults(gpu))
        assert cfg["tune"]["params"] == list(C.DEFAULT_PARAMS)
        for n in C.DEFAULT_PARAMS:  # every start lies strictly inside its bounds
            lo, hi = cfg["bounds"][n]
            start = float(T.start_theta(getattr(P.PAPER, n), lo, hi))
            assert lo < start < hi
            if n in P.OFF_TERM_RANGES:  # off in the working gains: the search starts at its range's middle
                assert getattr(P.PAPER, n) == 0.0 and (lo, hi) == P.OFF_TERM_RANGES[n]
                assert start == pytest.approx((lo * hi) ** 0.5, rel=1e-12)
                assert float(T.to_z(start, lo, hi)) == pytest.approx(0.0, abs=1e-12)
            else:
                assert start == getattr(P.PAPER, n)
    # both run CMA-ES: a CPU on the C engine over 20 s, a GPU on MJX (auto) over the whole task with a
    # population of 256 (16 scenarios: 6 generations)
    cpu, gpu = C.defaults(False)["tune"], C.defaults(True)["tune"]
    assert cpu["method"] == gpu["method"] == "cmaes" and cpu["horizon"] == gpu["horizon"] == 0.0
    gpu_cfg = C.resolve(C.defaults(True))
    n_sc = len(gpu_cfg["scenarios"]["names"]) + gpu_cfg["scenarios"]["n_random"]
    assert M.iterations_for("cmaes", gpu, len(C.DEFAULT_PARAMS), n_sc) == 6 and gpu["popsize"] == 256
    assert {"follow_d", "follow_m", "load_bandwidth", "v_a", "alpha"} <= set(C.DEFAULT_PARAMS) <= set(P.TUNABLE)
    assert "q0_weight" not in P.TUNABLE
    # both searches price the balance deviation harder than the loss's own scale (docs/tuning.md,
    # "The CPU default"; docs/gpu.md); a flag still sets it on either
    # and guard it against the base gains' (cost.LossWeights.guard, off in the library); the CPU's
    # weighs each scenario's force saving alike (cost.relative_burden, off in the library)
    searched = {**cost.LossWeights()._asdict(), "balance_scale": 0.02, "guard": 30.0}
    assert C.defaults(True)["weights"] == searched
    assert C.defaults(False)["weights"] == {**searched, "burden": 0.0, "relative_burden": 2.0}
    assert cost.LossWeights().guard == 0.0 and cost.LossWeights().relative_burden == 0.0
    # the CPU's short search learns a diagonal covariance (docs/tuning.md, "Seeds"); the GPU's a full one
    assert cpu["covariance"] == "diagonal" and gpu["covariance"] == "full" == C.TUNE_DEFAULTS["covariance"]
    assert cpu["popsize"] == 24 and M.iterations_for("cmaes", C.resolve(C.defaults(False))["tune"],
                                                     len(C.DEFAULT_PARAMS), 9) == 13
    args = O.parser().parse_args(["--weights.balance_scale", "0.1", "--weights.guard", "0"])
    assert O.configuration(args, gpu=True)["weights"]["balance_scale"] == 0.1
    assert O.configuration(args, gpu=True)["weights"]["guard"] == 0.0


def test_a_saved_configuration_keeps_the_behaviour_it_was_written_with():
    """A config.toml written before a key existed (here without weights.guard and tune.streams)
    resolves with that key at its library default (no guard, one stream), not the size's current
    default: a resumed or re-judged run is the run it was; the keys it has are kept."""
    import tomli_w
    import tomllib

    written = C.resolve(C.defaults(False))
    del written["weights"]["guard"], written["weights"]["guard_softness"], written["tune"]["streams"]
    del written["tune"]["covariance"]
    written["weights"]["balance_scale"] = 0.05
    cfg = C.saved(tomllib.loads(tomli_w.dumps(written)))
    assert cfg["weights"]["guard"] == 0.0 and cfg["weights"]["balance_scale"] == 0.05 and cfg["tune"]["streams"] == 1
    assert cfg["tune"]["covariance"] == "full"  # CMA-ES's full covariance, as before the key existed
    assert cfg["tune"]["method"] == "cmaes" and cfg["scenarios"] == written["scenarios"]
    assert C.saved(tomllib.loads(tomli_w.dumps(C.resolve(C.defaults(False))))) == C.resolve(C.defaults(False))


def test_file_then_flags_override(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[tune]\niterations = 7\nlearning_rate = 0.2\n[bounds]\nwheel_kp = [100.0, 5000.0]\n'
                 '[weights]\nburden = 3.0\n')
    args = O.parser().parse_args(["--config", str(f), "--iterations", "9", "--weights.fall", "20", "--params",
                                  "wheel_kp,v_a", "--scenarios.n_random", "2"])
    cfg = O.configuration(args, gpu=False)
    assert cfg["tune"]["iterations"] == 9 and cfg["tune"]["learning_rate"] == 0.2
    assert cfg["weights"]["burden"] == 3.0 and cfg["weights"]["fall"] == 20.0
    assert cfg["tune"]["params"] == ["wheel_kp", "v_a"] and cfg["bounds"]["wheel_kp"] == [100.0, 5000.0]
    assert cfg["scenarios"]["n_random"] == 2


@pytest.mark.parametrize("argv, message", [
    (["--params", "wheel_kp,wheel_kq"], "unknown parameter 'wheel_kq'"),
    (["--optimizer", "adamax2"], "unknown optimizer 'adamax2'"),
    (["--method", "annealing"], "unknown method 'annealing'"),
    (["--learning-rate", "0"], "tune.learning_rate must be a positive number"),
    (["--learning-rate", "-0.1"], "tune.learning_rate must be a positive number"),
    (["--bounds.imp_k", "500,20"], "bounds.imp_k = [500, 20] is empty or inverted"),
    (["--bounds.imp_k", "200,500"], "does not hold the start value 100"),
    (["--params", "imp_k,v_a", "--bounds.wheel_kp", "100,5000"], "bounds.wheel_kp is set but wheel_kp is not tuned"),
    (["--iterations", "0"], "tune.iterations must be a positive integer"),
    (["--scenarios.names", "paper,moon"], "unknown scenario 'moon' in scenarios.names"),
    (["--engine", "warp"], "unknown engine 'warp'"),
    (["--gradient-mode", "sideways"], "unknown gradient_mode 'sideways'"),
    (["--controller.manipulability", "root"], "unknown manipulability reading 'root'"),
    (["--controller.yaw_following", "sometimes"], "unknown yaw_following 'sometimes'; known: always, moving"),
    (["--truncate-every", "-1"], "tune.truncate_every must be a non-negative integer"),
    (["--popsize", "-2"], "tune.popsize must be a non-negative integer"),
    (["--covariance", "sep"], "unknown covariance 'sep'; known: full, diagonal"),
    (["--method", "cmaes", "--popsize", "1"], "tune.popsize must be at least 2 for cmaes"),
    (["--method", "hybrid", "--popsize", "1"], "tune.popsize must be at least 2 for hybrid"),
    (["--method", "hybrid", "--window", "0"], "tune.window must be a positive number, got 0"),
    (["--method", "hybrid", "--refine-steps", "0"], "tune.refine_steps must be a positive integer, got 0"),
    (["--method", "hybrid", "--step-multiples", "1,0"], "tune.step_multiples must be distinct positive numbers"),
    (["--method", "hybrid", "--step-multiples", "1,1"], "tune.step_multiples must be distinct positive numbers"),
    (["--method", "hybrid", "--step-multiples", "1,x"], "tune.step_multiples must be distinct positive numbers"),
    (["--method", "hybrid", "--popsize", "3", "--step-multiples", "1,2,4"], "injects 3 candidates into generations of tune.popsize = 3"),
    (["--method", "hybrid", "--window-outlier", "-5"], "tune.window_outlier must be a non-negative number"),
    (["--streams", "0"], "tune.streams must be a positive integer"),
    (["--method", "cmaes", "--polish", "-1"], "tune.polish must be a non-negative integer, got -1"),
    (["--method", "cmaes", "--polish-step", "0"], "tune.polish_step must be a positive number, got 0"),
    (["--method", "random", "--polish", "2"], "tune.polish = 2 takes compass steps after CMA-ES; method 'random' has none"),
    (["--method", "cmaes", "--budget", "500", "--polish", "2"], "tune.polish = 2 takes 612 of the budget's 500 rollouts"),
    (["--time-limit", "-5"], "tune.time_limit must be a non-negative number, got -5.0"),
    (["--time-limit", "inf"], "tune.time_limit must be a non-negative number, got inf"),
    (["--method", "gradient", "--streams", "2"], "tune.streams = 2 splits the forward rollouts of cmaes and random"),
    (["--scenarios.mass_range", "0.5,inf"], "scenarios.mass_range must be two finite numbers 0 < low <= high kg"),
    (["--scenarios.mass_range", "0.5,nan"], "scenarios.mass_range must be two finite numbers"),
    (["--evaluate.mass_range", "2,1"], "evaluate.mass_range must be two finite numbers 0 < low <= high kg"),
])
def test_bad_flag_is_a_one_line_error_before_compiling(tmp_path, capsys, argv, message):
    assert O.main([*argv, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err
    assert not (tmp_path / "run").exists()  # nothing written, nothing compiled


@pytest.mark.parametrize("text, message", [
    ("[tune]\nlearning_rat = 0.1\n", "unknown config key tune.learning_rat"),
    ("[tunes]\nx = 1\n", "unknown config section [tunes]"),
    ("[bounds]\nwheel_kq = [1.0, 2.0]\n", "unknown parameter 'wheel_kq' in [bounds]"),
    ("[tune]\noptimizer = 'adamm'\n", "unknown optimizer 'adamm'"),
    ("[tune\n", "is not valid TOML"),
    ("[tune]\ndeterministic = 'yes'\n", "tune.deterministic must be true or false, got 'yes'"),
    ("[tune]\nbudget = true\n", "tune.budget must be a non-negative integer, got True"),
    ("[weights]\nburden = true\n", "weights.burden must be a finite number >= 0, got True"),
    ("[scenarios]\nn_random = inf\n", "scenarios.n_random must be a non-negative integer, got inf"),
    ("[scenarios]\nn_random = true\n", "scenarios.n_random must be a non-negative integer, got True"),
    ("[scenarios]\nmass_range = [0.5, inf]\n", "scenarios.mass_range must be two finite numbers"),
    ("[bounds]\nimp_k = [true, 500.0]\n", "bounds.imp_k must be [low, high], got [True, 500.0]"),
])
def test_bad_config_file_is_a_one_line_error(tmp_path, capsys, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    assert O.main(["--config", str(f), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_transform_round_trip_and_bounds():
    low, high = np.array([1.0, 0.01]), np.array([1e4, 0.3])
    theta = np.array([900.0, 0.06])
    z = T.to_z(theta, low, high)
    np.testing.assert_allclose(np.asarray(T.to_params(jnp.asarray(z), low, high)), theta, rtol=1e-12)
    far = np.asarray(T.to_params(jnp.array([-50.0, 50.0]), low, high))
    assert low[0] <= far[0] < low[0] * 1.001 and high[1] * 0.999 < far[1] <= high[1]
    # d theta / dz by the closed form: theta (log hi - log lo) s (1 - s)
    g = jax.jacfwd(lambda z: T.to_params(z, low, high))(jnp.asarray(z))
    s = 1 / (1 + np.exp(-z))
    np.testing.assert_allclose(np.diag(np.asarray(g)), theta * np.log(high / low) * s * (1 - s), rtol=1e-10)
    with pytest.raises(ValueError, match="on or outside its bounds"):
        T.to_z(np.array([1.0, 0.06]), low, high)


def test_resume_without_a_run_is_an_error(tmp_path, capsys):
    assert O.main(["--resume", str(tmp_path)]) == 2
    assert "not a tuning run to resume" in capsys.readouterr().err


@pytest.mark.parametrize("covariance", ["full", "diagonal"])
def test_covariance_lets_cma_es_learn_a_correlation_or_not(covariance):
    """tune.covariance reaches pycma: on a valley along z0 = -z1, 30 generations of the full
    covariance sample z0 and z1 strongly anticorrelated; the diagonal one cannot correlate them."""
    import types

    from tune import methods as M

    t = {**C.resolve(C.defaults(False))["tune"], "covariance": covariance, "popsize": 8, "start_spread": 0.5}
    es = M.CMAES(types.SimpleNamespace(z0=np.zeros(4), scenarios=types.SimpleNamespace(size=1)), t).init(np.random.default_rng(0))["es"]
    for _ in range(30):
        z = np.asarray(es.ask())
        es.tell(list(z), [float((a + b) ** 2 + 0.01 * (a - b) ** 2 + c ** 2 + d ** 2) for a, b, c, d in z])
    sample = np.asarray(es.ask(number=4000))
    r = np.corrcoef(sample[:, 0], sample[:, 1])[0, 1]
    assert (r < -0.9) if covariance == "full" else (abs(r) < 0.1)


def test_popsize_sets_the_black_box_population_and_the_budget_its_iterations():
    from tune import methods as M

    t = {**C.resolve(C.defaults(False))["tune"], "popsize": 0}
    assert M.population_size("cmaes", t, 9) == 4 + int(3 * np.log(9))  # popsize 0: CMA-ES's default
    t = {**t, "popsize": 24, "budget": 720}
    assert M.population_size("cmaes", t, 9) == M.population_size("random", t, 16) == 24
    assert M.iterations_for("cmaes", t, 9, 3) == 10  # 720 rollouts / (24 candidates x 3 scenarios)
    assert M.population_size("gradient", t, 9) == t["starts"]  # the gradient's population is its starts
