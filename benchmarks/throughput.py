"""python -m benchmarks.throughput: closed-loop rollout throughput and gradient cost, one table.

Each row names the device, batch, horizon, precision, mode and the command. Forward rows run the
metrics-only batch path; gradient rows run the reverse-mode gradient of the loss over the tunable
gains (vmapped over the batch), with checkpointed segments.
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.throughput")
    ap.add_argument("--batches", default="1,256,1024,4096", help="comma-separated batch sizes")
    ap.add_argument("--grad-batches", default="256", help="batch sizes for the gradient rows ('' for none)")
    ap.add_argument("--grad-modes", default="reverse", help="comma-separated gradient modes: reverse, forward")
    ap.add_argument("--horizon", type=float, default=None, help="seconds simulated (default: the whole scenario)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args(argv)
    command = "python -m benchmarks.throughput " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_precision(args.precision)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import batch as B
    from twmm_jax import grad as G
    from twmm_jax import human, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    robot = rb.load()
    sc = human.scenario(args.scenario)
    n = sim.n_steps_for(robot, sc)
    if args.horizon is not None:
        n = min(n, int(round(args.horizon / robot.dt)))
    n -= n % 10
    device = jax.devices()[0]
    device_name = f"{device.platform}:{getattr(device, 'device_kind', '')}"

    def peak_memory():
        stats = device.memory_stats() or {}
        return stats.get("peak_bytes_in_use")

    def params_batch(size, seed=0):
        rng = np.random.default_rng(seed)
        base = np.array([float(v) for v in P.PAPER])
        scale = np.exp(0.1 * rng.normal(size=(size, base.size)))
        return P.Params(*[jnp.asarray(c) for c in (base * scale).T])

    rows = []

    def timed(fn, *a):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        return first, time.perf_counter() - t0

    evaluate = B.make_evaluate(robot, n, 10)
    fwd = jax.jit(jax.vmap(evaluate, in_axes=(0, None)))
    for b in [int(x) for x in args.batches.split(",") if x]:
        first, run = timed(fwd, params_batch(b), sc)
        rows.append(dict(device=device_name, batch=b, horizon_steps=n, precision=args.precision, mode="forward",
                         compile_s=round(first - run, 2), run_s=round(run, 3), steps_per_s=b * n / run,
                         peak_bytes=peak_memory(), command=command))
        print(json.dumps(rows[-1]), flush=True)

    names = tuple(f for f in P.FIELDS if f != "q0_weight")
    loss = G.make_loss(robot, n, names, decimation=10)
    for mode in [m for m in args.grad_modes.split(",") if m]:
        grad_fn = jax.jit(jax.vmap(G.make_gradient(loss, mode), in_axes=(0, 0, None)))
        for b in [int(x) for x in args.grad_batches.split(",") if x]:
            pb = params_batch(b, seed=1)
            thetas = jnp.stack([getattr(pb, f) for f in names], axis=1)
            first, run = timed(grad_fn, thetas, pb, sc)
            rows.append(dict(device=device_name, batch=b, horizon_steps=n, precision=args.precision, mode=mode,
                             compile_s=round(first - run, 2), run_s=round(run, 3), steps_per_s=b * n / run,
                             peak_bytes=peak_memory(), command=command))
            print(json.dumps(rows[-1]), flush=True)

    print(f"{'device':<24}{'batch':>7}{'steps':>7}{'prec':>9}{'mode':>9}{'compile s':>11}{'run s':>9}{'steps/s':>14}{'peak GiB':>10}")
    for r in rows:
        peak = f"{r['peak_bytes'] / 2**30:.2f}" if r["peak_bytes"] else "-"
        print(f"{r['device']:<24}{r['batch']:>7}{r['horizon_steps']:>7}{r['precision']:>9}{r['mode']:>9}"
              f"{r['compile_s']:>11.1f}{r['run_s']:>9.2f}{r['steps_per_s']:>14.3g}{peak:>10}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
