"""Why the turns cost what they cost: the yaw following's admittance against eq. (34)'s damping.

With k ~ 0 while walking, eq. (34) plus the yaw following is phi'' = follow_yaw tau_hum - K_v^phi phi'
(control/base.yaw_following): a yaw admittance of inertia 1 / follow_yaw and damping
K_v^phi / follow_yaw, so a turn at rate phi' costs the human a moment of about
(K_v^phi / follow_yaw) phi'. The working gains (P.PAPER) with follow_yaw and config_kv on a grid, nothing
else changed, on the paper's whole scenario and each held-out scenario (the CPU's held-out set)
over its own length on MuJoCo's C engine in float64. Prints a markdown table: per scenario RMS |F_hum|
(N) / peak (N) / balance deviation (rad) / fell, and V at the end over V while moving on the paper's.

    python docs/yaw_following/damping.py [5,10,20] [15,30,60]
"""
import itertools
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from tune import config as C
from twmm_jax import c_loop, cost, human, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

follow = [float(x) for x in (sys.argv[1] if len(sys.argv) > 1 else "5,10,20").split(",")]
damping = [float(x) for x in (sys.argv[2] if len(sys.argv) > 2 else "15,30,60").split(",")]
grid = list(itertools.product(follow, damping))
robot = rb.load()
held = S.build(C.set_spec(C.resolve(C.defaults(False))["evaluate"]), float(robot.geometry.gravity))
sets = [("paper", S.stack([human.scenario("paper")], ["paper"]), 0)] + [(label, held, i) for i, label in enumerate(held.labels)]
params = P.stack([P.as_arrays(P.PAPER._replace(follow_yaw=f, config_kv=kv)) for f, kv in grid])
run = c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, max(st.durations[i] for _, st, i in sets)))
dt = robot.dt * sim.DECIMATION

metrics = {}
for name, st, i in sets:
    one = jax.tree.map(lambda a: np.repeat(np.asarray(a)[i:i + 1], len(grid), 0), st.scenarios)
    trace = run(params, one, n_steps=sim.n_steps_for(robot, st.durations[i]))
    metrics[name] = [cost.metrics(jax.tree.map(lambda a: a[j], trace), dt) for j in range(len(grid))]
    print(name, file=sys.stderr, flush=True)

print("| follow_yaw | K_v^phi | " + " | ".join(metrics) + " | V end/moving (paper) |")
print("| --- | --- | " + " | ".join("---" for _ in metrics) + " | --- |")
for j, (f, kv) in enumerate(grid):
    cells = [f"{float(m[j].force_rms):.2f} / {float(m[j].force_peak):.0f} / {float(m[j].balance_rms):.4f}"
             f"{' / fell' if float(m[j].fell) else ''}" for m in metrics.values()]
    print(f"| {f:g} | {kv:g}{' (working)' if kv == P.PAPER.config_kv else ''} | " + " | ".join(cells)
          + f" | {float(metrics['paper'][j].v_ratio):.2f} |")
