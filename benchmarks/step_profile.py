"""python -m benchmarks.step_profile: what one step of MJX's closed loop compiles to, and its latency.

    python -m benchmarks.step_profile --batches 1,1024 --steps 200 --out DIR

For the closed loop of `sim.make_rollout(engine="mjx")` (the controller, the human and mjx.step)
vmapped over a batch of the working gains varied by 10 %, jitted: the optimized HLO's
computations, and per computation the instructions that run as their own kernel or thunk (every
instruction of a non-fusion computation except parameter, constant, tuple, get-tuple-element
and bitcast; each fusion is one kernel). The loop's body is the largest such computation: its
count is the kernels a step launches, in sequence (XLA runs one stream). Then the run time per
step at each batch: the same time at batch 1 and at large batches means the step is latency-bound
(launches and their gaps), not arithmetic-bound. Writes DIR/step_profile.json and the HLO text.
"""
from __future__ import annotations

import argparse
import collections
import json
import pathlib
import re
import sys
import time

_FREE = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%[\w.\-]+\s*=\s*.*?\s([\w\-]+)\(")  # "%name = <shape> opcode(" (a tuple shape has spaces)


def kernels_per_computation(hlo_text: str) -> dict[str, collections.Counter]:
    """Per non-fusion computation of an optimized HLO module: a Counter of the opcodes that launch."""
    out, name = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^\s*(?:ENTRY\s+)?%([\w.\-]+) \(.*\{\s*$", line)  # "%name (params) -> shape {"
        if head:
            name = head.group(1)
            out[name] = collections.Counter() if "fused" not in name and "fusion" not in name else None
            continue
        if line.strip() == "}":
            name = None
            continue
        if name is None or out.get(name) is None:
            continue
        m = _INSTR.match(line)
        if m and m.group(1) not in _FREE:
            out[name][m.group(1)] += 1
    return {k: v for k, v in out.items() if v}


def unroll_line_search() -> None:
    """Replace MJX's `solver._while_loop_scan` (its line search's loop: a lax.scan of
    ls_iterations steps, each a lax.cond) by the same scan unrolled, so that XLA sees straight-line
    code instead of a while loop (the same arithmetic; under vmap lax.cond is a select either way)."""
    import jax
    from mujoco.mjx._src import solver

    def while_loop_scan(cond_fun, body_fun, init_val, max_iter):
        def _iter(val):
            val = body_fun(val)
            return val, cond_fun(val)

        def _fun(tup, it):
            val, cond = tup
            return jax.lax.cond(cond, _iter, lambda x: (x, False), val), it

        init = (init_val, cond_fun(init_val))
        return jax.lax.scan(_fun, init, None, length=max_iter, unroll=True)[0][0]

    solver._while_loop_scan = while_loop_scan


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.step_profile", description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,1024", help="comma-separated batch sizes")
    ap.add_argument("--steps", type=int, default=200, help="simulation steps timed (a multiple of 10)")
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--unroll", type=int, default=1, help="steps of a segment per loop iteration (make_rollout's unroll)")
    ap.add_argument("--ls-unroll", action="store_true",
                    help="MJX's line search as straight-line code (its lax.scan unrolled; an experiment, patched here)")
    ap.add_argument("--out", required=True, help="directory for step_profile.json and the HLO text")
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",") if b]
    if not batches or min(batches) < 1 or args.steps < 10 or args.steps % 10:
        ap.error("--batches must be positive integers and --steps a positive multiple of 10")
    from twmm_jax import precision

    precision.set_precision(args.precision)
    import jax
    import jax.numpy as jnp

    from benchmarks.throughput import varied_params
    from twmm_jax import devices as D
    from twmm_jax import human, sim
    from twmm_jax import robot as rb

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = rb.load()
    sc = human.scenario("paper")
    if args.ls_unroll:
        unroll_line_search()
    rollout = sim.make_rollout(robot, args.steps, engine="mjx", unroll=args.unroll)
    run = jax.jit(jax.vmap(lambda p: rollout(p, sc).q0[-1]))
    rows = []
    for b in batches:
        params = varied_params(b)
        t0 = time.perf_counter()
        compiled = run.lower(params).compile()
        compile_s = time.perf_counter() - t0
        text = compiled.as_text()
        (out / f"hlo_batch{b}.txt").write_text(text)
        per = kernels_per_computation(text)
        body, counts = max(per.items(), key=lambda kv: sum(kv[1].values()))
        q0_end = jax.block_until_ready(compiled(params))
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(params))
        run_s = time.perf_counter() - t0
        rows.append({"device": D.describe([jax.devices()[0]]), "batch": b, "steps": args.steps,
                     "precision": args.precision, "unroll": args.unroll, "ls_unroll": args.ls_unroll, "compile_s": round(compile_s, 1),
                     "ms_per_step": 1e3 * run_s / args.steps, "robot_steps_per_s": b * args.steps / run_s,
                     "q0_end_mean": float(jnp.mean(q0_end)), "largest_computation": body, "kernels_in_it": sum(counts.values()),
                     "by_opcode": dict(counts.most_common(12)), "computations": len(per),
                     "largest_five": sorted(((k, sum(v.values())) for k, v in per.items()), key=lambda kv: -kv[1])[:5]})
        print(json.dumps(rows[-1]), flush=True)
        (out / "step_profile.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
