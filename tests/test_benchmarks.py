"""The benchmark scripts run once at a tiny size, so that they cannot rot (no timing is asserted);
engines_agree's comparison on a hand-made pair."""
import json

import numpy as np
import pandas as pd
import pytest

from benchmarks import c_loop_split, grad_check, throughput, windows


@pytest.mark.slow
def test_throughput_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "t.json"
    # float64, the suite's precision: the script sets JAX's precision for the whole process
    args = ["--batches", "2", "--c-batches", "2", "--grad-batches", "", "--open-loop-batches", "2", "--stepper-batches", "2",
            "--c-loop-batches", "2", "--controller-batches", "2", "--horizon", "0.05",
            "--precision", "float64", "--out", str(out)]
    assert throughput.main(args) == 0
    rows = json.loads(out.read_text())
    assert [r["mode"] for r in rows] == ["forward", "c-closed-loop", "c-host-loop", "c-stepper", "controller",
                                         "mjx-open-loop", "c-rollout"]
    assert all(r["batch"] == 2 and r["steps_per_s"] > 0 and r["horizon_steps"] == 50 for r in rows)
    assert pd.read_parquet(tmp_path / "t.parquet")["mode"].tolist() == [r["mode"] for r in rows]


@pytest.mark.slow
def test_c_loop_split_runs_at_a_tiny_size(capsys):
    assert c_loop_split.main(["--batches", "2", "--steps", "10", "--parts"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "ms/step" in line]
    assert [r.split(" batch")[0].strip() for r in rows] == [
        "in-xla", "in-xla, physics stand-in", "stepper", "host loop", "host loop, two groups", "c_loop, 1 group",
        "c_loop, 2 groups", "controller step",
        "base references", "nominal inertia", "RTOB dT/dq", "chain mass matrix", "arm references", "gravity torques"]


@pytest.mark.slow
def test_grad_check_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "g.json"
    assert grad_check.main(["--horizons", "0.02,0.04", "--params", "wheel_kp,v_a", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["steps"] for r in rows] == [20, 40]
    assert all(r["finite"] and r["cosine"] > 0.99 for r in rows)


def test_engines_agree_compares_the_rows_both_hold():
    from benchmarks import engines_agree as EA

    cols = {m: [1.0, 2.0, 4.0] for m in EA.METRICS}
    a = pd.DataFrame({**cols, "fell": [0.0, 1.0, 0.0]}, index=[0, 1, 2])
    b = a.copy().loc[[0, 1]]
    b.loc[1, "force_rms"] = 2.2  # 10 % off in one row
    b.loc[1, "fell"] = 0.0
    n, falls, stats = EA.compare(a, b)
    assert (n, falls) == (2, 1)
    assert stats["force_rms"][0] == pytest.approx(0.1) and stats["force_rms"][1] == pytest.approx(0.05)
    assert stats["loss"] == (0.0, 0.0)


@pytest.mark.slow
def test_determinism_runs_at_a_tiny_size_and_the_cpu_repeats_bit_for_bit(tmp_path):
    from benchmarks import determinism

    out = tmp_path / "d.json"  # float64, the suite's precision (the script sets it for the process)
    assert determinism.main(["--batch", "2", "--horizon", "0.05", "--repeats", "2", "--precision", "float64",
                             "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert len(rows) == 1 and rows[0]["rows_differing"] == 0 and rows[0]["max_abs_diff"] == 0.0


def test_step_profile_counts_the_kernels_of_each_non_fusion_computation():
    """benchmarks.step_profile's HLO reading, on a module shaped as XLA prints one (a fusion body,
    a loop body whose header carries /*index=N*/ comments, the entry)."""
    from benchmarks.step_profile import kernels_per_computation

    text = """HloModule m
%fused_computation (p: f32[8]) -> f32[8] {
  %p = f32[8]{0} parameter(0)
  ROOT %s = f32[8]{0} sine(%p)
}
%region_0.2 (arg: (s32[], f32[8], f32[8], f32[8], f32[8], /*index=5*/f32[8])) -> (s32[], f32[8]) {
  %arg = (s32[], f32[8]) parameter(0)
  %gte = f32[8]{0} get-tuple-element(%arg), index=1
  %f1 = f32[8]{0} fusion(%gte), kind=kLoop, calls=%fused_computation
  %f2 = f32[8]{0} fusion(%f1), kind=kLoop, calls=%fused_computation
  %c = f32[8]{0} copy(%f2)
  ROOT %t = (s32[], f32[8]) tuple(%gte, %c)
}
ENTRY %main.5 (x: f32[8]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  %w = (s32[], f32[8]) while(%x), condition=%cond, body=%region_0.2
  ROOT %r = f32[8]{0} get-tuple-element(%w), index=1
}
"""
    per = kernels_per_computation(text)
    assert per == {"region_0.2": {"fusion": 2, "copy": 1}, "main.5": {"while": 1}}


@pytest.mark.slow
def test_windows_runs_at_a_tiny_size_and_its_whole_window_is_the_differences(tmp_path):
    """Both stages on 0.1 s of a drawn partner: a window as long as the task is the full gradient,
    so its cosine with central differences of the C engine's loss is 1; the half windows' is less."""
    grads, table = tmp_path / "g.json", tmp_path / "t.json"
    assert windows.main(["grads", "--scenario", "1", "--horizon", "0.1", "--windows", "0.05,0", "--out", str(grads)]) == 0
    assert windows.main(["table", str(grads), "--out", str(table)]) == 0
    rows = json.loads(table.read_text())
    assert [(r["point"], r["n_windows"]) for r in rows] == [("paper", 2), ("paper", 1), ("tuned", 2), ("tuned", 1)]
    assert all(r["cosine"] > 0.999 for r in rows if r["n_windows"] == 1)
    assert all(np.isfinite(r["adam_descent"]) for r in rows)  # the hybrid's sign step, beside -g/|g|
    assert all(r["dropped"] == 0 and r["descent"] < 0 for r in rows)


def test_without_mirrored_samples_pycma_asks_an_injected_candidate_first():
    """methods_clock's reading of histories written before their `injected` column (the GPU
    default's 256 candidates; pycma mirrors samples below 6, and the injected one goes elsewhere)."""
    import cma

    from benchmarks import methods_clock

    es = cma.CMAEvolutionStrategy([0.0] * 5, 0.3, {"popsize": 8, "seed": 3, "verbose": -9})
    z = np.asarray(es.ask())
    es.tell(list(z), list((z ** 2).sum(axis=1)))
    x = z[0] - 0.01
    es.inject([x], force=True)
    assert np.abs(np.asarray(es.ask())[methods_clock.INJECTED] - x).max() < 1e-12


def test_methods_clock_reads_histories_and_times_each_runs_final_best(tmp_path, capsys):
    from benchmarks import methods_clock

    def write(name, method, losses, iter_s):
        run = tmp_path / name
        run.mkdir()
        rows, elapsed = [], 0.0
        for it, (ls, dt) in enumerate(zip(losses, iter_s)):
            elapsed += dt
            for start, loss in enumerate(ls):
                rows.append({"method": method, "iteration": it, "start": start, "loss": loss, "finite": True,
                             "fell": 1.0 if loss > 50 else 0.0, "elapsed_s": elapsed, "iter_s": dt,
                             "windows": 4 if method == "hybrid" and start == 0 else 0, "dropped": 0,
                             **({"injected": float(it > 0 and start == 2)} if name == "hybrid_s0" else {})})
        pd.DataFrame(rows).to_parquet(run / "history.parquet")
        return run

    old = methods_clock.rows(write("hybrid_s9", "hybrid", [[2.0, 3.0], [2.2, 1.9]], [10.0, 5.0]))
    assert old[1]["injected"] == 2.2  # a history without the column: pycma's first candidate
    hybrid = write("hybrid_s0", "hybrid", [[2.0, 3.0, 99.0], [1.5, 2.5, 4.0]], [10.0, 5.0])
    cmaes = write("cmaes_s0", "cmaes", [[2.0, 3.0, 4.0], [1.8, 2.2, 2.4], [1.2, 9.0, 99.0]], [1.0, 1.0, 1.0])
    rows = methods_clock.rows(hybrid)
    assert [r["best_so_far"] for r in rows] == [2.0, 1.5]  # the fallen candidate (99) never counts
    assert rows[1]["injected"] == 4.0 and rows[1]["parent"] == 2.0  # the column's candidate against the last best
    assert methods_clock.time_to(methods_clock.rows(cmaes), 1.5) == 3.0
    assert np.isnan(methods_clock.time_to(rows, 1.2))
    assert methods_clock.main([str(hybrid), str(cmaes)]) == 0
    assert "hybrid_s0" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not a run directory"):
        methods_clock.main([str(tmp_path / "missing")])


def test_hybrid_line_rescores_the_runs_step_at_other_lengths(tmp_path, robot):
    """benchmarks.hybrid_line on a hybrid history of the short task: the step it reads is the run's
    (parent to injected, in the search's coordinates), and each fraction's loss is the C engine's
    at that point of the line."""
    from benchmarks import hybrid_line
    from tests.conftest import tuner_config
    from tune import optimize as OPT
    from tune import problem as PR
    from tune import transform as T

    run = tmp_path / "hybrid_s0"
    run.mkdir()
    cfg = tuner_config(method="hybrid", popsize=2)
    OPT._write_config(run, cfg)
    problem = PR.build(cfg, robot)
    z0 = np.asarray(problem.z0) + 0.05
    step = 0.1 * np.random.default_rng(0).normal(size=z0.size)
    theta = lambda z: dict(zip(problem.names, np.asarray(T.to_params(z, problem.low, problem.high))))  # noqa: E731
    rows = [{"method": "hybrid", "iteration": it, "start": i, **theta(z), "loss": 1.0 + i, "windows": int(it == 0 and i == 0),
             "injected": float(it == 1 and i == 1)} for it, pair in enumerate([(z0, z0 - 0.3), (z0 + 0.2, z0 + step)])
            for i, z in enumerate(pair)]
    pd.DataFrame(rows).to_parquet(run / "history.parquet")
    (parent_it, zp, zi, *_), = hybrid_line.steps(run, problem)
    assert parent_it == 1
    np.testing.assert_allclose(zp, z0, atol=1e-9)
    np.testing.assert_allclose(zi - zp, step, atol=1e-9)
    got = pd.DataFrame(hybrid_line.rescore(run, problem, [0.0, 0.5]))  # what main prints and writes, per run
    want = np.asarray(problem.evaluate_batch(np.stack([z0, z0 + 0.5 * step]), problem.scenarios.scenarios,
                                             problem.reference).loss)
    np.testing.assert_allclose(got["loss"], want, rtol=1e-9)
    assert "c=0.5" in hybrid_line.format_table(got)
    with pytest.raises(SystemExit, match="--fractions"):
        hybrid_line.main([str(run), "--fractions", "nan"])
    with pytest.raises(SystemExit, match="not a run directory"):
        hybrid_line.main([str(tmp_path / "missing")])
    line = pd.DataFrame(rows[:2] + [{**rows[2], "injected": 0.0}] + [{**rows[3], **theta(z0 + m * step), "injected": m, "start": 2 + k}
                                                                      for k, m in enumerate([4.0, 2.0])])
    line.to_parquet(run / "history.parquet")  # tune.step_multiples 2 and 4: the step is the move to either over its multiple
    (_, zp, zi, *_), = hybrid_line.steps(run, problem)
    np.testing.assert_allclose(zi - zp, step, atol=1e-9)


@pytest.mark.slow
def test_warp_forward_runs_the_jax_rows_and_answers_for_warp(tmp_path):
    """benchmarks.warp_forward at a tiny size, in its own process (it sets float32 for the whole
    process): the JAX implementation's closed loop runs; the Warp row either runs within 1e-3 rad
    of it (warp-lang installed) or records why it could not."""
    import subprocess
    import sys

    out = tmp_path / "w.json"
    subprocess.run([sys.executable, "-m", "benchmarks.warp_forward", "--batches", "2", "--steps", "10",
                    "--rows", "closed_loop", "--out", str(out)], check=True, capture_output=True)
    jax_row, warp_row = json.loads(out.read_text())
    assert (jax_row["impl"], warp_row["impl"]) == ("jax", "warp") and jax_row["finite"] and jax_row["steps"] == 10
    if "error" in warp_row:
        assert "warp" in warp_row["error"].lower()
    else:
        assert warp_row["finite"] and warp_row["max_abs_q0_vs_jax_rad"] < 1e-3


def test_trace_cost_counts_the_equations_of_nested_bodies():
    """benchmarks.trace_cost's count: a scan's body and both branches of a cond are counted with
    the equations around them (as make_jaxpr prints them: scan + sin, mul + add = 4; gt,
    convert, cond + neg, mul = 5)."""
    import jax
    import jax.numpy as jnp

    from benchmarks.trace_cost import count_eqns

    scan = lambda x: jax.lax.scan(lambda c, _: (jnp.sin(c) * 2.0, None), x, None, length=3)[0] + 1.0  # noqa: E731
    cond = lambda x: jax.lax.cond(x > 0, lambda y: y * 3.0, lambda y: -y, x)  # noqa: E731
    assert count_eqns(jax.make_jaxpr(scan)(1.0).jaxpr) == 4
    assert count_eqns(jax.make_jaxpr(cond)(1.0).jaxpr) == 5


def test_window_outliers_reduces_saved_windows_as_the_hybrid_does():
    """benchmarks.window_outliers.reduced on hand-made windows of two buckets: factor 0 is the mean over
    the scenarios with a kept window of their kept windows' sums (a fallen window and the one before
    it left out), and a factor below one window's ratio to its bucket's median drops that window
    alone and counts it."""
    from benchmarks import window_outliers as WO

    rng = np.random.default_rng(0)
    g0 = rng.normal(size=(2, 3, 4))  # bucket 0: 2 scenarios x 3 windows x 4 parameters
    g0[1, 2] *= 1e6  # scenario 1's last window explodes
    g1 = rng.normal(size=(1, 3, 4))
    fallen0 = np.zeros((2, 3, 5), bool)  # (scenarios, windows, rows of a window)
    fallen1 = np.zeros((1, 3, 5), bool)
    fallen1[0, 2, 3] = True  # bucket 1's scenario falls in its last window: that and the one before go
    data = {"buckets": 2, "it0_b0_grads": g0, "it0_b0_fallen": fallen0, "it0_b1_grads": g1, "it0_b1_fallen": fallen1}
    rows = lambda b, fallen: (15, 5)  # noqa: E731  # 15 rows a scenario, a fall's onset 5 rows
    got, windows, dropped, exploded = WO.reduced(data, 0, 0.0, rows)
    want = (g0[0].sum(0) + g0[1].sum(0) + g1[0, 0]) / 3
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert (windows, dropped, exploded) == (9, 2, 0)
    got, windows, dropped, exploded = WO.reduced(data, 0, 1e3, rows)
    want = (g0[0].sum(0) + g0[1, :2].sum(0) + g1[0, 0]) / 3
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert (windows, dropped, exploded) == (9, 3, 1)
