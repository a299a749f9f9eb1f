"""The tuner end to end at a tiny size, as fresh processes (they write the compilation cache that
this process only reads): its outputs, the black-box baselines on the same rollout budget, the
evaluation on both engines; in the slow tier the gradient run, and SIGKILL mid-run then --resume
against the uninterrupted run."""
import json
import os
import pickle
import re
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pandas as pd
import pytest

from tune import checkpoint as CK
from tune import evaluate as EV
from tune import optimize as O
from tune import report as RE
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

ITERATIONS, STARTS = 4, 2
# every tunable parameter (the default set and the rest), as the suite's gradient fixture tunes them;
# CMA-ES's own population (popsize 0), whose generations the gradient run's small budget buys
COMMON = ["--horizon", "0.3", "--figure-horizon", "0.3", "--starts", str(STARTS), "--precision", "float64",
          "--budget", "0", "--popsize", "0", "--scenarios.names", "paper", "--scenarios.n_random", "1", "--evaluate.n_random", "1",
          "--no-progress",
          "--params", ",".join(P.TUNABLE)]
TUNE = [sys.executable, "-m", "tune.optimize"]


def _tune(args, timeout=1800):
    return subprocess.run([*TUNE, *args], capture_output=True, text=True, timeout=timeout, env=os.environ)


def _history(out):
    return pd.read_parquet(out / CK.HISTORY).sort_values(["iteration", "start"]).reset_index(drop=True)


