"""python -m benchmarks.grad_check: the default (reverse) gradient against central finite
differences on the full paper scenario, float64, at three parameter points; one table."""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.grad_check")
    ap.add_argument("--horizon", type=float, default=None, help="seconds simulated (default: the whole scenario)")
    ap.add_argument("--rel-step", type=float, default=1e-5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    from twmm_jax import precision

    precision.set_precision("float64")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import grad as G
    from twmm_jax import human, sim
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    robot = rb.load()
    sc = human.scenario("paper")
    n = sim.n_steps_for(robot, sc)
    if args.horizon is not None:
        n = min(n, int(round(args.horizon / robot.dt)))
    n -= n % 10
    names = tuple(f for f in P.FIELDS if f != "q0_weight")
    points = {
        "paper": P.PAPER,
        "softer": P.PAPER._replace(wheel_kp=600.0, wheel_kv=45.0, imp_k=150.0, alpha=120.0, v_a=0.1, g_dob=40.0),
        "stiffer": P.PAPER._replace(posture_kp=1200.0, imp_m=1.5, imp_d=30.0, follow_m=8.0, config_kp=5e3, g_rob=80.0),
    }
    loss = G.make_loss(robot, n, names, decimation=10)
    batched_loss = jax.jit(jax.vmap(loss, in_axes=(0, None, None)))
    gradient = jax.jit(G.make_gradient(loss, "reverse"))
    rows = []
    for point, params in points.items():
        base = P.as_arrays(params)
        theta = G.values_of(base, names)
        t0 = time.perf_counter()
        g = jax.block_until_ready(gradient(theta, base, sc))
        t_grad = time.perf_counter() - t0
        h = args.rel_step * jnp.abs(theta)
        eye = jnp.diag(h)
        values = batched_loss(jnp.concatenate([theta + eye, theta - eye]), base, sc)
        fd = np.asarray((values[: len(names)] - values[len(names):]) / (2 * h))
        ad = np.asarray(g.grad)
        sens_fd, sens_ad = np.asarray(theta) * fd, np.asarray(theta) * ad
        floor = 1e-4 * np.max(np.abs(sens_fd))
        for name, a, f in zip(names, sens_ad, sens_fd):
            rel = abs(a - f) / abs(f) if f != 0 else float("inf")
            rows.append(dict(point=point, param=name, ad=float(a), fd=float(f), rel_err=rel,
                             ok=bool(abs(a - f) <= 0.05 * abs(f) + floor), grad_s=round(t_grad, 2)))
        print(f"{point}: gradient in {t_grad:.1f} s (compilation included for the first point); loss {float(g.loss):.5f}", flush=True)
    device = jax.devices()[0]
    print(f"device {device.platform}:{getattr(device, 'device_kind', '')}, horizon {n} steps, float64; "
          "dL/dlog(theta), reverse mode vs central differences")
    print(f"{'point':<9}{'parameter':<16}{'AD':>13}{'FD':>13}{'rel err':>10}{'ok':>4}")
    for r in rows:
        print(f"{r['point']:<9}{r['param']:<16}{r['ad']:>13.5g}{r['fd']:>13.5g}{r['rel_err']:>10.2e}{'y' if r['ok'] else 'n':>4}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
