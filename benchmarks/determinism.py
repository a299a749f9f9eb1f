"""python -m benchmarks.determinism: does the same input give the same loss bit for bit, and what
does deterministic execution cost?

Evaluates one batch of varied parameter sets on a scenario `--repeats` times in one process and
reports, per repeat after the first: how many rows' losses differ from the first repeat's, the
largest absolute and relative difference, and the run time. `--deterministic` sets XLA's
`--xla_gpu_deterministic_ops=true` (precision.set_deterministic) before JAX starts. On a CPU XLA is
deterministic either way; on a GPU, MJX's scatter-adds and XLA's reductions use atomics whose order
varies, and a chaotic closed loop amplifies a last-bit difference over a long horizon.
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.determinism")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=float, default=None, help="seconds simulated (default: the whole scenario)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--deterministic", action="store_true", help="XLA's deterministic GPU kernels")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    if args.repeats < 2:
        ap.error(f"--repeats must be at least 2, got {args.repeats}")
    command = "python -m benchmarks.determinism " + " ".join(argv if argv is not None else sys.argv[1:])

    from twmm_jax import precision

    precision.set_deterministic(args.deterministic)
    precision.set_precision(args.precision)
    import jax
    import numpy as np

    from twmm_jax import batch as B
    from twmm_jax import devices as D
    from twmm_jax import human, sim
    from twmm_jax import robot as rb
    from benchmarks.throughput import varied_params

    robot = rb.load()
    sc = human.scenario(args.scenario)
    n = sim.n_steps_for(robot, min(human.duration(sc), args.horizon or human.duration(sc)))
    fn = jax.jit(jax.vmap(B.make_evaluate(robot, n), in_axes=(0, None)))
    params = varied_params(args.batch)
    device = D.describe(jax.devices()[:1])

    rows, first = [], None
    for r in range(args.repeats):
        t0 = time.perf_counter()
        ev = jax.block_until_ready(fn(params, sc))
        seconds = time.perf_counter() - t0
        loss = np.asarray(ev.loss, np.float64)
        if first is None:
            first, compile_s = loss, seconds
            continue
        diff = np.abs(loss - first)
        both_finite = np.isfinite(loss) & np.isfinite(first)
        differ = ~((loss == first) | (np.isnan(loss) & np.isnan(first)))
        rel = diff[both_finite] / np.maximum(np.abs(first[both_finite]), 1e-12)
        rows.append(dict(device=device, deterministic=args.deterministic, batch=args.batch, horizon_steps=n,
                         precision=args.precision, repeat=r, rows_differing=int(differ.sum()),
                         max_abs_diff=float(diff[both_finite].max(initial=0.0)),
                         max_rel_diff=float(rel.max(initial=0.0)), median_rel_diff=float(np.median(rel)) if rel.size else 0.0,
                         falls=int((np.asarray(ev.metrics.fell) != 0).sum()), run_s=round(seconds, 3),
                         first_call_s=round(compile_s, 2), steps_per_s=args.batch * n / seconds, command=command))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
