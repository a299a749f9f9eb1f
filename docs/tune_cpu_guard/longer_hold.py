"""The paper's scenario with a longer hold (PAPER_HOLD + EXTRA s): the human's force and V at the
paper scenario's end (50.3 s) and later, for the working and the tuned gains (C engine, float64).

    python docs/tune_cpu_guard/longer_hold.py docs/tune_cpu_guard/best_params.json 50
"""
import json
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from twmm_jax import c_loop, human, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P
robot = rb.load()
extra = float(sys.argv[2])
sc = human.transport(heading=human.PAPER_HEADING, t_hold=human.PAPER_HOLD + extra)
scen = S.stack([sc], ["paper_long"])
tuned = P.PAPER._replace(**json.load(open(sys.argv[1]))["all_tuned_params"])
n = sim.n_steps_for(robot, scen.duration)
tr = c_loop.over_set(c_loop.make_batch_rollout(robot, n), P.stack([P.as_arrays(P.PAPER), P.as_arrays(tuned)]), scen.scenarios)
for i, name in enumerate(["paper", "tuned"]):
    t = tr.t[i, 0]; f = np.linalg.norm(tr.f_hum[i, 0][:, :2], axis=1); V = tr.manipulability[i, 0]
    for T in (20, 30, 40, 50.3, 60, 70, 80, 90, 100, t[-1]):
        j = min(np.searchsorted(t, T), len(t) - 1)
        print(f"{name:6s} t {t[j]:6.1f} |F| {f[j]:6.2f} N  V {V[j]:.2e}  fell {bool(tr.fallen[i,0][j])}")
    for T0, T1 in ((0, 50.33), (0, t[-1])):
        m = (t <= T1) & (t > T0)
        print(f"{name:6s} RMS|F| over (0, {T1:.1f}] s: {np.sqrt(np.mean(f[m]**2)):.2f} N")
