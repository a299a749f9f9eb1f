"""Where the held-out `turn`'s force comes from: the human walks 0.25 m/s along W X, then turns 90
degrees and walks 0.375 m along W Y. The platform follows only along its heading (the following
law) and turns only by the configuration control (eq. 34, the manipulability's gradient), so
does it face the new direction? Prints the human's force along and across the platform's heading,
the heading and the object's distance from the human's desired point (the working and the CPU
default's tuned gains), then the scenario's RMS and peak force for the working gains with the
arm's stiffness imp_k and K_p^phi varied (C engine, float64).

    python docs/held_out_turn/turn.py
"""
import json
import pathlib

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from twmm_jax import c_loop, cost, human, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

HERE = pathlib.Path(__file__).parent
robot = rb.load()
turn = S.stack([human.scenario("turn")], ["turn"])
run = c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, turn.duration))
dt = robot.dt * sim.DECIMATION
tuned = P.PAPER._replace(**json.loads((HERE.parent / "tune_cpu_guard" / "best_params.json").read_text())["all_tuned_params"])

tr = c_loop.over_set(run, P.stack([P.as_arrays(P.PAPER), P.as_arrays(tuned)]), turn.scenarios)
print("gains    t s  |F| N  along N  across N  heading rad  object from desired m")
for i, who in enumerate(("working", "tuned")):
    t = tr.t[i, 0]
    for when in np.arange(1.0, t[-1], 1.0):
        k = int(np.searchsorted(t, when))
        f, phi = tr.f_hum[i, 0][k, :2], tr.phi[i, 0][k]
        along, across = np.cos(phi) * f[0] + np.sin(phi) * f[1], -np.sin(phi) * f[0] + np.cos(phi) * f[1]
        gap = np.linalg.norm(tr.obj_pos[i, 0][k, :2] - tr.obj_des[i, 0][k])
        print(f"{who:8s} {t[k]:4.1f} {np.hypot(*f):6.1f} {along:8.1f} {across:9.1f} {phi:12.2f} {gap:22.3f}")

variants = {(k, c): P.PAPER._replace(imp_k=float(k), config_kp=c) for k in (100.0, 30.0, 10.0) for c in (1e4, 1e5)}
tr = c_loop.over_set(run, P.stack([P.as_arrays(p) for p in variants.values()]), turn.scenarios)
print("\nthe working gains with imp_k and config_kp varied:")
for i, (k, c) in enumerate(variants):
    m = cost.metrics(jax.tree.map(lambda a: a[i, 0], tr), dt)
    print(f"imp_k {k:5.0f} N/m  config_kp {c:6.0e}: RMS|F| {float(m.force_rms):5.1f} N  peak {float(m.force_peak):6.1f} N  "
          f"balance {float(m.balance_rms):.4f} rad  {'fell' if m.fell else 'up'}  heading at the end {float(tr.phi[i, 0][-1]):+.2f} rad")
