"""precision.py: the x64 switch, and the read-only persistent compilation cache of this process."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from twmm_jax import precision


def test_read_only_cache_stays_read_only():
    # conftest asked for writes=False; a CLI's main() run in-process asks again with the default
    path = precision.enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == str(path)
    assert jax.config.jax_persistent_cache_min_compile_time_secs == float("inf")


def test_writes_false_is_for_good(tmp_path):
    # a fresh process: writes on by default, off after writes=False, and still off when asked again
    code = ("import jax; from twmm_jax import precision as p; t = lambda: jax.config.jax_persistent_cache_min_compile_time_secs; "
            f"p.enable_compilation_cache({str(tmp_path)!r}); a = t(); p.enable_compilation_cache(writes=False); b = t(); "
            "p.enable_compilation_cache(); print(a, b, t())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1].split() == ["1.0", "inf", "inf"]  # (mjx may print import notes first)


def test_set_precision():
    assert jnp.zeros(1).dtype == jnp.float64  # conftest's float64
    with pytest.raises(ValueError, match="'float16'"):
        precision.set_precision("float16")


def test_deterministic_sets_xla_flags_before_the_start_and_refuses_after():
    code = ("import os; os.environ['XLA_FLAGS'] = '--xla_dump_to=/dev/null'; from twmm_jax import precision as p; "
            "p.set_deterministic(); print(os.environ['XLA_FLAGS'], p.is_deterministic()); "
            "import jax.numpy as jnp; jnp.ones(1).block_until_ready(); p.set_deterministic(True); "
            "exec('try:\\n p.set_deterministic(False)\\nexcept RuntimeError as e: print(\\'refused\\')')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-2:] == [
        "--xla_dump_to=/dev/null --xla_cpu_use_fusion_emitters=false --xla_gpu_deterministic_ops=true True", "refused"]


@pytest.mark.parametrize("given, expected", [
    ("", "--xla_cpu_use_fusion_emitters=false"),
    ("--xla_dump_to=/dev/null", "--xla_dump_to=/dev/null --xla_cpu_use_fusion_emitters=false"),
    ("--xla_cpu_use_fusion_emitters=true", "--xla_cpu_use_fusion_emitters=true"),  # the user's own choice kept
])
def test_importing_the_package_selects_the_cpu_loop_emitter_unless_told(given, expected):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if given:
        env["XLA_FLAGS"] = given
    r = subprocess.run([sys.executable, "-c", "import os, twmm_jax; print(os.environ['XLA_FLAGS'])"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1] == expected


@pytest.mark.parametrize("flags, jaxlib, expected", [
    ("", (0, 10), "--xla_cpu_use_fusion_emitters=false"),
    ("--xla_dump_to=/dev/null", (0, 9), "--xla_dump_to=/dev/null --xla_cpu_use_fusion_emitters=false"),
    ("", (0, 11), ""),  # XLA there aborts on the flag as unknown
    ("--xla_dump_to=/dev/null", (1, 0), "--xla_dump_to=/dev/null"),
    ("", None, ""),  # no jaxlib metadata: nothing is assumed
    ("--xla_cpu_use_fusion_emitters=true", (0, 10), "--xla_cpu_use_fusion_emitters=true"),
])
def test_the_loop_emitter_flag_only_where_jaxlib_knows_it(flags, jaxlib, expected):
    assert precision.with_cpu_loop_emitter(flags, jaxlib) == expected


def test_jaxlib_version_is_the_installed_one():
    import jaxlib

    assert precision.jaxlib_version() == tuple(int(x) for x in jaxlib.__version__.split(".")[:2])
