"""The sweep command: spaces, the Parquet dataset against single rollouts, kill and resume with a
real subprocess, sharding over 4 forced host devices, and one-line errors."""
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from sweeps import __main__ as cli
from sweeps import dataset
from sweeps import run as R
from sweeps import space as SP
from sweeps import summarize as SU
from twmm_jax import batch as B
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

HORIZON = 1.0  # s: a chunk of 16 rows takes seconds on the C engine here, time to kill a run mid-way
ROWS = 64
MJX_HORIZON = 0.05  # s: the MJX rows (slow tier): MJX steps ~100 robot-steps/s batched on this CPU
MJX_ROWS = 16


def _space(**kw):
    raw = {"design": "sobol", "rows": ROWS, "seed": 3, "horizon": HORIZON,
           "params": {"wheel_kp": {"low": 450.0, "high": 1800.0, "scale": "log"},
                      "imp_d": {"low": 10.0, "high": 40.0},
                      "v_a": {"low": 0.02, "high": 0.2}}}
    raw.update(kw)
    return raw


@pytest.fixture(scope="session")
def space_file(tmp_path_factory):
    import tomli_w

    path = tmp_path_factory.mktemp("space") / "space.toml"
    path.write_bytes(tomli_w.dumps(_space()).encode())
    return path


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    """The 64-row sweep run in this process on one device (float64)."""
    out = tmp_path_factory.mktemp("sweep") / "ref"
    summary = R.run(SP.from_dict(_space()), out, chunk_size=16, precision="float64", progress=False, engine="c")
    return out, summary


@pytest.fixture(scope="session")
def mjx_reference(tmp_path_factory):
    """The first MJX_ROWS rows over MJX_HORIZON, on the C engine and on MJX (one device)."""
    root = tmp_path_factory.mktemp("sweep-mjx")
    space = SP.from_dict(_space(rows=MJX_ROWS, horizon=MJX_HORIZON))
    for engine in ("c", "mjx"):
        R.run(space, root / engine, chunk_size=MJX_ROWS, precision="float64", progress=False, engine=engine)
    return root


