"""python -m twmm_jax.reproduce writes its figures, animation, time series and metrics (a short
horizon); python -m twmm_jax.paper_table's Markdown."""
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from PIL import Image

from twmm_jax import paper_table


def test_reproduce_cli_writes_outputs(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "twmm_jax.reproduce", "--out", str(out), "--horizon", "1.0"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "force_rms" in r.stdout and "c engine" in r.stdout  # the C engine on a CPU
    table = pq.read_table(out / "timeseries.parquet")
    assert table.num_rows == 100 and "f_hum_x" in table.column_names
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["metrics"]["fell"] == 0.0 and metrics["manipulability"] == "det"
    assert sorted(p.name for p in out.glob("fig*.png")) == [
        "fig10_position.png", "fig11_velocity_k.png", "fig12_human_force.png", "fig13_direction.png",
        "fig14_manipulability.png"]
    assert (out / "frames.png").stat().st_size > 0
    gif = Image.open(out / "animation.gif")
    assert gif.n_frames >= 20  # one frame per 50 ms of the 1 s run, or finer
    assert gif.info["duration"] <= 50  # the GIF's frame interval in ms of simulated time (not a speed)
    # MuJoCo's own renderer where an OpenGL backend works, else one line that says why not
    if (out / "render.gif").exists():
        render = Image.open(out / "render.gif")
        assert render.size == (320, 240) and render.n_frames == 10  # a frame every 0.1 s of the 1 s run
    else:
        assert "no MuJoCo render: its renderer has no OpenGL backend here" in r.stdout


def test_reproduce_cli_unknown_scenario_is_a_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "twmm_jax.reproduce", "--out", str(tmp_path), "--scenario", "nope"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "'nope'" in r.stderr


@pytest.mark.parametrize("argv, rows", [(["--horizon", "0.5", "--decimation", "100000"], 0),
                                        (["--horizon", "0.001"], 0), (["--horizon", "0.05"], 5)])
def test_a_run_of_too_few_trace_rows_is_a_one_line_error(tmp_path, argv, rows):
    r = subprocess.run([sys.executable, "-m", "twmm_jax.reproduce", "--out", str(tmp_path / "o"), *argv],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    err = [line for line in r.stderr.splitlines() if "warp" not in line]
    assert len(err) == 1 and f"gives {rows} trace row(s)" in err[0] and "at least 10" in err[0]
    assert not (tmp_path / "o").exists()  # nothing simulated, nothing written, not even the directory


def test_paper_table_markdown():
    df = pd.DataFrame([{"V": "det", "robot": "modelled", "gains": "Table IV", "fell": True, "t_fall_s": 7.5,
                        "force_rms_N": 9.3, "force_peak_N": 101.6, "settle_s": np.inf, "v_end_over_moving": 0.99,
                        "k_flips_after_stop": 3, "first_flip_s": 6.2, "max_wheel_torque_Nm": 40.0}])
    lines = paper_table.markdown(df).splitlines()
    assert lines[2] == "| det | modelled | Table IV | yes (7.50) | 9.3 / 101.6 | not settled | 0.990 | 3 (6.20) | 40.0 |"
