"""twmm_jax.exported: a traced program kept on disk is jax.jit's program, traced once."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import exported as X


class Pair(NamedTuple):
    a: jax.Array
    b: jax.Array


def _counted(scale):
    """fn(pair, x) -> Pair, and a list that grows each time Python traces fn."""
    traces = []

    def fn(p: Pair, x):
        traces.append(1)
        return Pair(a=jnp.sin(p.a) * x * scale, b=p.b @ p.b.T + x)

    return fn, traces


def _args(n=3):
    return Pair(a=jnp.linspace(0.0, 1.0, n), b=jnp.arange(n * 2.0).reshape(n, 2)), jnp.asarray(2.0)


def test_an_exported_program_gives_jits_outputs_in_its_tree(tmp_path):
    fn, traces = _counted(1.5)
    got = X.jit(fn, "pair", {"scale": 1.5}, tmp_path)(*_args())
    want = jax.jit(fn)(*_args())
    assert isinstance(got, Pair)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-14, atol=1e-14)
    assert len(list(tmp_path.glob("pair-*" + X.SUFFIX))) == 1


def test_a_second_process_traces_nothing_and_gets_the_same_bits(tmp_path):
    fn, traces = _counted(1.5)
    first = X.jit(fn, "pair", {"scale": 1.5}, tmp_path)(*_args())
    n = len(traces)
    again = X.jit(fn, "pair", {"scale": 1.5}, tmp_path)  # a new wrapper: what a new process builds
    second = again(*_args())
    assert len(traces) == n  # read from the file, not traced
    for f, s in zip(first, second):
        np.testing.assert_array_equal(f, s)


def test_another_configuration_or_shape_is_another_program(tmp_path):
    fn, traces = _counted(1.5)
    X.jit(fn, "pair", {"scale": 1.5}, tmp_path)(*_args())
    other, _ = _counted(3.0)
    out = X.jit(other, "pair", {"scale": 3.0}, tmp_path)(*_args())  # the closure's config is in the key
    np.testing.assert_allclose(out.a, jax.jit(other)(*_args()).a, rtol=1e-14)
    X.jit(fn, "pair", {"scale": 1.5}, tmp_path)(*_args(4))  # another shape
    assert len(list(tmp_path.glob("pair-*" + X.SUFFIX))) == 3


def test_an_unreadable_file_is_exported_again(tmp_path):
    fn, traces = _counted(1.5)
    X.jit(fn, "pair", {"scale": 1.5}, tmp_path)(*_args())
    (path,) = tmp_path.glob("pair-*" + X.SUFFIX)
    path.write_bytes(b"partial")
    out = X.jit(fn, "pair", {"scale": 1.5}, tmp_path)(*_args())
    np.testing.assert_allclose(out.b, jax.jit(fn)(*_args()).b, rtol=1e-14)
    assert path.stat().st_size > len(b"partial")


def test_no_directory_is_plain_jit():
    fn, _ = _counted(1.5)
    out = X.jit(fn, "pair", {}, None)(*_args())
    np.testing.assert_array_equal(out.a, jax.jit(fn)(*_args()).a)


def test_the_key_holds_the_code_and_the_arguments():
    args = _args()
    assert X.key_of("f", {"k": 1}, args) == X.key_of("f", {"k": 1}, args)
    assert X.key_of("f", {"k": 1}, args) != X.key_of("f", {"k": 2}, args)
    assert X.key_of("f", {"k": 1}, args) != X.key_of("g", {"k": 1}, args)
    assert X.key_of("f", {"k": 1}, args) != X.key_of("f", {"k": 1}, (args[0], jnp.asarray(2.0, jnp.float32)))
    assert len(X.code_digest()) == 64


def test_the_models_digest_tells_the_variants_apart(robot):
    from twmm_jax import robot as rb

    assert X.model_digest(robot.mj_model) == X.model_digest(rb.load().mj_model)  # a loaded model: the same bytes
    assert X.model_digest(robot.mj_model) != X.model_digest(rb.load(variant="ideal").mj_model)


def test_the_controllers_step_exported_equals_jits(robot, tmp_path):
    """The project's own program, float64: exported and jitted agree to round-off (XLA fuses the
    exported module on its own, so not bit for bit)."""
    from twmm_jax import control, human, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    ctrl = control.make(robot)
    sensors = rb.sense(robot, rb.mjx_data(robot, sim.rest_qpos(robot)))
    params = P.as_arrays(P.PAPER)
    state = ctrl.init(params, sensors, jnp.array([0.0, 0.0, -human.OBJECT_WEIGHT]))
    got = X.jit(ctrl.step, "controller_step", {"design": "default"}, tmp_path)(params, state, sensors)
    want = jax.jit(ctrl.step)(params, state, sensors)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("writes", [True, False])
def test_the_cli_cache_decides_where_programs_are_kept(writes, monkeypatch):
    """Beside the compilation cache where this process writes it (the CLIs); nowhere where it
    only reads it (this suite, conftest.py)."""
    import pathlib

    from twmm_jax import precision

    monkeypatch.setattr(precision, "_read_only", not writes)
    cache = pathlib.Path(jax.config.jax_compilation_cache_dir)
    assert precision.exported_dir() == (cache / "exported" if writes else None)


def test_a_program_export_refuses_runs_as_jit_with_a_warning(tmp_path):
    """A host callback has no exported form: the program is traced as jax.jit's, and says so."""
    def fn(x):
        return jax.pure_callback(lambda a: np.asarray(a) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    with pytest.warns(UserWarning, match="callback_twice is traced in every process"):
        out = X.jit(fn, "callback_twice", {}, tmp_path)(jnp.arange(3.0))
    np.testing.assert_array_equal(out, [0.0, 2.0, 4.0])
    assert not list(tmp_path.glob("*" + X.SUFFIX))


def test_twmm_jax_no_export_turns_it_off(monkeypatch):
    from twmm_jax import precision

    monkeypatch.setattr(precision, "_read_only", False)
    monkeypatch.setenv("TWMM_JAX_NO_EXPORT", "1")
    assert precision.exported_dir() is None
