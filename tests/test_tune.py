"""The tuner end to end at a tiny size: its outputs, SIGKILL mid-run then --resume (a real
subprocess) against an uninterrupted run, the black-box baselines on the same rollout budget, and
the held-out evaluation."""
import json
import os
import pickle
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

ITERATIONS, STARTS = 8, 2
COMMON = ["--horizon", "0.1", "--iterations", str(ITERATIONS), "--starts", str(STARTS), "--precision", "float64",
          "--scenarios.n_random", "1", "--evaluate.n_random", "1", "--no-progress"]


TUNE = [sys.executable, "-m", "tune.optimize"]


def _tune(args, timeout=1800):
    """The CLI in a fresh process: it writes the compilation cache (this process only reads it), so
    the runs after the first one here skip compiling the gradient step."""
    return subprocess.run([*TUNE, *args], capture_output=True, text=True, timeout=timeout, env=os.environ)


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "full"
    r = _tune([*COMMON, "--out", str(out), "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    return out


def _history(out):
    return pd.read_parquet(out / CK.HISTORY).sort_values(["iteration", "start"]).reset_index(drop=True)


def test_run_writes_its_outputs(uninterrupted):
    out = uninterrupted
    h = _history(out)
    assert len(h) == ITERATIONS * STARTS
    assert sorted(set(zip(h.iteration, h.start))) == [(i, s) for i in range(ITERATIONS) for s in range(STARTS)]
    for col in ("loss", "burden", "stability", "configuration", "fall", "grad_norm", "iter_s", "elapsed_s",
                "wheel_kp", "v_a", "alpha"):
        assert col in h.columns and np.all(np.isfinite(h[col])), col
    assert np.all(h.rollouts == (h.iteration + 1) * STARTS * 2)  # 2 scenarios: the trained one and 1 drawn
    # start 0 begins at the paper's gains exactly
    first = h[(h.iteration == 0) & (h.start == 0)].iloc[0]
    assert first.wheel_kp == pytest.approx(900.0) and first.v_a == pytest.approx(0.06)
    best = RE.load_best(out)
    assert best["best"]["loss"] == pytest.approx(h[h.fell < 0.5].loss.min())
    assert set(best["tuned"]) == set(best["table_iv"]) == set(best["paper"])
    cfg = tomllib.loads((out / O.CONFIG).read_text())
    assert cfg["tune"]["iterations"] == ITERATIONS and cfg["bounds"]["wheel_kp"] == [90.0, 9000.0]
    for png in ("loss_curves.png", "paper_vs_tuned.png"):
        assert (out / png).stat().st_size > 0


def test_the_optimiser_moves_the_parameters_downhill(uninterrupted):
    h = _history(uninterrupted)
    s0 = h[h.start == 0]
    assert s0.wheel_kp.nunique() == ITERATIONS  # every step changed the gains
    assert s0.loss.iloc[-1] < s0.loss.iloc[0]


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


def test_sigkill_then_resume_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([*TUNE, *COMMON, "--out", str(out), "--no-evaluate"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=os.environ)
    _wait_for_iterations(out, 2, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    done = CK.load(out)["iteration"]
    assert 2 <= done < ITERATIONS, "the kill must land mid-run"
    again = _tune(["--resume", str(out), "--no-evaluate", "--no-progress"], timeout=900)
    assert again.returncode == 0, again.stderr
    h, ref = _history(out), _history(uninterrupted)
    assert list(zip(h.iteration, h.start)) == list(zip(ref.iteration, ref.start))  # each iteration exactly once
    cols = ["loss", "wheel_kp", "imp_k", "v_a", "alpha", "grad_norm", "force_rms"]
    np.testing.assert_allclose(h[cols].to_numpy(), ref[cols].to_numpy(), rtol=1e-9, atol=1e-12)
    assert json.loads((out / RE.BEST).read_text())["tuned"] == pytest.approx(RE.load_best(uninterrupted)["tuned"])


@pytest.mark.parametrize("method", ["cmaes", "random"])
def test_black_box_baselines_spend_the_same_rollout_budget(tmp_path, method):
    out = tmp_path / method
    r = _tune([*COMMON, "--method", method, "--iterations", "6", "--out", str(out), "--no-evaluate"])
    assert r.returncode == 0, r.stderr
    h = _history(out)
    budget = 6 * STARTS * 2  # the gradient run's: iterations x starts x scenarios
    lam = h.groupby("iteration").size().iloc[0]
    assert h.rollouts.max() == (budget // (lam * 2)) * lam * 2 <= budget
    assert h["grad_norm"].isna().all() and h["method"].eq(method).all()
    assert RE.load_best(out)["method"] == method


def test_evaluate_compares_on_held_out_scenarios(uninterrupted, capsys):
    assert EV.main([str(uninterrupted)]) == 0
    df = pd.read_csv(uninterrupted / "evaluation.csv")
    assert set(df["params"]) == set(EV.SETS) and set(df["group"]) == {"trained", "held_out"}
    held = df[df.group == "held_out"]
    assert (held.scenarios == 2).all()  # "short" and one drawn human and object
    paper = df[(df.params == "paper")].iloc[0]
    assert paper.burden_vs_paper == pytest.approx(0.0)
    assert "never_reconfigures" in capsys.readouterr().out
