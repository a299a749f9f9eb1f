"""The benchmark scripts run once at a tiny size, so that they cannot rot (no timing is asserted)."""
import json

from benchmarks import throughput


def test_throughput_runs_at_a_tiny_size(tmp_path):
    out = tmp_path / "t.json"
    assert throughput.main(["--batches", "2", "--grad-batches", "", "--horizon", "0.05", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert rows[0]["batch"] == 2 and rows[0]["mode"] == "forward" and rows[0]["steps_per_s"] > 0
