"""The tuner's gradient over the paper's whole scenario (the acceptance of the tuning issue): one
candidate, one scenario, the tuner's default parameters, coordinates and method (reverse mode over
the full 50 s task): finite, and a small step against it lowers the loss of a plain forward
rollout in MuJoCo's C engine. Its own file so that the suite's workers can run it beside the rest
of test_grad.py."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twmm_jax import grad as G
from twmm_jax import human, sim
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

from conftest import tuner_config


@pytest.mark.slow
def test_tuner_gradient_over_the_whole_paper_scenario_points_downhill(robot):
    """One candidate, the paper's scenario, the tuner's default method (reverse mode, its default
    parameters, its coordinates) over the whole task: finite, and a small step against it lowers
    the loss of a plain forward rollout (C engine, float64)."""
    from tune import config as C
    from tune import problem as PR
    from twmm_jax import batch as B

    cfg = tuner_config(params=list(C.DEFAULT_PARAMS), horizon=0.0, starts=1)
    problem = PR.build(cfg, robot, scenarios=S.build(S.SetSpec(names=("paper",)), 9.8))
    z0 = jnp.asarray(problem.z0)
    n = problem.n_steps
    assert n == sim.n_steps_for(robot, human.duration(human.scenario("paper")))
    steps = [0.0, 0.01, 0.03]

    def candidates(direction):
        zs = [z0 - s * direction for s in steps]
        return P.stack([G.with_values(problem.base, problem.names, PR.to_theta(problem, z)) for z in zs])

    # The forward check is compiled ahead of the 50 s gradient: XLA:CPU's compiler once died
    # (SIGSEGV) compiling it in a worker that held the gradient's program and ~8.6 GB.
    forward = jax.jit(jax.vmap(B.make_set_evaluate(robot, n, engine="c"), in_axes=(0, None)))
    forward = forward.lower(candidates(jnp.zeros_like(z0)), problem.scenarios.scenarios).compile()
    g = jax.jit(problem.gradient)(z0)
    assert bool(g.finite) and int(g.dropped) == 0
    grad = np.asarray(g.grad)
    losses = np.asarray(forward(candidates(jnp.asarray(grad / np.linalg.norm(grad))), problem.scenarios.scenarios).loss)
    assert losses[0] == pytest.approx(float(g.loss), rel=1e-6)
    assert min(losses[1:]) < losses[0], f"no descent along -g: {losses}"
