"""The benchmark scripts run once at a tiny size, so that they cannot rot (no timing is asserted)."""
import json

import pandas as pd

from benchmarks import throughput


def test_throughput_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "t.json"
    # float64, the suite's precision: the script sets JAX's precision for the whole process
    args = ["--batches", "2", "--grad-batches", "", "--open-loop-batches", "2", "--horizon", "0.05",
            "--precision", "float64", "--out", str(out)]
    assert throughput.main(args) == 0
    rows = json.loads(out.read_text())
    assert [r["mode"] for r in rows] == ["forward", "mjx-open-loop", "c-rollout"]
    assert all(r["batch"] == 2 and r["steps_per_s"] > 0 and r["horizon_steps"] == 50 for r in rows)
    assert pd.read_parquet(tmp_path / "t.parquet")["mode"].tolist() == [r["mode"] for r in rows]
