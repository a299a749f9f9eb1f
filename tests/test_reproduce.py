"""python -m twmm_jax.reproduce writes its figures, time series and metrics (a short horizon)."""
import json
import subprocess
import sys

import pyarrow.parquet as pq


def test_reproduce_cli_writes_outputs(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "twmm_jax.reproduce", "--out", str(out), "--horizon", "0.5",
                        "--decimation", "50"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "force_rms" in r.stdout
    table = pq.read_table(out / "timeseries.parquet")
    assert table.num_rows == 10 and "f_hum_x" in table.column_names
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["metrics"]["fell"] == 0.0
    assert sorted(p.name for p in out.glob("*.png")) == [
        "fig10_position.png", "fig11_velocity_k.png", "fig12_human_force.png", "fig13_direction.png",
        "fig14_manipulability.png"]


def test_reproduce_cli_unknown_scenario_is_a_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "twmm_jax.reproduce", "--out", str(tmp_path), "--scenario", "nope"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "'nope'" in r.stderr
