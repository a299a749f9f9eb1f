"""Test-suite set-up: float64 for checks, and JAX's persistent compilation cache (outside the repo)
read but never written by this long-lived process (see precision.enable_compilation_cache); the CLIs
the tests start as subprocesses write it, as a user's runs do."""
import pytest

from twmm_jax import precision
from twmm_jax.control import params as P

precision.set_precision("float64")
precision.enable_compilation_cache(writes=False)


@pytest.fixture(scope="session")
def robot():
    """The robot, loaded once for the whole session."""
    from twmm_jax import robot as rb

    return rb.load()


GRAD_STEPS = 400  # 0.4 s: the human starts pulling at 0.05 s, so every gain already matters
GRAD_NAMES = tuple(n for n in P.FIELDS if n != "q0_weight")  # every tunable field but the IK weight
GRAD_BATCH = 4  # every batched-gradient call has this many items: one compilation for the session


@pytest.fixture(scope="session")
def grad_scenario():
    from twmm_jax import human

    return human.transport(distance=0.3, speed=0.3, t_rest=0.05, t_ramp=0.3, t_hold=0.2)


@pytest.fixture(scope="session")
def batched_gradient(robot):
    """Reverse-mode gradient of the loss over GRAD_NAMES, vmapped over GRAD_BATCH parameter sets
    (shared by test_grad and test_batch: the costliest compilation of the suite, done once)."""
    import jax

    from twmm_jax import grad as G

    loss = G.make_loss(robot, GRAD_STEPS, GRAD_NAMES, decimation=10)
    fn = jax.jit(jax.vmap(G.make_gradient(loss, "reverse"), in_axes=(0, 0, None)))

    def gradient(thetas, bases, sc):
        if thetas.shape[0] != GRAD_BATCH:
            raise ValueError(f"batched_gradient takes {GRAD_BATCH} items, got {thetas.shape[0]}")
        return fn(thetas, bases, sc)

    return loss, gradient