def _cli(args, env_extra=None, **kw):
    env = {**os.environ, **(env_extra or {})}
    # SIGINT as at a terminal, even where this suite runs with it ignored (a shell's background job)
    return subprocess.Popen([sys.executable, "-m", "sweeps", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint, **kw)


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


# ---- spaces ---------------------------------------------------------------------------------

@pytest.mark.parametrize("design", SP.DESIGNS)
def test_designs_stay_in_range_on_their_scales(design):
    sp = SP.from_dict(_space(design=design, rows=32, params={
        "wheel_kp": {"low": 100.0, "high": 10000.0, "scale": "log", "points": 4},
        "v_a": {"low": 0.02, "high": 0.2, "points": 3}}))
    v = SP.values(sp)
    n = 12 if design == "grid" else 32
    assert SP.n_rows(sp) == n and v["wheel_kp"].shape == (n,)
    assert np.all((v["wheel_kp"] >= 100) & (v["wheel_kp"] <= 1e4)) and np.all((v["v_a"] >= 0.02) & (v["v_a"] <= 0.2))
    if design == "grid":
        np.testing.assert_allclose(np.unique(v["wheel_kp"]), [100, 464.1588834, 2154.4346900, 10000], rtol=1e-6)
    else:  # log scale: about half the points below the geometric middle (1000), not the arithmetic one
        assert 0.25 < np.mean(v["wheel_kp"] < 1000.0) < 0.75


def test_same_space_same_rows_and_id():
    a, b = SP.from_dict(_space()), SP.from_dict(_space())
    assert SP.sweep_id(a) == SP.sweep_id(b)
    np.testing.assert_array_equal(SP.values(a)["imp_d"], SP.values(b)["imp_d"])
    assert SP.sweep_id(a) != SP.sweep_id(SP.from_dict(_space(seed=4)))


def test_default_space_is_valid_and_inside_bounds():
    sp = SP.default_space()
    SP.from_dict(SP.to_dict(sp))  # round trip through the validator
    assert {"v_a", "alpha", "wheel_kp", "imp_k"} <= {a.name for a in sp.axes}


@pytest.mark.parametrize("raw, message", [
    (_space(params={"wheel_kq": {"low": 1.0, "high": 2.0}}), "unknown parameter 'wheel_kq'"),
    (_space(params={"wheel_kp": {"low": 5.0, "high": 5.0}}), "range of wheel_kp is empty or inverted"),
    (_space(params={"wheel_kp": {"low": 50.0, "high": 5.0}}), "range of wheel_kp is empty or inverted"),
    (_space(params={"imp_k": {"low": 0.0, "high": 5.0, "scale": "log"}}), "log range of imp_k must be positive"),
    (_space(params={"imp_k": {"low": 1.0, "high": 5.0, "scale": "cubic"}}), "unknown scale 'cubic'"),
    (_space(design="halton"), "unknown design 'halton'"),
    (_space(colour="red"), "unknown space key 'colour'"),
    (_space(params={}), "names no"),
    (_space(scenarios={"names": ["moon"]}), "unknown scenario 'moon'"),
    (_space(rows=True), "rows must be a positive integer, got True"),
    (_space(horizon=float("inf")), "horizon must be a positive, finite number of seconds, got inf"),
    (_space(scenarios={"n_random": float("inf")}), "n_random must be a non-negative integer, got inf"),
    (_space(scenarios={"mass_range": [0.5, float("inf")]}), "mass_range must be two finite numbers"),
])
def test_bad_space_is_a_one_line_error(raw, message):
    with pytest.raises(ValueError, match=message) as e:
        SP.from_dict(raw)
    assert "\n" not in str(e.value)


def test_cli_errors_come_before_compiling(tmp_path, space_file, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('design = "halton"\n[params.wheel_kp]\nlow = 1.0\nhigh = 2.0\n')
    assert cli.main(["run", "--space", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "unknown design 'halton'" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["run", "--space", str(space_file), "--out", str(blocker / "sub")]) == 2
    assert "cannot write to" in capsys.readouterr().err
    assert cli.main(["run", "--space", str(space_file), "--out", str(tmp_path / "y"), "--chunk-size", "0"]) == 2
    assert "--chunk-size must be a positive number of rows, got 0" in capsys.readouterr().err
    assert cli.main(["run", "--space", str(space_file), "--out", str(tmp_path / "z"), "--horizon", "inf"]) == 2
    assert "--horizon must be a positive, finite number of seconds, got inf" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()  # nothing written


# ---- the dataset ----------------------------------------------------------------------------

def test_sweep_dataset_schema_and_metadata(reference):
    out, summary = reference
    assert summary["rows_written"] == ROWS
    df = pd.read_parquet(out)  # pandas reads the directory as one dataset
    assert sorted(df["row"]) == list(range(ROWS))
    expected = {"sweep_id", "row", "wheel_kp", "imp_d", "v_a", *R.METRIC_COLUMNS, "fell", "status"}
    assert set(df.columns) == expected
    assert set(df["status"]) <= set(dataset.STATUS) and df["fell"].dtype == bool
    meta = json.loads(pq.read_schema(dataset.parts(out)[0]).metadata[dataset.META_KEY])
    for key in ("space", "scenarios", "package", "git_commit", "jax", "mujoco", "device", "date", "sweep_id"):
        assert meta[key], key
    assert meta["space"] == SP.to_dict(SP.from_dict(_space()))


def test_rows_equal_single_rollouts(robot, reference):
    out, _ = reference
    df = dataset.read(out)
    space = SP.from_dict(_space())
    scen = S.build(space.scenarios, float(robot.geometry.gravity))
    evaluate = jax.jit(B.make_set_evaluate(robot, int(round(HORIZON / robot.dt)), engine="c"))
    for i in (0, 37, 63):
        row = df.iloc[i]
        params = P.as_arrays(P.PAPER._replace(wheel_kp=row.wheel_kp, imp_d=row.imp_d, v_a=row.v_a))
        ev = evaluate(params, scen.scenarios)
        assert row.loss == pytest.approx(float(ev.loss), rel=1e-9)
        for m in ("force_rms", "balance_rms", "v_end", "tracking_rms"):
            assert row[m] == pytest.approx(float(getattr(ev.metrics, m)), rel=1e-9, abs=1e-12), m


def test_summarize_from_the_files_alone(reference, tmp_path):
    out, _ = reference
    s = SU.summarize(out)
    assert s["rows"] == ROWS and len(s["pareto"]) >= 1
    ok = s["best"]
    assert ok["loss"].iloc[0] == dataset.read(out).query("status == 'ok'")["loss"].min()
    assert all(p.exists() and p.stat().st_size > 0 for p in s["figures"])
    assert {p.name for p in s["figures"]} >= {"pareto.png", "sensitivity_wheel_kp.png"}
    assert "Pareto front" in SU.report(s)


def _wait_for_parts(out, n, proc, timeout=600):
    t0 = time.time()
    while len(dataset.parts(out)) < n:
        assert proc.poll() is None, proc.communicate()
        if time.time() - t0 > timeout:  # a hang guard, not a speed check
            pytest.fail("no part file appeared: the subprocess hangs")
        time.sleep(0.05)


@pytest.mark.slow
def test_mjx_rows_agree_with_the_c_engines(mjx_reference):
    c, m = dataset.read(mjx_reference / "c"), dataset.read(mjx_reference / "mjx")
    assert list(c["row"]) == list(m["row"]) == list(range(MJX_ROWS))
    np.testing.assert_allclose(m[list(R.METRIC_COLUMNS)].to_numpy(), c[list(R.METRIC_COLUMNS)].to_numpy(),
                               rtol=1e-6, atol=1e-9)
    assert dataset.metadata(mjx_reference / "mjx")["engine"] == "mjx"


@pytest.mark.slow
def test_kill_then_resume_writes_every_row_once(reference, space_file, tmp_path):
    """SIGINT mid-run (the message names --resume), a resumed run SIGKILLed mid-run in turn, and a
    second resume: every row once, equal to the uninterrupted run (three processes, not four)."""
    out = tmp_path / "killed"
    args = ["run", "--space", str(space_file), "--out", str(out), "--chunk-size", "16", "--precision", "float64",
            "--no-progress"]  # the C engine (auto on this CPU), the reference's chunk
    written = 0
    for sig, resume in ((signal.SIGINT, []), (signal.SIGKILL, ["--resume"])):
        proc = _cli(args + resume)
        _wait_for_parts(out, len(dataset.parts(out)) + 1, proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        done = dataset.done_rows(out).size
        assert written < done < ROWS, f"{sig.name} must land mid-run, after a new part"
        written = done
        if sig == signal.SIGINT:
            assert proc.returncode == 130 and "--resume" in err
    again = _cli(args + ["--resume"])
    _, err = again.communicate(timeout=900)
    assert again.returncode == 0, err
    df = dataset.read(out)
    assert list(df["row"]) == list(range(ROWS))  # none twice, none missing
    ref = dataset.read(reference[0])
    np.testing.assert_allclose(df[list(R.METRIC_COLUMNS)].to_numpy(), ref[list(R.METRIC_COLUMNS)].to_numpy(), rtol=1e-9)


def test_resume_into_a_different_space_is_refused(reference, tmp_path, capsys):
    out, _ = reference
    import tomli_w

    other = tmp_path / "other.toml"
    other.write_bytes(tomli_w.dumps(_space(seed=99)).encode())
    assert cli.main(["run", "--space", str(other), "--out", str(out), "--resume", "--precision", "float64",
                     "--engine", "c"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "different space" in errors[0]


@pytest.mark.slow
def test_sharded_over_four_host_devices_gives_the_same_rows(mjx_reference, tmp_path):
    import tomli_w

    space = tmp_path / "space.toml"
    space.write_bytes(tomli_w.dumps(_space(rows=MJX_ROWS, horizon=MJX_HORIZON)).encode())
    out = tmp_path / "sharded"
    proc = _cli(["run", "--space", str(space), "--out", str(out), "--chunk-size", str(MJX_ROWS), "--devices", "4",
                 "--engine", "mjx", "--precision", "float64", "--no-progress"],
                env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=4"})
    _, err = proc.communicate(timeout=1500)
    assert proc.returncode == 0, err
    assert json.loads(pq.read_schema(dataset.parts(out)[0]).metadata[dataset.META_KEY])["device"].startswith("4 x")
    df, ref = dataset.read(out), dataset.read(mjx_reference / "mjx")
    assert list(df["row"]) == list(range(MJX_ROWS))
    # rtol for the metrics, atol for those that are round-off around zero (phi_change: the heading
    # turns by ~1e-19 rad in 0.1 s; the sharded program may sum in another order)
    np.testing.assert_allclose(df[list(R.METRIC_COLUMNS)].to_numpy(), ref[list(R.METRIC_COLUMNS)].to_numpy(),
                               rtol=1e-9, atol=1e-12)


def test_a_sweep_that_died_before_its_first_part_leaves_the_directory_to_any_space(tmp_path):
    """A manifest with no part beside it (the sweep died before its first chunk) holds no rows: another
    space's sweep may take the directory; once a part is written, it may not."""
    from sweeps import dataset

    out = tmp_path / "d"
    dataset.prepare(out, {"sweep_id": "first"}, resume=False)
    dataset.prepare(out, {"sweep_id": "second"}, resume=False)  # no part yet: taken over
    assert json.loads((out / dataset.MANIFEST).read_text())["sweep_id"] == "second"
    (out / "part-00000.parquet").write_bytes(b"")
    with pytest.raises(ValueError, match="holds sweep second of a different space"):
        dataset.prepare(out, {"sweep_id": "third"}, resume=False)
