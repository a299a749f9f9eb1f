"""The tuner's gradient over the paper's whole scenario (the acceptance of the tuning issue): one
candidate, one scenario, the tuner's default parameters, coordinates and method (reverse mode over
the full 50 s task): finite, and a small step against it lowers the loss of a plain forward
rollout in MuJoCo's C engine.

The check runs in a fresh process (this file as a script), as the CLIs' tests run theirs:
XLA:CPU's compiler died (SIGSEGV) compiling this gradient twice inside a long-lived pytest worker
that had compiled other tests' programs, and never in a fresh process."""
import json
import os
import subprocess
import sys

import pytest


def check(out_path: str) -> None:
    """The gradient, and the forward losses along it, written to out_path as JSON."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from conftest import tuner_config  # also the suite's precision (float64) and cache set-up
    from tune import problem as PR
    from twmm_jax import human, sim
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    robot = rb.load()
    cfg = tuner_config(params=list(P.TUNABLE), horizon=0.0, starts=1)
    problem = PR.build(cfg, robot, scenarios=S.build(S.SetSpec(names=("paper",)), float(robot.geometry.gravity)))
    z0 = jnp.asarray(problem.z0)
    n = problem.n_steps
    steps = [0.0, 0.01, 0.03]

    def candidates(direction):
        return jnp.stack([z0 - s * direction for s in steps])

    sc, ref = problem.scenarios.scenarios, problem.reference
    g = jax.jit(problem.gradient)(z0, sc, ref)
    grad = np.asarray(g.grad)
    finite = bool(g.finite) and bool(np.all(np.isfinite(grad)))
    losses = []
    if finite and np.linalg.norm(grad) > 0:  # the problem's own forward: the C engine (tuner_config's)
        direction = jnp.asarray(grad / np.linalg.norm(grad))
        losses = [float(x) for x in np.asarray(problem.evaluate_batch(candidates(direction), sc, ref).loss)]
    with open(out_path, "w") as f:
        json.dump({"n_steps": n, "paper_steps": sim.n_steps_for(robot, human.duration(human.scenario("paper"))),
                   "finite": finite, "dropped": int(g.dropped), "loss": float(g.loss),
                   "grad_norm": float(np.linalg.norm(grad)), "losses": losses}, f)


@pytest.mark.slow
def test_tuner_gradient_over_the_whole_paper_scenario_points_downhill(tmp_path):
    """One candidate, the paper's scenario, the tuner's default method (reverse mode, every tunable
    parameter: the default set, in its coordinates) over the whole task: finite, and a small step against it lowers
    the loss of a plain forward rollout (C engine, float64)."""
    out = tmp_path / "gradient.json"
    r = subprocess.run([sys.executable, __file__, str(out)], capture_output=True, text=True, timeout=3600,
                       env=os.environ)
    assert r.returncode == 0, r.stderr[-4000:]
    res = json.loads(out.read_text())
    assert res["n_steps"] == res["paper_steps"]  # the whole task
    assert res["finite"] and res["dropped"] == 0
    losses = res["losses"]
    assert losses[0] == pytest.approx(res["loss"], rel=1e-6)  # the C engine's forward loss is the gradient's
    assert min(losses[1:]) < losses[0], f"no descent along -g: {losses}"


if __name__ == "__main__":
    check(sys.argv[1])
