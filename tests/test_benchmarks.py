"""The benchmark scripts run once at a tiny size, so that they cannot rot (no timing is asserted)."""
import json

import pandas as pd
import pytest

from benchmarks import grad_check, throughput


@pytest.mark.slow
def test_throughput_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "t.json"
    # float64, the suite's precision: the script sets JAX's precision for the whole process
    args = ["--batches", "2", "--c-batches", "2", "--grad-batches", "", "--open-loop-batches", "2", "--horizon", "0.05",
            "--precision", "float64", "--out", str(out)]
    assert throughput.main(args) == 0
    rows = json.loads(out.read_text())
    assert [r["mode"] for r in rows] == ["forward", "c-closed-loop", "mjx-open-loop", "c-rollout"]
    assert all(r["batch"] == 2 and r["steps_per_s"] > 0 and r["horizon_steps"] == 50 for r in rows)
    assert pd.read_parquet(tmp_path / "t.parquet")["mode"].tolist() == [r["mode"] for r in rows]


@pytest.mark.slow
def test_grad_check_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "g.json"
    assert grad_check.main(["--horizons", "0.02,0.04", "--params", "wheel_kp,v_a", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["steps"] for r in rows] == [20, 40]
    assert all(r["finite"] and r["cosine"] > 0.99 for r in rows)
