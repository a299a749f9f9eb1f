"""python -m benchmarks.c_loop_many: one generation of the CPU default's search on MuJoCo's C engine,
its length buckets stepped one after the other (as before entry 11) against all in one host loop
(`run.many`, c_loop.over_sets: what tune.problem runs since), alternated in one process
(benchmarks/NOTES.md, 11).

The batches are the CPU default's (tune.config's CPU size: 12 candidates on the paper's whole
scenario and on six drawn partners, `tune.problem.length_buckets`), the candidates the working
gains spread by 20 % (a fixed seed), each bucket run over --fraction of its steps (the same
fraction of each: the loop's mix of a long small batch and a short large one). Prints seconds a
generation-fraction for each way, each repeat, and whether the traces are bit-identical.
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.c_loop_many", description=__doc__.splitlines()[0])
    ap.add_argument("--fraction", type=float, default=0.1, help="of each bucket's steps run (0 < f <= 1)")
    ap.add_argument("--repeats", type=int, default=2, help="alternations of the two ways (after a warm-up of each)")
    args = ap.parse_args(argv)
    if not 0 < args.fraction <= 1 or args.repeats < 1:
        ap.error(f"--fraction must be in (0, 1] and --repeats positive, got {args.fraction} and {args.repeats}")
    command = "python -m benchmarks.c_loop_many " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_precision("float64")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tune import config as C
    from tune import problem as PR
    from twmm_jax import c_loop, devices, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    cfg = C.resolve(C.merge(C.defaults(gpu=False), {"tune": {"engine": "c"}}))
    robot = rb.load()
    problem = PR.build(cfg, robot, with_reference=False)
    popsize = 4 + int(3 * np.log(len(problem.names)))  # CMA-ES's default, as the CPU default's
    rng = np.random.default_rng(0)
    cands = P.stack([P.Params(*[v * s for v, s in zip(P.PAPER, np.exp(0.2 * rng.normal(size=len(P.FIELDS))))])
                     for _ in range(popsize)])
    run = c_loop.make_batch_rollout(robot, problem.n_steps, controller=ctl.make(robot, ctl.Design(**cfg["controller"])))
    jobs = []
    for idx, n in problem.buckets:
        steps = max(sim.DECIMATION, int(round(n * args.fraction / sim.DECIMATION)) * sim.DECIMATION)
        jobs.append((cands, jax.tree.map(lambda a, idx=idx: jnp.asarray(a)[np.asarray(idx)], problem.scenarios.scenarios), steps))
    shape = ", ".join(f"{popsize * len(idx)} items x {steps} steps" for (idx, _), (_, _, steps) in zip(problem.buckets, jobs))

    ways = {"one after the other": lambda: [c_loop.over_set(run, p, s, n_steps=n) for p, s, n in jobs],
            "in one loop (many)": lambda: c_loop.over_sets(run, jobs)}
    got = {name: way() for name, way in ways.items()}  # warm-up: compilation
    same = all(np.array_equal(a, b, equal_nan=True) for ta, tb in zip(*got.values())
               for a, b in zip(jax.tree.leaves(ta), jax.tree.leaves(tb)))
    print(f"{command}\n{devices.describe(jax.local_devices())}, float64; the CPU default's buckets at {args.fraction:g} of their steps: {shape}")
    print(f"traces bit-identical: {same}")
    times = {name: [] for name in ways}
    for _ in range(args.repeats):
        for name, way in ways.items():
            t = time.perf_counter()
            way()
            times[name].append(time.perf_counter() - t)
    for name, ts in times.items():
        print(f"{name:22s} " + "  ".join(f"{t:7.2f} s" for t in ts) + f"   mean {np.mean(ts):.2f} s")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
