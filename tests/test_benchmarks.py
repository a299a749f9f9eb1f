"""The benchmark scripts run once at a tiny size, so that they cannot rot (no timing is asserted)."""
import json

from benchmarks import throughput


def test_throughput_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "t.json"
    # float64, the suite's precision: the script sets JAX's precision for the whole process
    args = ["--batches", "2", "--grad-batches", "", "--horizon", "0.05", "--precision", "float64", "--out", str(out)]
    assert throughput.main(args) == 0
    rows = json.loads(out.read_text())
    assert rows[0]["batch"] == 2 and rows[0]["mode"] == "forward" and rows[0]["steps_per_s"] > 0
