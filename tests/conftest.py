"""Test-suite set-up: float64 for checks; JAX's persistent compilation cache (outside the repo) read
but never written by this long-lived process (see precision.enable_compilation_cache); and the few
compiled programs that many tests share, built once per session and called the same way everywhere
(another argument structure would be another compilation):

- `c_rollout`, `mjx_rollout`: one rollout of SHORT_STEPS on each engine (a single robot);
- `c_evaluate`: batch.Batched over make_evaluate on the C engine (every batch test and FD check);
- `tuner_step`: the tuner's own optimiser step (tune.methods.step_fn) vmapped over GRAD_BATCH
  starts on a set of two short scenarios, the suite's one reverse-mode gradient compilation at this
  size (any stacked set of two is an argument of the same program); `forward_gradient` the same
  gradient in forward mode over four parameters.

Tests marked `slow` (the whole paper scenario on MJX, gradients over the whole task, the CLIs'
kill-and-resume runs) form the second tier: `python -m pytest -q -m slow`.
"""
import pytest

from twmm_jax import precision

precision.set_precision("float64")
precision.enable_compilation_cache(writes=False)

SHORT_STEPS = 400  # 0.4 s: the human starts pulling at 0.05 s, so every gain already matters
GRAD_BATCH = 4  # the tuner step's population: one compilation for the session


def short_scenario():
    """0.05 s at rest, then the human walks off 0.1 rad to the side (every test's short task)."""
    from twmm_jax import human

    return human.transport(distance=0.3, speed=0.3, t_rest=0.05, t_ramp=0.3, t_hold=0.2, heading=0.1)


def tuner_config(**tune):
    """The tuner's resolved configuration for the short task: every tunable parameter (the default
    set and the rest), the paper's base."""
    from tune import config as C
    from twmm_jax.control import params as P

    cfg = C.defaults(gpu=False)
    names = list(P.TUNABLE)
    over = {"tune": {"params": names, "horizon": SHORT_STEPS / 1000, "starts": GRAD_BATCH, "optimizer": "sgd",
                     "learning_rate": 1.0, "schedule": "constant", "clip_norm": 1e30, "engine": "c", **tune},
            "scenarios": {"names": ["paper"], "n_random": 0}}
    return C.resolve(C.merge(cfg, over))


@pytest.fixture(scope="session")
def robot():
    """The robot, loaded once for the whole session."""
    from twmm_jax import robot as rb

    return rb.load()


@pytest.fixture(scope="session")
def scenario():
    return short_scenario()


def _rollout(robot, engine):
    """A jitted rollout of SHORT_STEPS always called with an explicit start (the scenario's rest by
    default), so that every call has one argument structure: one compilation."""
    import jax

    from twmm_jax import engine as E
    from twmm_jax import robot as rb
    from twmm_jax import sim

    eng = E.make(robot, engine)
    compiled = jax.jit(sim.make_rollout(robot, SHORT_STEPS, engine=eng))
    rest = rb.rest_qpos_fn(robot)

    def run(params, sc, state0=None):
        if state0 is None:
            state0 = eng.rest(rest(sc.object_weight / robot.geometry.gravity))
        return compiled(params, sc, state0)

    return run


@pytest.fixture(scope="session")
def c_rollout(robot):
    return _rollout(robot, "c")


@pytest.fixture(scope="session")
def mjx_rollout(robot):
    return _rollout(robot, "mjx")


@pytest.fixture(scope="session")
def c_evaluate(robot):
    """Batched(make_evaluate) on the C engine over SHORT_STEPS: call it with (params batch, scenario)."""
    from twmm_jax import batch as B

    return B.Batched(B.make_evaluate(robot, SHORT_STEPS, engine="c"))


def tuner_set():
    """The tuner's set for the short task: the short scenario and the same with a 1.5 x damper of a
    human (two scenarios: the mean over a set, not one rollout, is what the tuner differentiates)."""
    from twmm_jax import scenarios as S

    sc = short_scenario()
    return S.stack([sc, sc._replace(human_d=sc.human_d * 1.5)], ["short", "damped"])


@pytest.fixture(scope="session")
def tuner_problem(robot):
    """The tuner's Problem on the short task (its set: tuner_set)."""
    from tune import problem as PR

    return PR.build(tuner_config(), robot, scenarios=tuner_set())


@pytest.fixture(scope="session")
def tuner_step(tuner_problem):
    """The tuner's own step (reverse mode, its default), vmapped over GRAD_BATCH starts, with plain
    SGD at rate 1 and no clipping: z_new = z - dL/dz, so the update is the gradient itself. Called
    as run(z) on the problem's set, or run(z, scenarios) on another stacked set of two: the same
    program, the suite's one reverse-mode compilation at this size (with its own guard reference:
    run(z, scenarios, reference))."""
    import jax
    import jax.numpy as jnp

    from tune import methods as M

    opt = M.make_optimizer(tuner_config()["tune"])
    step = jax.jit(jax.vmap(M.step_fn(tuner_problem, opt), in_axes=(0, 0, None, None)))

    def run(z, scenarios=None, reference=None):
        if z.shape[0] != GRAD_BATCH:
            raise ValueError(f"tuner_step takes {GRAD_BATCH} starts, got {z.shape[0]}")
        if (scenarios is None) != (reference is None):
            raise ValueError("another set needs its own guard reference (one per scenario), and only it")
        if scenarios is None:
            scenarios, reference = tuner_problem.scenarios.scenarios, tuner_problem.reference
        return step(z, jax.vmap(opt.init)(z), scenarios, jax.tree.map(jnp.asarray, reference))

    return run


# forward mode costs a rollout per parameter; follow_yaw among them so that both problems start it
# where the tuner does (off in the paper's gains, at its range's middle once tuned: T.start_theta)
FORWARD_NAMES = ("wheel_kp", "v_a", "imp_d", "follow_m", "follow_yaw")


@pytest.fixture(scope="session")
def forward_gradient(robot):
    """The tuner's gradient in forward mode (gradient_mode = "forward") over FORWARD_NAMES on the
    same set, one start: run(z) -> grad.Gradient."""
    import jax

    from tune import problem as PR

    problem = PR.build(tuner_config(params=list(FORWARD_NAMES), gradient_mode="forward"), robot, scenarios=tuner_set())
    gradient = jax.jit(problem.gradient)
    return lambda z: gradient(z, problem.scenarios.scenarios, problem.reference)
