"""python tests/data/reference_traces.py: the closed loop's reference traces that
tests/test_controller_traces.py compares the controller against (reference_traces.npz beside this).

Two rollouts on MuJoCo's C engine (twmm_jax.c_loop), float64, each over its own length:
- the working paper gains on the paper's whole scenario (50.33 s; the reconfiguration after the stop);
- a CPU default run's tuned gains (reference_tuned_gains.json, the yaw following on) on a drawn partner of
  the CPU default's training set that turns (scenarios.build with its SetSpec; the first turning one).
Every field of the trace is kept at one row per 0.1 s. Made once with the controller as it was
before its step was rewritten in scalar form (the provenance is in the file's `made_at` entry);
regenerating it with a later controller only checks that controller against itself.
"""
from __future__ import annotations

import json
import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).parent
OUT = HERE / "reference_traces.npz"
TUNED = HERE / "reference_tuned_gains.json"  # a CPU default run's tuned gains (the yaw following on)
KEEP_EVERY = 10  # trace rows (10 ms each) per stored row
PARTNER_SPEC = dict(names=("paper",), n_random=6, seed=0, mass_range=(0.5, 2.5), trajectories="random")


def items():
    """(label, Params, Scenario, n_steps) of the two reference rollouts."""
    import jax
    import numpy as np

    from twmm_jax import human, sim
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    robot = rb.load()
    tuned = P.PAPER._replace(**json.loads(TUNED.read_text()))
    drawn = S.build(S.SetSpec(**PARTNER_SPEC), float(robot.geometry.gravity))
    def turn(i):  # the change of heading of the drawn carry, rad
        v = np.asarray(drawn.scenarios.v_knots[i])
        moving = v[np.linalg.norm(v, axis=1) > 1e-9]
        h = np.arctan2(moving[:, 1], moving[:, 0])
        return float(h.max() - h.min()) if h.size else 0.0

    turning = next(i for i in range(1, drawn.size) if turn(i) > 0.3)
    partner = jax.tree.map(lambda x: x[turning], drawn.scenarios)
    paper = human.scenario("paper")
    return [("paper, working gains", P.PAPER, paper, sim.n_steps_for(robot, human.duration(paper))),
            (f"{drawn.labels[turning]}, tuned gains", tuned, partner,
             sim.n_steps_for(robot, drawn.durations[turning]))]


def run(chosen=None):
    """The traces of `items()` (or of `chosen`), each to its own length: {label: Trace of numpy}."""
    import jax
    import jax.numpy as jnp

    from twmm_jax import c_loop
    from twmm_jax import robot as rb

    chosen = chosen or items()
    loop = c_loop.make_batch_rollout(rb.load(), max(n for *_, n in chosen))
    one = lambda tree: jax.tree.map(lambda x: jnp.asarray(x)[None], tree)  # noqa: E731
    traces = loop.many([(one(p), one(sc), n) for _, p, sc, n in chosen])
    return {label: jax.tree.map(lambda x: x[0, KEEP_EVERY - 1::KEEP_EVERY], tr) for (label, *_), tr in zip(chosen, traces)}


def main() -> int:
    import numpy as np

    from twmm_jax import precision

    precision.set_precision("float64")
    traces = run()
    arrays = {}
    for i, (label, tr) in enumerate(traces.items()):
        arrays[f"label{i}"] = np.array(label)
        for name, value in tr._asdict().items():
            arrays[f"{i}/{name}"] = np.asarray(value)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    np.savez_compressed(OUT, made_at=np.array(commit), **arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size // 1024} KiB) at {commit}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent.parent))
    sys.exit(main())
