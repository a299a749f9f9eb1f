"""python -m benchmarks.windows: the windowed gradient (twmm_jax.windows) against central finite
differences of the whole task, per window length W, on one scenario of the CPU default's training
set, at the working paper gains and at a tuned result, in the tuner's coordinates z.

Two stages, which can run on different machines:

    # 1. the windowed gradients on MJX (a GPU, or this CPU for a short scenario), with their timings
    python -m benchmarks.windows grads --scenario 0 --windows 1,4,0 --out grads.json
    # 2. central differences of the whole task's loss on MuJoCo's C engine (float64), the table
    python -m benchmarks.windows table grads.json --out docs/benchmarks/windows_paper.json

`--scenario` indexes the training set of the run whose gains are the second point (`--tuned`,
its config.toml beside it; by default `docs/tune_cpu_no_turns`, the CPU default trained without
turning carries): 0 is the paper's scenario (50.3 s), 1 the first drawn partner. The loss is the
tuner's (its weights, its balance guard against the base gains' own rollout of the scenario). Per
W and point the table gives the gradient's cosine with the differences, the windows dropped
(fallen) of those differentiated, and the loss change of a step of --descent-step along -g/|g| in
z beside the same step along the differences' own direction (the best a unit step can do to first
order): a gradient earns its place where its step lowers the loss about as much. Beside them the
step the hybrid takes (Adam's first from a fresh state: --descent-step times sign(g) in every
coordinate, of norm --descent-step x sqrt(d)).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

DEFAULT_TUNED = "docs/tune_cpu_no_turns/best_params.json"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.windows", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    g = sub.add_parser("grads", help="the windowed gradients on MJX, per window length (stage 1)")
    g.add_argument("--scenario", type=int, default=0, help="index into the CPU default's training set (0: the paper's)")
    g.add_argument("--windows", default="1,4,0", help="window lengths in seconds (0: the whole scenario)")
    g.add_argument("--tuned", default=DEFAULT_TUNED, help="a run's best_params.json: the second point")
    g.add_argument("--precision", default="float64", choices=("float32", "float64"))
    g.add_argument("--horizon", type=float, default=0.0, help="seconds of the scenario (0: all of it; a check run)")
    g.add_argument("--out", required=True, help="JSON, rewritten after each window length")
    t = sub.add_parser("table", help="central differences on the C engine and the table (stage 2)")
    t.add_argument("grads", help="stage 1's JSON")
    t.add_argument("--rel-step", type=float, default=1e-5, help="central differences' step in z")
    t.add_argument("--descent-step", type=float, default=0.05, help="the compared steps' length in z")
    t.add_argument("--out", default=None, help="the table's rows as JSON")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    command = "python -m benchmarks.windows " + " ".join(argv if argv is not None else sys.argv[1:])
    from twmm_jax import precision

    precision.set_precision(args.precision if args.stage == "grads" else "float64")
    precision.enable_compilation_cache()
    return grads(args, command) if args.stage == "grads" else table(args, command)


def problem_for(index: int, tuned: str, horizon: float = 0.0):
    """(cfg, robot, the one-scenario problem, {point: z}) of training scenario `index` of the run
    whose best_params.json is `tuned` (its config.toml beside it), over its first `horizon` seconds
    (0: all of it)."""
    import pathlib
    import tomllib

    import jax
    import numpy as np

    from tune import config as C
    from tune import problem as PR
    from tune import transform as T
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S

    with open(pathlib.Path(tuned).parent / "config.toml", "rb") as f:
        run_cfg = C.saved(tomllib.load(f))
    cfg = C.resolve(C.merge(run_cfg, {"tune": {"horizon": horizon, "engine": "c"}}))
    robot = rb.load()
    full = S.build(C.set_spec(cfg["scenarios"]), float(robot.geometry.gravity))
    if not 0 <= index < full.size:
        raise SystemExit(f"benchmarks.windows: --scenario {index} is not in the training set (0 to {full.size - 1})")
    one = S.ScenarioSet(jax.tree.map(lambda a: a[index:index + 1], full.scenarios), (full.labels[index],),
                        full.durations[index], (full.durations[index],))
    problem = PR.build(cfg, robot, scenarios=one)
    with open(tuned) as f:
        values = json.load(f)["tuned"]
    theta = np.array([float(values[n]) for n in problem.names])
    points = {"paper": np.asarray(problem.z0), "tuned": T.to_z(theta, problem.low, problem.high)}
    return cfg, robot, problem, points


def grads(args, command: str) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from twmm_jax import cost, sim
    from twmm_jax import devices as D
    from twmm_jax import windows as W
    from twmm_jax.control import controller as ctl

    cfg, robot, problem, points = problem_for(args.scenario, args.tuned, args.horizon)
    (_, n_steps), = problem.buckets
    lo, hi = jnp.asarray(problem.low), jnp.asarray(problem.high)
    z = jnp.asarray(np.stack(list(points.values())), jnp.result_type(float))
    scen = jax.tree.map(jnp.asarray, problem.scenarios.scenarios)
    ref = jax.tree.map(jnp.asarray, problem.reference)
    out = {"command": command, "device": D.describe(jax.devices()[:1]), "precision": args.precision,
           "scenario": args.scenario, "horizon": args.horizon, "label": problem.scenarios.labels[0], "n_steps": n_steps,
           "names": list(problem.names), "points": {k: v.tolist() for k, v in points.items()}, "windows": []}
    from tune import transform as T

    for w in [float(x) for x in args.windows.split(",") if x]:
        w_steps = sim.n_steps_for(robot, w) if w > 0 else n_steps
        win = W.make(robot, n_steps, w_steps, problem.names, weights=cost.LossWeights(**cfg["weights"]),
                     design=ctl.Design(**cfg["controller"]), transform=lambda x: T.to_params(x, lo.astype(x.dtype), hi.astype(x.dtype)))
        forward = jax.jit(jax.vmap(win.forward, in_axes=(0, None, None)))
        gradient = jax.jit(jax.vmap(win.gradient, in_axes=(0, None, None, 0, None)))
        t0 = time.perf_counter()
        forward = forward.lower(z, problem.base, scen).compile()
        t1 = time.perf_counter()
        starts = jax.block_until_ready(forward(z, problem.base, scen))
        t2 = time.perf_counter()
        gradient = gradient.lower(z, problem.base, scen, starts, ref).compile()
        t3 = time.perf_counter()
        g = jax.block_until_ready(gradient(z, problem.base, scen, starts, ref))
        t4 = time.perf_counter()
        row = {"window_s": w_steps * robot.dt, "window_steps": win.window_steps, "n_windows": win.n_windows,
               "forward_compile_s": t1 - t0, "forward_s": t2 - t1, "gradient_compile_s": t3 - t2, "gradient_s": t4 - t3,
               "points": {}}
        for i, name in enumerate(points):
            row["points"][name] = {"loss": float(g.loss[i]), "grad": np.asarray(g.grad[i], float).tolist(),
                                   "finite": bool(g.finite[i]), "windows": int(g.windows[i]), "dropped": int(g.dropped[i]),
                                   "window_norms": np.asarray(g.window_norms[i, 0], float).tolist(),
                                   "window_fell": np.asarray(g.window_fell[i, 0]).tolist(),
                                   "window_kept": np.asarray(g.window_kept[i, 0]).tolist()}
        out["windows"].append(row)
        print(f"W {row['window_s']:g} s ({win.n_windows} windows): forward {row['forward_s']:.2f} s, gradient "
              f"{row['gradient_s']:.2f} s (compilation {row['forward_compile_s']:.1f} and {row['gradient_compile_s']:.1f} s); "
              f"dropped " + ", ".join(f"{k} {v['dropped']}" for k, v in row["points"].items()), flush=True)
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def table(args, command: str) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    with open(args.grads) as f:
        got = json.load(f)
    _, _, problem, points = problem_for(got["scenario"], DEFAULT_TUNED, got["horizon"])
    if list(problem.names) != got["names"]:
        raise SystemExit(f"benchmarks.windows: {args.grads} differentiates {got['names']}, the CPU default {list(problem.names)}")
    scen = jax.tree.map(jnp.asarray, problem.scenarios.scenarios)
    h, step = args.rel_step, args.descent_step
    d = len(problem.names)
    rows = []
    for name, z_list in got["points"].items():
        z = np.asarray(z_list, float)
        grads_w = [np.asarray(r["points"][name]["grad"]) for r in got["windows"]]
        eye = np.eye(d)
        cands = [z] + [z + s * h * eye[i] for i in range(d) for s in (1.0, -1.0)]
        cands += [z - step * g / (np.linalg.norm(g) + 1e-300) for g in grads_w]
        cands += [z - step * np.sign(g) for g in grads_w]  # Adam's first step from a fresh state (the hybrid's)
        t0 = time.perf_counter()
        loss = np.asarray(problem.evaluate_batch(np.stack(cands), scen, problem.reference).loss, float)
        fd = (loss[1:1 + 2 * d:2] - loss[2:2 + 2 * d:2]) / (2 * h)
        best = np.asarray(problem.evaluate_batch((z - step * fd / np.linalg.norm(fd))[None], scen, problem.reference).loss, float)[0]
        seconds = time.perf_counter() - t0
        n_w = len(grads_w)
        for r, g, after, adam in zip(got["windows"], grads_w, loss[1 + 2 * d:1 + 2 * d + n_w], loss[1 + 2 * d + n_w:]):
            p = r["points"][name]
            rows.append({"scenario": got["label"], "point": name, "window_s": r["window_s"], "n_windows": r["n_windows"],
                         "dropped": p["dropped"], "windows": p["windows"], "loss": p["loss"], "loss_c": float(loss[0]),
                         "grad_norm": float(np.linalg.norm(g)), "fd_norm": float(np.linalg.norm(fd)),
                         "cosine": float(g @ fd / (np.linalg.norm(g) * np.linalg.norm(fd) + 1e-300)),
                         "descent": float(after - loss[0]), "fd_descent": float(best - loss[0]),
                         "adam_descent": float(adam - loss[0]),
                         "gradient_s": r["gradient_s"], "forward_s": r["forward_s"], "device": got["device"],
                         "precision": got["precision"], "differences_s": seconds, "command": command,
                         "grads_command": got["command"]})
    print(f"{got['label']}: windowed gradients on {got['device']} ({got['precision']}, MJX), central differences "
          f"(step {h:g} in z) on the C engine in float64; steps of {step:g} in z")
    print(f"{'point':<7}{'W s':>7}{'windows':>8}{'dropped':>8}{'cosine':>8}{'|g|':>10}{'|g_fd|':>10}"
          f"{'dL along -g':>12}{'along -fd':>11}{'Adam step':>10}{'grad s':>8}")
    for r in rows:
        print(f"{r['point']:<7}{r['window_s']:>7.2f}{r['n_windows']:>8}{r['dropped']:>8}{r['cosine']:>8.3f}{r['grad_norm']:>10.3g}"
              f"{r['fd_norm']:>10.3g}{r['descent']:>12.4f}{r['fd_descent']:>11.4f}{r['adam_descent']:>10.4f}"
              f"{r['gradient_s']:>8.1f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
