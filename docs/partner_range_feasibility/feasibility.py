"""Can gains inside the tuner's bounds carry the partner range's hardest load, 2.5 kg at 0.45 m/s,
without falling? The working gains fall in both of those carries (a human of half and of twice
Tsuji's impedance), 2.1 s in, and so do the CPU default's tuned gains.

CMA-ES (seed 1, 16 candidates a generation, sigma 1 in tune.transform's coordinates, from the
working gains) over the tuner's default parameters and bounds, on MuJoCo's C engine in float64,
minimising the worst |q0| over the two carries plus (peak |F_hum| - 20 N) / 20 N where the peak
passes 20 N (so not falling is not bought by leaving the human to drag the robot). Writes
best.json (the best candidate so far, after every generation) beside this file, then judges the
best on the paper's scenario, the held-out set and the whole partner range.

    python docs/partner_range_feasibility/feasibility.py 10
"""
import json
import pathlib
import sys
import time

import cma
import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from tune import config as C
from tune import transform as T
from twmm_jax import batch as B
from twmm_jax import c_loop, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

HERE = pathlib.Path(__file__).parent
GENERATIONS = int(sys.argv[1]) if len(sys.argv) > 1 else 10
POP, PEAK = 16, 20.0
robot = rb.load()
gravity = float(robot.geometry.gravity)
partners = S.partner_range(gravity)
hard = [i for i, label in enumerate(partners.labels) if label.startswith("carry") and label.endswith("2.5kg")]
carries = jax.tree.map(lambda a: np.asarray(a)[hard], partners.scenarios)
names = [n for n in P.DEFAULT_TUNED if n != "follow_yaw"]  # the sixteen it ran with, before the yaw following
low = np.array([C.DEFAULT_BOUNDS[n][0] for n in names])
high = np.array([C.DEFAULT_BOUNDS[n][1] for n in names])
run = c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, max(partners.durations[i] for i in hard)))


def params_of(theta):
    return P.PAPER._replace(**dict(zip(names, map(float, theta))))


def score(zs):
    thetas = np.asarray(T.to_params(np.asarray(zs), low, high))
    params = P.stack([P.as_arrays(params_of(t)) for t in thetas for _ in hard])
    tr = run(params, jax.tree.map(lambda a: np.concatenate([a] * len(zs)), carries))
    lean = np.max(np.abs(tr.q0), axis=1).reshape(len(zs), len(hard)).max(axis=1)
    peak = np.linalg.norm(tr.f_hum[:, :, :2], axis=2).max(axis=1).reshape(len(zs), len(hard)).max(axis=1)
    fell = tr.fallen[:, -1].reshape(len(zs), len(hard)).any(axis=1)
    return lean + np.maximum(peak - PEAK, 0.0) / PEAK, lean, peak, fell, thetas


print(f"the partner range's {', '.join(partners.labels[i] for i in hard)}; {GENERATIONS} generations of {POP}")
es = cma.CMAEvolutionStrategy(T.to_z(np.array([getattr(P.PAPER, n) for n in names]), low, high), 1.0,
                              {"popsize": POP, "seed": 1, "verbose": -9})
best, t0 = None, time.time()
for g in range(GENERATIONS):
    zs = es.ask()
    s, lean, peak, fell, thetas = score(zs)
    es.tell(zs, list(s))
    i = int(np.argmin(s))
    if best is None or s[i] < best["score"]:
        best = {"generation": g, "score": float(s[i]), "lean_max": float(lean[i]), "force_peak": float(peak[i]),
                "fell": bool(fell[i]), "params": dict(zip(names, map(float, thetas[i])))}
        (HERE / "best.json").write_text(json.dumps(best, indent=1))
    print(f"generation {g}: {int(fell.sum())}/{POP} fall; the best: max|q0| {lean[i]:.3f} rad, peak {peak[i]:.1f} N"
          f" ({time.time() - t0:.0f} s)", flush=True)

print(f"\nthe best (generation {best['generation']}) against the working gains, each scenario over its own length (C engine):")
sets = {"paper": S.build(S.SetSpec(), gravity), "held_out": S.build(S.held_out(n_random=2), gravity), "partners": partners}
both = P.stack([P.as_arrays(P.PAPER), P.as_arrays(P.PAPER._replace(**best["params"]))])
for set_name, st in sets.items():
    tr = c_loop.over_set(c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, st.duration)), both, st.scenarios)
    m = B.evaluation_over_rows(tr, robot.dt * sim.DECIMATION, [sim.n_steps_for(robot, d) // sim.DECIMATION for d in st.durations]).metrics
    for i, who in enumerate(("working", "found")):
        each = " ".join(f"{f:.1f}{'(fell)' if x else ''}" for f, x in zip(m.force_rms[i], m.fell[i]))
        print(f"{set_name:8s} {who:7s} RMS|F| {m.force_rms[i].mean():5.2f} N  peak {m.force_peak[i].max():5.1f} N  "
              f"balance {m.balance_rms[i].mean():.4f} rad  falls {int(m.fell[i].sum())}  per scenario: {each}")
