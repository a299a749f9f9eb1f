"""Test-suite set-up: float64 for checks and JAX's persistent compilation cache (outside the repo)."""
import pytest

from twmm_jax import precision

precision.set_precision("float64")
precision.enable_compilation_cache()


@pytest.fixture(scope="session")
def robot():
    """The robot, loaded once for the whole session."""
    from twmm_jax import robot as rb

    return rb.load()
