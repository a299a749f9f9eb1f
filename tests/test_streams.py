"""twmm_jax.streams: a batch cut over processes gives what one process gives (a closed form, and the
tuner's own forward on MuJoCo's C engine), with a worker's failure raised here."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import streams as ST


def affine_recipe(scale):
    """fn(x, shift) = scale * x + shift and its row sums (x a dict batch), jitted."""
    return jax.jit(lambda x, shift: {"y": scale * x["a"] + shift, "s": jnp.sum(x["a"], axis=1)})


def failing_recipe():
    """fn fails in a worker process only (this process's part succeeds)."""
    import multiprocessing

    def fn(x):
        if multiprocessing.parent_process() is not None:
            raise FloatingPointError("a worker's own error")
        return x
    return fn


def test_parts_over_processes_equal_the_closed_form_with_padding():
    x = {"a": np.arange(21.0).reshape(7, 3)}  # 7 rows in 3 parts: padded to 9, the pad dropped
    run = ST.Streams(affine_recipe, (2.0,), streams=3)
    try:
        out = run(x, 0.5)
    finally:
        run.close()
    assert set(out) == {"y", "s"} and out["y"].shape == (7, 3)
    np.testing.assert_array_equal(out["y"], 2.0 * x["a"] + 0.5)
    np.testing.assert_array_equal(out["s"], x["a"].sum(axis=1))
    assert jax.config.jax_enable_x64 and out["y"].dtype == np.float64  # the worker took this process's precision


def test_a_workers_error_is_raised_here_with_its_traceback():
    run = ST.Streams(failing_recipe, (), streams=2)
    with pytest.raises(RuntimeError, match="(?s)worker process failed.*FloatingPointError: a worker's own error"):
        run(np.zeros((2, 1)))
    assert run._workers == []  # stopped: a later call starts new ones
    np.testing.assert_array_equal(ST.Streams(failing_recipe, (), streams=1)(np.ones((2, 1))), np.ones((2, 1)))


def test_bad_stream_counts_and_ragged_batches_are_errors():
    with pytest.raises(ValueError, match="streams must be a positive"):
        ST.Streams(affine_recipe, (1.0,), streams=0)
    with pytest.raises(ValueError, match="leading sizes"):
        ST.Streams(affine_recipe, (1.0,), streams=1)({"a": np.zeros((2, 3)), "b": np.zeros(3)}, 0.0)


@pytest.mark.slow  # two compilations of the closed loop, one after the other (~130 s here): opt-in code
def test_the_tuners_forward_in_two_processes_equals_one_on_the_c_engine():
    """tune.methods' black-box forward (C engine, 20 ms of the paper's scenario, three candidates):
    two streams against this process alone, every recorded metric and the loss."""
    from tests.conftest import tuner_config
    from tune import methods as M
    from tune import problem as PR
    from twmm_jax import robot as rb

    cfg = tuner_config(horizon=0.02)
    problem = PR.build(cfg, rb.load())
    z = problem.z0[None] + 0.3 * np.random.default_rng(0).normal(size=(3, problem.z0.size))
    alone = jax.device_get(M.forward_recipe(cfg)(z, problem.scenarios.scenarios, problem.reference))
    run = ST.Streams(M.forward_recipe, (cfg,), streams=2)
    try:
        split = run(z, problem.scenarios.scenarios, problem.reference)
    finally:
        run.close()
    np.testing.assert_allclose(split[0], alone[0], rtol=1e-12)
    for name, value in alone[1].items():
        np.testing.assert_allclose(split[1][name], value, rtol=1e-12, atol=1e-15, err_msg=name)


def sleeping_recipe():
    """fn sleeps in a worker process (a part that takes long), returns at once here."""
    import multiprocessing
    import time

    def fn(x):
        if multiprocessing.parent_process() is not None:
            time.sleep(120)
        return x
    return fn


_KILLED_PARENT = """
import sys, numpy as np
sys.path[:0] = {path!r}
from twmm_jax import streams as ST
from tests.test_streams import sleeping_recipe
run = ST.Streams(sleeping_recipe, (), streams=2)
run._start(1)
print("worker", run._workers[0][0].pid, flush=True)
run(np.zeros((2, 1)))
"""


def test_a_killed_parent_leaves_no_worker_behind():
    """SIGKILL the process that started the streams while its worker is in the middle of a part: the
    worker ends within seconds (it watches its parent), not after its part."""
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", _KILLED_PARENT.format(path=sys.path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = ""
    while not line.startswith("worker "):  # mujoco's import may print first
        line = proc.stdout.readline()
        if not line:
            pytest.fail(f"the parent did not start its worker: {proc.communicate(timeout=60)[1][-2000:]}")
    worker = int(line.split()[1])
    time.sleep(2.0)  # the worker has its part and sleeps in it (or is still starting: it watches from its start)
    assert _running(worker)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and _running(worker):
        time.sleep(0.2)
    if _running(worker):
        os.kill(worker, signal.SIGKILL)
        pytest.fail("the worker outlived its killed parent by 10 s")


def _running(pid: int) -> bool:
    """Whether pid is a live process (gone or a zombie awaiting its reaper is not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
