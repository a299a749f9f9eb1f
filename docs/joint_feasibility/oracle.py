"""An upper bound, not a result: CMA-ES tuned on the judged sets themselves (the paper's scenario, the
held-out set and the partner range), to ask whether any gains inside the tuner's bounds meet the
issue's targets on all of them at once. A training set can only do worse on sets it does not see.

The score is the issue's targets as hinges, each scenario over its own length on MuJoCo's C engine
in float64, against the working gains (P.PAPER) on the same scenarios: the RMS |F_hum| of the
paper's scenario over the working gains', plus the held-out set's total over theirs; 10 a fall
anywhere; (peak - theirs) / 5 N where the paper's or the held-out set's peak passes theirs, and
(peak - 25 N) / 5 N where the partner range's passes 25 N; 30 x the relative excess of the balance
deviation (the paper's scenario's, the held-out set's mean) over theirs; 10 x (V end / V moving
- 0.5) on the paper's scenario where it passes 0.5 (the held-out holds are too short for any gains
to reconfigure in).
CMA-ES (seed 0, 16 a generation, sigma 0.5) starts from the CPU default's tuned gains
(docs/tune_cpu_guard/best_params.json). Writes best.json after every generation.

    python docs/joint_feasibility/oracle.py 10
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
GENERATIONS = int(sys.argv[1]) if len(sys.argv) > 1 else 12
POP = 16
robot = rb.load()
gravity = float(robot.geometry.gravity)
SETS = {"paper": S.build(S.SetSpec(), gravity), "held_out": S.build(S.held_out(n_random=2), gravity),
        "partners": S.partner_range(gravity)}
RUNS = {k: c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, st.duration)) for k, st in SETS.items()}
ROWS = {k: [sim.n_steps_for(robot, d) // sim.DECIMATION for d in st.durations] for k, st in SETS.items()}
names = [n for n in P.DEFAULT_TUNED if n != "follow_yaw"]  # the sixteen it ran with, before the yaw following
low = np.array([C.DEFAULT_BOUNDS[n][0] for n in names])
high = np.array([C.DEFAULT_BOUNDS[n][1] for n in names])
start = json.loads((HERE.parent / "tune_cpu_guard" / "best_params.json").read_text())["tuned"]


def metrics(params_list):
    """{set: Metrics with leading axes (candidates, scenarios)} for a list of Params."""
    ps = P.stack([P.as_arrays(p) for p in params_list])
    return {k: B.evaluation_over_rows(c_loop.over_set(RUNS[k], ps, st.scenarios), robot.dt * sim.DECIMATION, ROWS[k]).metrics
            for k, st in SETS.items()}


working = {k: jax.tree.map(lambda a: a[0], m) for k, m in metrics([P.PAPER]).items()}


def summary(m, i):
    """The targets' figures of candidate i against the working gains."""
    p, h, r = (jax.tree.map(lambda a: a[i], m[k]) for k in ("paper", "held_out", "partners"))
    return {"paper_rms": float(p.force_rms[0] / working["paper"].force_rms[0] - 1),
            "held_out_rms": float(h.force_rms.sum() / working["held_out"].force_rms.sum() - 1),
            "paper_peak": float(p.force_peak[0]), "held_out_peak": float(h.force_peak.max()),
            "partner_peak": float(r.force_peak.max()),
            "falls": {k: int(x.fell.sum()) for k, x in (("paper", p), ("held_out", h), ("partners", r))},
            "balance_paper": float(p.balance_rms[0]), "balance_held_out": float(h.balance_rms.mean()),
            "v_ratio_paper": float(p.v_ratio[0])}


def score(m):
    p, h, r = m["paper"], m["held_out"], m["partners"]
    burden = p.force_rms[:, 0] / working["paper"].force_rms[0] + h.force_rms.sum(1) / working["held_out"].force_rms.sum()
    falls = p.fell.sum(1) + h.fell.sum(1) + r.fell.sum(1)
    peak = (np.maximum(r.force_peak.max(1) - 25.0, 0.0) + np.maximum(p.force_peak.max(1) - working["paper"].force_peak.max(), 0.0)
            + np.maximum(h.force_peak.max(1) - working["held_out"].force_peak.max(), 0.0)) / 5.0
    balance = (np.maximum(p.balance_rms.mean(1) / working["paper"].balance_rms.mean() - 1, 0)
               + np.maximum(h.balance_rms.mean(1) / working["held_out"].balance_rms.mean() - 1, 0))
    config = np.maximum(p.v_ratio[:, 0] - 0.5, 0.0)
    return burden + 10 * falls + peak + 30 * balance + 10 * config


print(f"working gains: paper {working['paper'].force_rms[0]:.2f} N, held out total {working['held_out'].force_rms.sum():.2f} N, "
      f"falls {int(working['held_out'].fell.sum())} held out and {int(working['partners'].fell.sum())} on the partner range")
es = cma.CMAEvolutionStrategy(T.to_z(np.array([start[n] for n in names]), low, high), 0.5,
                              {"popsize": POP, "seed": 0, "verbose": -9})
best, t0 = None, time.time()
for g in range(GENERATIONS):
    zs = es.ask()
    thetas = np.asarray(T.to_params(np.asarray(zs), low, high))
    m = metrics([P.PAPER._replace(**dict(zip(names, map(float, t)))) for t in thetas])
    s = score(m)
    es.tell(zs, list(s))
    i = int(np.argmin(s))
    if best is None or s[i] < best["score"]:
        best = {"generation": g, "score": float(s[i]), **summary(m, i), "params": dict(zip(names, map(float, thetas[i])))}
        (HERE / "best.json").write_text(json.dumps(best, indent=1))
    b = best
    print(f"generation {g} ({time.time() - t0:.0f} s): best score {b['score']:.3f}: paper {b['paper_rms']:+.0%}, "
          f"held out {b['held_out_rms']:+.0%}, peaks {b['paper_peak']:.1f}/{b['held_out_peak']:.1f}/{b['partner_peak']:.1f} N, "
          f"falls {b['falls']}, balance {b['balance_paper']:.4f}/{b['balance_held_out']:.4f} rad "
          f"(working {working['paper'].balance_rms[0]:.4f}/{working['held_out'].balance_rms.mean():.4f}), "
          f"V ratio {b['v_ratio_paper']:.2f}", flush=True)
