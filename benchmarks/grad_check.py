"""python -m benchmarks.grad_check: the tuner's gradient against central finite differences as the
horizon grows, on the paper's scenario (and optionally randomised partners), one table.

One rollout to the longest horizon gives the loss of every prefix of it (the loss of the task cut
at each horizon), and reverse mode differentiates that vector at once (jax.jacrev: one compiled
program for every horizon), through MJX in the current precision. Central differences of the same
prefix losses come from float64 rollouts on MuJoCo's C engine (which agrees with MJX to ~1e-15 in
float64 and is ~100x faster on a CPU). Per horizon and scenario: the gradient's norm (dL/dlog
theta), whether it is finite, the differences' norm, their cosine, the worst relative error, and
whether a small step against the gradient lowers the forward loss (a descent direction).

    python -m benchmarks.grad_check --horizons 0.5,1,2,4,9.33,0 --precision float32
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.grad_check")
    ap.add_argument("--horizons", default="0.5,1,2,4,9.33,0", help="seconds (0: the whole scenario)")
    ap.add_argument("--precision", default="float64", choices=("float32", "float64"),
                    help="of the gradient (the differences are always float64)")
    ap.add_argument("--params", default="", help="comma-separated tuned parameters (default: every tunable one)")
    ap.add_argument("--n-random", type=int, default=0, help="randomised partners beside the paper's scenario")
    ap.add_argument("--truncate-every", type=int, default=0, help="stop gradients every N trace rows (0: never)")
    ap.add_argument("--rel-step", type=float, default=1e-5)
    ap.add_argument("--descent-step", type=float, default=0.02, help="step along -g/|g| in log(theta)")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    command = "python -m benchmarks.grad_check " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_precision(args.precision)
    precision.enable_compilation_cache()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import cost, human, sim
    from twmm_jax import devices as D
    from twmm_jax import grad as G
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    robot = rb.load()
    names = G.check_tunable(tuple(x for x in args.params.split(",") if x) or P.TUNABLE)
    sset = S.build(S.SetSpec(names=("paper",), n_random=args.n_random), float(robot.geometry.gravity))
    full = human.duration(human.scenario("paper"))
    horizons = sorted({sim.n_steps_for(robot, float(x) if float(x) > 0 else full) for x in args.horizons.split(",") if x})
    n = horizons[-1]
    rows_at = [h // sim.DECIMATION for h in horizons]
    base = P.as_arrays(P.PAPER)
    theta = G.values_of(base, names)
    device = D.describe(jax.devices()[:1])

    def prefix_losses(trace):
        return jnp.stack([cost.loss(jax.tree.map(lambda a, r=r: a[:r], trace)) for r in rows_at])

    rollout = sim.make_rollout(robot, n, engine="mjx", checkpoint=True, truncate_every=args.truncate_every or None)

    def losses(log_theta, sc):
        return prefix_losses(rollout(G.with_values(base, names, jnp.exp(log_theta)), sc))

    jac = jax.jit(jax.vmap(jax.jacrev(losses), in_axes=(None, 0)))  # (S, H, d): dL(T)/dlog theta
    t0 = time.perf_counter()
    sens = np.asarray(jax.block_until_ready(jac(jnp.log(theta), sset.scenarios)), float)
    t_grad = time.perf_counter() - t0
    fd, f0, descent = _differences(robot, n, names, base, theta, sset, sens, prefix_losses, args)
    out = []
    for s in range(sset.size):
        for j, steps in enumerate(horizons):
            ad, d = sens[s, j], fd[s, j]
            finite = bool(np.all(np.isfinite(ad)))
            cos = float(ad @ d / (np.linalg.norm(ad) * np.linalg.norm(d) + 1e-300)) if finite else float("nan")
            floor = 1e-3 * np.max(np.abs(d))
            rel = np.abs(ad - d) / (np.abs(d) + floor)
            out.append(dict(device=device, precision=args.precision, horizon_s=steps * robot.dt, steps=steps,
                            scenario=sset.labels[s], finite=finite, grad_norm=float(np.linalg.norm(ad)),
                            fd_norm=float(np.linalg.norm(d)), cosine=cos,
                            max_rel_err=float(np.max(rel)) if finite else float("nan"),
                            worst_param=names[int(np.nanargmax(rel))] if finite else "-", loss=float(f0[s, j]),
                            descent=bool(descent[s, j]), jacobian_s=round(t_grad, 1), command=command))
            print(json.dumps(out[-1]), flush=True)
    print(f"device {device}; gradient reverse mode in {args.precision} over MJX, differences in float64 on the C engine; "
          f"{len(names)} parameters; dL/dlog(theta); {t_grad:.0f} s for every horizon (compilation included)")
    print(f"{'scenario':<10}{'horizon s':>10}{'finite':>7}{'|g|':>11}{'|g_fd|':>11}{'cosine':>8}{'max rel':>9}  "
          f"{'worst':<14}{'descent':>8}")
    for r in out:
        print(f"{r['scenario']:<10}{r['horizon_s']:>10.2f}{str(r['finite']):>7}{r['grad_norm']:>11.4g}{r['fd_norm']:>11.4g}"
              f"{r['cosine']:>8.3f}{r['max_rel_err']:>9.2e}  {r['worst_param']:<14}{str(r['descent']):>8}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def _differences(robot, n, names, base, theta, sset, sens, prefix_losses, args):
    """Central differences in log(theta) of every prefix loss, in float64 on the C engine, the
    losses there, and whether a step of args.descent_step along -g (per horizon) lowers each."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import grad as G
    from twmm_jax import sim
    from twmm_jax.control import params as P

    with jax.enable_x64(True):
        rollout = sim.make_rollout(robot, n, engine="c")
        base64 = P.as_arrays(base, jnp.float64)
        th = np.asarray(theta, np.float64)
        d = th.size
        n_s, n_h = sens.shape[:2]
        cands = [th]
        for i in range(d):
            for sgn in (1.0, -1.0):
                cands.append(th * np.exp(sgn * args.rel_step * np.eye(d)[i]))
        for s in range(n_s):  # a descent step per (scenario, horizon) from that horizon's gradient
            for j in range(n_h):
                g = np.nan_to_num(sens[s, j])
                cands.append(th * np.exp(-args.descent_step * g / (np.linalg.norm(g) + 1e-300)))
        batch = P.stack([G.with_values(base64, names, jnp.asarray(c)) for c in cands])
        scen = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), sset.scenarios)
        fn = jax.jit(jax.vmap(jax.vmap(lambda p, sc: prefix_losses(rollout(p, sc)), in_axes=(None, 0)), in_axes=(0, None)))
        losses = np.asarray(fn(batch, scen))  # (candidates, S, H)
    f0 = losses[0]
    plus, minus = losses[1:1 + 2 * d:2], losses[2:2 + 2 * d:2]
    fd = np.moveaxis((plus - minus) / (2 * args.rel_step), 0, -1)  # (S, H, d)
    steps = losses[1 + 2 * d:].reshape(n_s, n_h, n_s, n_h)
    descent = np.array([[steps[s, j, s, j] < f0[s, j] for j in range(n_h)] for s in range(n_s)])
    return fd, f0, descent


if __name__ == "__main__":
    sys.exit(main())
