"""rundir.py and the CLIs' run directories: one run per directory, a lock held for a run's life
(a second process is refused with a one-line error naming the holder; a dead holder blocks
nothing), a resume that refuses an edited configuration or flags that would change the run."""
import os
import pickle
import subprocess
import sys
import time

import pytest

from sweeps import __main__ as sweeps_cli
from tune import checkpoint as CK
from tune import optimize as O
from twmm_jax import rundir


def _holder(directory):
    """A process holding DIR's lock until killed, once it says so."""
    code = ("import sys, time; from twmm_jax import rundir\n"
            "with rundir.held(sys.argv[1]):\n    print('held', flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(directory)], stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:  # (mujoco.mjx may say first that it found no warp)
        if line.strip() == "held":
            return proc
    pytest.fail("the holder exited before taking the lock")


def _errors(capsys):
    return [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]


def test_a_second_process_is_refused_and_a_dead_holder_blocks_nothing(tmp_path):
    proc = _holder(tmp_path)
    try:
        with pytest.raises(ValueError, match=f"in use by process {proc.pid}"):
            with rundir.held(tmp_path):
                pass
    finally:
        proc.kill()
        proc.wait()
    assert (tmp_path / rundir.LOCK).exists()  # the dead holder's file is left, and blocks nothing
    with rundir.held(tmp_path):
        with rundir.held(tmp_path):  # nested in one process: the same lock
            pass


def test_a_resume_while_another_process_holds_the_run_is_refused(tmp_path, capsys):
    (tmp_path / O.CONFIG).write_text("")
    proc = _holder(tmp_path)
    try:
        assert O.main(["--resume", str(tmp_path)]) == 2
    finally:
        proc.kill()
        proc.wait()
    errors = _errors(capsys)
    assert len(errors) == 1 and f"in use by process {proc.pid}" in errors[0]


def test_a_sweep_while_another_process_holds_its_directory_is_refused(tmp_path, capsys):
    proc = _holder(tmp_path)
    try:
        assert sweeps_cli.main(["run", "--out", str(tmp_path), "--rows", "4", "--engine", "c", "--resume"]) == 2
    finally:
        proc.kill()
        proc.wait()
    errors = _errors(capsys)
    assert len(errors) == 1 and f"in use by process {proc.pid}" in errors[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [rundir.LOCK]  # nothing written


@pytest.mark.parametrize("flags, named", [(["--budget", "5"], "--budget"), (["--weights.burden", "2"], "--weights.burden"),
                                          (["--method", "random"], "--method"), (["--out", "x"], "--out")])
def test_a_resume_refuses_flags_that_would_change_the_run(tmp_path, capsys, flags, named):
    assert O.main(["--resume", str(tmp_path), *flags, "--no-progress", "--no-evaluate"]) == 2
    errors = _errors(capsys)
    assert len(errors) == 1 and named in errors[0] and "would change it" in errors[0]
    assert list(tmp_path.iterdir()) == []


def test_a_resume_refuses_an_edited_configuration(tmp_path, capsys):
    (tmp_path / O.CONFIG).write_text("[tune]\nburden = 1.0\n")
    CK.save(tmp_path, {"iteration": 1, "history": [], "config_digest": O.config_digest(tmp_path)})
    (tmp_path / O.CONFIG).write_text("[tune]\nburden = 5.0\n")
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    assert O.main(["--resume", str(tmp_path)]) == 2
    errors = _errors(capsys)
    assert len(errors) == 1 and "was edited after the run started" in errors[0]
    assert pickle.loads((tmp_path / CK.CHECKPOINT).read_bytes())["iteration"] == 1
    after = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir() if p.name != rundir.LOCK}
    assert after == {k: v for k, v in before.items() if k != rundir.LOCK}


def test_each_cli_refuses_the_other_kind_of_run(tmp_path, capsys):
    sweep, tuning = tmp_path / "sweep", tmp_path / "tune"
    sweep.mkdir()
    tuning.mkdir()
    (sweep / rundir.MARKS["sweep"]).write_text("{}")
    (tuning / rundir.MARKS["tuning run"]).write_bytes(b"")
    assert O.main(["--out", str(sweep)]) == 2
    assert sweeps_cli.main(["run", "--out", str(tuning), "--rows", "4", "--engine", "c"]) == 2
    errors = _errors(capsys)
    assert len(errors) == 2 and "holds a sweep" in errors[0] and "holds a tuning run" in errors[1]
    assert sorted(p.name for p in sweep.iterdir()) == ["_sweep.json"] and sorted(p.name for p in tuning.iterdir()) == [
        "checkpoint.pkl"]


def test_each_cli_refuses_a_non_empty_directory_that_is_no_run(tmp_path, capsys):
    """A directory holding someone else's files is refused with a one-line error, and left as it was;
    one holding what a run of that kind writes (here a tuning run's config.toml of a run that died
    before its first checkpoint) is not."""
    other = tmp_path / "thesis"
    other.mkdir()
    (other / "chapter1.tex").write_text("")
    assert O.main(["--out", str(other)]) == 2
    assert sweeps_cli.main(["run", "--out", str(other), "--rows", "4", "--engine", "c"]) == 2
    printed = [line for line in capsys.readouterr().err.splitlines() if line.strip() and "warp" not in line]
    assert len(printed) == 2 and all(e.startswith("error:") and "is not empty (chapter1.tex) and holds no" in e
                                     for e in printed)  # each error alone, no sweep header before it
    assert sorted(p.name for p in other.iterdir()) == ["chapter1.tex"]
    died = tmp_path / "died"
    died.mkdir()
    (died / "config.toml").write_text("")
    rundir.refuse_foreign(died, "tuning run")  # no error: a tuning run's own file
    (died / "part-00000.parquet").write_bytes(b"")
    rundir.refuse_foreign(died, "sweep")
    rundir.refuse_foreign(tmp_path / "absent", "sweep")


def test_two_sweeps_on_one_directory_write_every_row_once(tmp_path):
    """Two real `sweeps run` processes on one directory (the second a --resume, started while the
    first runs): the second is refused with a one-line error naming the first, and the first writes
    its 48 rows, each once."""
    from sweeps import dataset

    out = tmp_path / "sweep"
    args = [sys.executable, "-m", "sweeps", "run", "--out", str(out), "--rows", "48", "--horizon", "0.1",
            "--chunk-size", "8", "--engine", "c", "--no-progress"]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300  # a hang guard, not a speed: the child is killed, not left behind
    while not (out / rundir.LOCK).exists():  # the first holds the directory
        assert first.poll() is None, first.communicate()
        if time.monotonic() > deadline:
            first.kill()
            pytest.fail(f"the first sweep never took its directory: {first.communicate()}")
        time.sleep(0.05)
    second = subprocess.run(args + ["--resume"], capture_output=True, text=True, timeout=300)
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    errors = [line for line in second.stderr.splitlines() if line.startswith("error:")]
    assert second.returncode == 2 and len(errors) == 1 and f"in use by process {first.pid}" in errors[0]
    df = dataset.read(out)
    assert sorted(df["row"]) == list(range(48))  # each once