@pytest.fixture(scope="session")
def random_run(tmp_path_factory):
    """A random-search run on the C engine (the CPU's engine for forward rollouts)."""
    out = tmp_path_factory.mktemp("tune") / "random"
    r = _tune([*COMMON, "--method", "random", "--iterations", str(ITERATIONS), "--out", str(out), "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    return out, r


def test_run_writes_its_outputs(random_run):
    out, r = random_run
    h = _history(out)
    lam = h.groupby("iteration").size().iloc[0]
    assert set(h.iteration) == set(range(h.iteration.max() + 1))
    for col in ("loss", "term_burden", "term_peak", "term_stability", "term_configuration", "term_fall", "force_rms",
                "balance_rms", "v_ratio", "iter_s", "elapsed_s", "wheel_kp", "v_a", "alpha"):
        assert col in h.columns and np.all(np.isfinite(h[col])), col
    assert np.all(h.rollouts == (h.iteration + 1) * lam * 2)  # 2 scenarios: the trained one and 1 drawn
    best = RE.load_best(out)
    assert best["best"]["loss"] == pytest.approx(h[h.fell < 0.5].loss.min())
    assert set(best["tuned"]) == set(best["table_iv"]) == set(best["paper"])
    cfg = tomllib.loads((out / O.CONFIG).read_text())
    assert cfg["tune"]["engine"] == "c"  # auto, resolved on this CPU and written
    assert cfg["controller"] == {"manipulability": "det", "saturation": "balance_first", "turn_limit": "auto",
                                 "rtob_gravity": "upright", "torque_limit": "rated", "yaw_following": "always"}
    for png in ("loss_curves.png", "paper_vs_tuned.png"):
        assert (out / png).stat().st_size > 0
    assert "c engine" in r.stderr


@pytest.mark.parametrize("method", ["cmaes", "random"])
def test_black_box_baselines_spend_the_gradient_runs_rollout_budget(random_run, tmp_path, method):
    out = tmp_path / method
    r = _tune([*COMMON, "--method", method, "--iterations", "6", "--out", str(out), "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    h = _history(out)
    budget = 6 * STARTS * 2  # the gradient run's: iterations x starts x scenarios
    lam = h.groupby("iteration").size().iloc[0]
    assert h.rollouts.max() == (budget // (lam * 2)) * lam * 2 <= budget
    assert h["grad_norm"].isna().all() and h["method"].eq(method).all()
    assert RE.load_best(out)["method"] == method


def test_cmaes_polish_steps_from_its_best_candidate_inside_the_budget(random_run, tmp_path):
    """tune.polish 1: the budget's 3 generations of 4, then one compass step, the best candidate's
    2 d coordinate moves (each row differs from that candidate in one parameter), all counted in
    the history's rollouts."""
    out = tmp_path / "polish"
    d = len(P.TUNABLE)
    budget = 3 * 4 * 2 + 2 * d * 2 + 7  # 2 scenarios; the odd 7 rollouts buy no generation
    r = _tune([*COMMON, "--method", "cmaes", "--popsize", "4", "--budget", str(budget), "--polish", "1",
               "--out", str(out), "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    assert f"4 iterations (3 generations, then 1 compass step of {2 * d} candidates)" in r.stderr
    h = _history(out)
    assert h.groupby("iteration").size().tolist() == [4, 4, 4, 2 * d]
    assert h.rollouts.max() == budget - 7
    cma = h[h.iteration < 3]
    best = cma.loc[cma.loss.idxmin(), list(P.TUNABLE)].to_numpy(float)
    moves = h[h.iteration == 3][list(P.TUNABLE)].to_numpy(float)
    changed = ~np.isclose(moves, best, rtol=1e-12, atol=0)
    assert changed.sum(axis=1).tolist() == [1] * (2 * d)  # one parameter each
    assert changed.sum(axis=0).tolist() == [2] * d  # each parameter down and up
    assert RE.load_best(out)["best"]["loss"] == pytest.approx(h[h.fell < 0.5].loss.min())


def test_a_time_limit_ends_the_search_and_finishes_the_run(random_run, tmp_path):
    out = tmp_path / "timed"
    r = _tune([*COMMON, "--method", "random", "--iterations", "50", "--time-limit", "1e-6", "--out", str(out),
               "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    h = _history(out)
    assert set(h.iteration) == {0}  # the first iteration passes 1 us; the others are not run
    assert re.search(r"the time limit \(1e-06 s\) ended the search after 1 of [2-9] iterations", r.stderr)
    assert RE.load_best(out)["best"]["loss"] == pytest.approx(h[h.fell < 0.5].loss.min())
    assert (out / "paper_vs_tuned.png").stat().st_size > 0
    r = _tune(["--resume", str(out), "--no-evaluate", "--no-progress"])  # a finished run stays finished
    assert r.returncode == 0, r.stderr
    assert set(_history(out).iteration) == {0}


def test_upright_change_compares_only_the_scenarios_neither_set_fell_in():
    """Hand-made metrics (2 sets x 4 scenarios, the last outside the group): the paper's gains
    (set 0) fall in scenario 1, whose 0 N would flatter them; the comparison keeps 0 and 2."""
    from types import SimpleNamespace

    m = SimpleNamespace(force_rms=np.array([[10.0, 1.0, 20.0, 99.0], [6.0, 8.0, 12.0, 0.0]]),
                        fell=np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))
    cols = np.array([True, True, True, False])
    got = EV._upright_change(m, 1, 0, cols)
    assert got["upright"] == 2 and got["burden_vs_paper_upright"] == pytest.approx((6 + 12) / (10 + 20) - 1)
    assert EV._upright_change(m, 0, 0, cols)["burden_vs_paper_upright"] == 0.0
    none = EV._upright_change(m, 1, 0, np.array([False, True, False, False]))
    assert none["upright"] == 0 and np.isnan(none["burden_vs_paper_upright"])


def test_new_falls_names_the_scenarios_only_the_tuned_gains_fall_in():
    """Hand-made per-scenario rows: the paper's gains fall in two partners, the tuned gains in one
    other (a group count of 1 against 2, which reads as better) and in one the paper's gains fall in too."""
    rows = [("paper", "paper", "tuned", 0), ("paper", "paper", "paper", 0),
            ("partners", "a", "tuned", 1), ("partners", "a", "paper", 1),
            ("partners", "b", "tuned", 0), ("partners", "b", "paper", 1),
            ("partners", "c", "tuned", 1), ("partners", "c", "paper", 0),
            ("partners", "c", "table_iv", 1)]
    per = pd.DataFrame([{"group": g, "scenario": s, "params": p, "falls": f, "force_peak": 10.0 + i}
                        for i, (g, s, p, f) in enumerate(rows)])
    got = EV.new_falls(per)
    assert list(zip(got.group, got.scenario)) == [("partners", "c")]
    text = EV.format_new_falls(per)
    assert text.startswith("WARNING") and "partners c: peak 16.0 N" in text
    safe = per[per.scenario != "c"]
    assert EV.new_falls(safe).empty and not EV.format_new_falls(safe).startswith("WARNING")


def test_first_iterations_judge_the_best_candidate_a_shorter_run_had(random_run, tmp_path, capsys):
    """A three-iteration history made from the run's rows (the losses set by hand: the best upright
    candidate of the first two is iteration 1's second row; iteration 2 holds a better one, and a
    fallen one better still that best_row passes over)."""
    out, _ = random_run
    rows = _history(out).head(2)
    h = pd.concat([rows.assign(iteration=i) for i in range(3)], ignore_index=True)
    h["loss"] = [5.0, 4.0, 3.0, 2.0, 1.0, 0.5]
    h["fell"] = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    h["v_a"] = np.linspace(0.02, 0.07, 6)
    run = tmp_path / "run"
    run.mkdir()
    (run / O.CONFIG).write_text((out / O.CONFIG).read_text())
    h.to_parquet(run / CK.HISTORY)
    sub = EV.first_iterations(run, 2)
    best = RE.load_best(sub)
    assert sub == run / "first_2" and (sub / O.CONFIG).read_text() == (out / O.CONFIG).read_text()
    assert (best["best"]["iteration"], best["best"]["loss"]) == (1, 2.0)
    assert best["all_tuned_params"]["v_a"] == pytest.approx(h.v_a[3])
    assert RE.load_best(EV.first_iterations(run, 3))["best"]["loss"] == 1.0  # not the fallen 0.5
    for bad in ("0", "4"):
        assert EV.main([str(run), "--first", bad]) == 2
        assert "--first must be an iteration count from 1 to the run's 3" in capsys.readouterr().err


def test_evaluate_on_every_group_and_both_engines(random_run, capsys):
    out, _ = random_run
    assert EV.main([str(out), "--horizon", "0.3"]) == 0
    df = pd.read_csv(out / "evaluation.csv")
    assert set(df["params"]) == set(EV.SETS) and set(df["group"]) == set(EV.GROUPS)
    held = tomllib.loads((out / O.CONFIG).read_text())["evaluate"]
    assert (df[df.group == "held_out"].scenarios == len(held["names"]) + 1).all()  # the names and one drawn partner
    assert (df[df.group == "partners"].scenarios == 8).all()
    assert (df[df.group == "turning"].scenarios == len(S.TURNING_GRID)).all()
    assert df[df.params == "paper"].burden_vs_paper.abs().max() == pytest.approx(0.0)
    paper_rows = df[df.params == "paper"]
    assert (paper_rows.upright == paper_rows.scenarios - paper_rows.falls).all()
    per = pd.read_csv(out / "evaluation_scenarios.csv")  # the group table's rows are means over these
    assert len(per) == df.scenarios.sum()
    for (grp, name), rows in per.groupby(["group", "params"]):
        row = df[(df.group == grp) & (df.params == name)].iloc[0]
        assert len(rows) == row.scenarios and rows.force_rms.mean() == pytest.approx(row.force_rms, rel=1e-12)
        assert rows.force_peak.max() == pytest.approx(row.force_peak, rel=1e-12) and rows.falls.sum() == row.falls
    assert not per.duplicated(["group", "scenario", "params"]).any()  # one row per scenario and set
    terms = [c for c in per.columns if c.startswith("term_")]  # the weighted terms the loss column sums
    assert {"term_relative_burden", "term_stability", "term_fall"} <= set(terms)  # the CPU default's weights
    np.testing.assert_allclose(per[terms].sum(axis=1), per.loss, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(df[terms].sum(axis=1), df.loss, rtol=1e-9, atol=1e-12)
    engines = pd.read_csv(out / "engines.csv")
    assert set(engines.engine) == {"mjx", "c"} and set(engines.params) == {"table_iv", "paper", "tuned"}
    for name in ("table_iv", "paper", "tuned"):  # float64, the same closed loop: the engines agree
        pair = engines[engines.params == name].set_index("engine")
        assert pair.loc["mjx", "force_rms"] == pytest.approx(pair.loc["c", "force_rms"], rel=1e-6)
    text = capsys.readouterr().out
    assert "never_reconfigures" in text and "the engines agree" in text
    assert EV.format_new_falls(per) in text  # the per-scenario falls check, printed
    for picture in ("paper_vs_tuned.png", "tuned.gif"):  # from the evaluation's own rollouts
        assert (out / picture).stat().st_size > 0


@pytest.fixture(scope="session")
def gradient_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "gradient"
    r = _tune([*COMMON, "--method", "gradient", "--iterations", str(ITERATIONS), "--out", str(out), "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    return out, r


@pytest.mark.slow
def test_the_gradient_run_moves_downhill_and_reports_skips(gradient_run):
    out, r = gradient_run
    h = _history(out)
    assert len(h) == ITERATIONS * STARTS
    s0 = h[h.start == 0]
    first = s0.iloc[0]
    assert first.wheel_kp == pytest.approx(900.0) and first.v_a == pytest.approx(0.06)  # start 0: the paper's gains
    assert s0.wheel_kp.nunique() == ITERATIONS  # every step changed the gains
    assert s0.loss.iloc[-1] < s0.loss.iloc[0]
    assert f"0 of {ITERATIONS * STARTS} updates skipped" in r.stderr
    assert np.all(np.isfinite(h.grad_norm)) and (h.dropped == 0).all()


def _wait_for_iterations(out, n, proc, timeout=900):
    t0 = time.time()
    while True:
        assert proc.poll() is None, proc.communicate()
        try:
            with open(out / CK.CHECKPOINT, "rb") as f:
                if pickle.load(f)["iteration"] >= n:
                    return
        except (OSError, EOFError, pickle.UnpicklingError):
            pass
        if time.time() - t0 > timeout:  # a hang guard, not a speed check
            pytest.fail("no checkpoint reached the iterations waited for: the subprocess hangs")
        time.sleep(0.05)


def _kill_mid_run_then_resume(args, out):
    """A tuning run of `args` into `out`, SIGKILLed after its first checkpointed iteration (and
    before its last), then resumed to its end."""
    proc = subprocess.Popen([*TUNE, *args, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ)
    _wait_for_iterations(out, 1, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    done = CK.load(out)["iteration"]
    assert 1 <= done < ITERATIONS, "the kill must land mid-run"
    again = _tune(["--resume", str(out), "--no-evaluate", "--no-progress"], timeout=900)
    assert again.returncode == 0, again.stderr


@pytest.mark.slow
def test_sigkill_then_resume_equals_the_uninterrupted_run(gradient_run, tmp_path):
    ref_out, _ = gradient_run
    out = tmp_path / "killed"
    _kill_mid_run_then_resume([*COMMON, "--method", "gradient", "--iterations", str(ITERATIONS), "--no-evaluate"], out)
    h, ref = _history(out), _history(ref_out)
    assert list(zip(h.iteration, h.start)) == list(zip(ref.iteration, ref.start))  # each iteration exactly once
    cols = ["loss", "wheel_kp", "imp_k", "v_a", "alpha", "grad_norm", "force_rms"]
    np.testing.assert_allclose(h[cols].to_numpy(), ref[cols].to_numpy(), rtol=1e-9, atol=1e-12)
    assert json.loads((out / RE.BEST).read_text())["tuned"] == pytest.approx(RE.load_best(ref_out)["tuned"])


@pytest.mark.slow
def test_cmaes_sigkill_then_resume_equals_the_uninterrupted_run(tmp_path):
    """CMA-ES on the C engine (the CPU default's method and engine) killed mid-run, then resumed:
    each iteration once, every candidate and loss as the uninterrupted run's (its search state, the
    sampler's included, comes back from the checkpoint)."""
    args = [*COMMON, "--method", "cmaes", "--popsize", "4", "--iterations", str(ITERATIONS), "--no-evaluate"]
    ref_out, out = tmp_path / "whole", tmp_path / "killed"
    r = _tune([*args, "--out", str(ref_out)])
    assert r.returncode == 0, r.stderr
    _kill_mid_run_then_resume(args, out)
    h, ref = _history(out), _history(ref_out)
    assert list(zip(h.iteration, h.start)) == list(zip(ref.iteration, ref.start))
    cols = ["loss", *P.TUNABLE, "force_rms", "balance_rms"]
    np.testing.assert_array_equal(h[cols].to_numpy(), ref[cols].to_numpy())
