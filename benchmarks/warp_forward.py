"""python -m benchmarks.warp_forward: MJX's Warp implementation beside its JAX one, forward only.

    python -m benchmarks.warp_forward --batches 1024,16384 --steps 1000 --out FILE.json

On one NVIDIA GPU with warp-lang installed (`mujoco-mjx[warp]`; MJX carries mujoco_warp itself),
for each batch: MuJoCo's physics alone (mjx.step from rest, the motors at zero, vmapped, in one
lax.scan) with `impl="jax"` and `impl="warp"`, then the closed loop of `sim.make_rollout` (the
controller, the human and the physics) on each, around the working gains varied by 10 %
(benchmarks.throughput.varied_params) on the paper's scenario. Each row gives the time a step
(after a first, compiling call; float32, Warp's precision), robot-steps/s and, for the closed loop, how far the Warp engine's
body pitch is from the JAX engine's over the rollout (the same parameters, float32 both). A row that fails records its
error instead, so one call says as much as it can; rows are written to FILE as they come.
The Warp engine (`engine.mjx_engine(robot, "warp")`) is forward only (no gradient through
mujoco_warp's kernels).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
import traceback


def _timed(fn, *args):
    """(compile-and-first-call s, second call s) of a jitted fn."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return first, time.perf_counter() - t0, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.warp_forward", description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1024,16384", help="comma-separated batch sizes")
    ap.add_argument("--steps", type=int, default=1000, help="simulation steps a rollout (a multiple of 10)")
    ap.add_argument("--rows", default="physics,closed_loop", help="which rows: physics, closed_loop")
    ap.add_argument("--out", required=True, help="JSON file of the rows")
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",") if b]
    if not batches or min(batches) < 1 or args.steps < 10 or args.steps % 10:
        ap.error("--batches must be positive integers and --steps a positive multiple of 10")
    from twmm_jax import precision

    precision.set_precision("float32")  # MuJoCo Warp computes in float32
    import jax
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx

    from benchmarks.throughput import varied_params
    from twmm_jax import devices as D
    from twmm_jax import engine as E
    from twmm_jax import human, sim
    from twmm_jax import robot as rb

    robot = rb.load()
    sc = human.scenario("paper")
    device = D.describe([jax.devices()[0]])
    out, rows = pathlib.Path(args.out), []
    engines = {}  # (impl, batch for warp) -> the closed loop's engine (engine.mjx_engine), made once
    naconmax = {b: E.warp_naconmax(robot, b) for b in batches}  # Warp's contact pool for every world of a batch
    pitches = {}  # (impl, batch) -> the closed loop's body pitch, (batch, rows)

    def record(row):
        rows.append({"device": device, **row})
        print(json.dumps(rows[-1]), flush=True)
        out.write_text(json.dumps(rows, indent=1))

    for b in batches:
        for impl in ("jax", "warp"):
            if "physics" in args.rows:
                try:
                    m = mjx.put_model(robot.mj_model, impl=impl)
                    pool = {"naconmax": naconmax[b]} if impl == "warp" else {}
                    d0 = mjx.make_data(robot.mj_model if impl == "warp" else m, impl=impl, **pool)
                    d0 = jax.jit(mjx.forward)(m, d0.replace(qpos=jnp.asarray(robot.mj_model.qpos0, d0.qpos.dtype)))

                    @jax.jit
                    def physics(qpos):
                        def one(q):
                            def body(d, _):
                                return mjx.step(m, d), None
                            return jax.lax.scan(body, d0.replace(qpos=q), None, length=args.steps)[0].qpos
                        return jax.vmap(one)(qpos)

                    q = jnp.tile(jnp.asarray(robot.mj_model.qpos0, d0.qpos.dtype), (b, 1))
                    first, run_s, _ = _timed(physics, q)
                    record({"row": "physics", "impl": impl, "batch": b, "steps": args.steps, "first_call_s": round(first, 1),
                            "ms_per_step": 1e3 * run_s / args.steps, "robot_steps_per_s": b * args.steps / run_s, **pool})
                except Exception as e:  # noqa: BLE001 -- a row that fails says why, and the others still run
                    record({"row": "physics", "impl": impl, "batch": b, "error": f"{type(e).__name__}: {e}"[:2000],
                            "where": traceback.format_exc()[-3000:]})
            if "closed_loop" in args.rows:
                try:
                    key = (impl, b if impl == "warp" else None)
                    if key not in engines:
                        engines[key] = E.mjx_engine(robot, impl, **({"naconmax": naconmax[b]} if impl == "warp" else {}))
                    rollout = sim.make_rollout(robot, args.steps, engine=engines[key])
                    run = jax.jit(jax.vmap(lambda p: rollout(p, sc).q0))
                    first, run_s, q0 = _timed(run, varied_params(b))
                    q0 = np.asarray(q0)
                    pitches[(impl, b)] = q0
                    row = {"row": "closed_loop", "impl": impl, "batch": b, "steps": args.steps, "first_call_s": round(first, 1),
                           "ms_per_step": 1e3 * run_s / args.steps, "robot_steps_per_s": b * args.steps / run_s,
                           "finite": bool(np.isfinite(q0).all()), **({"naconmax": naconmax[b]} if impl == "warp" else {})}
                    if impl == "warp" and ("jax", b) in pitches:
                        row["max_abs_q0_vs_jax_rad"] = float(np.max(np.abs(q0 - pitches[("jax", b)])))
                    record(row)
                except Exception as e:  # noqa: BLE001
                    record({"row": "closed_loop", "impl": impl, "batch": b, "error": f"{type(e).__name__}: {e}"[:2000],
                            "where": traceback.format_exc()[-3000:]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
