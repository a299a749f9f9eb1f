"""What the yaw following (params.follow_yaw, off in the paper's controller) does to the working
gains alone: the working gains (P.PAPER) with follow_yaw at each value, on the paper's whole
scenario, the held-out set tune.evaluate judges on a CPU and the partner range, each scenario over
its own length on MuJoCo's C engine in float64. Prints a markdown table: per set, the sum over its
scenarios of the RMS |F_hum| (N), the largest peak (N), the mean balance deviation over the
scenarios in which no value fell (rad), the falls, and V at the end over V while moving on the
paper's scenario.

    python docs/yaw_following/table.py [0,0.5,2,5,10,20,50]
"""
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from tune import config as C
from twmm_jax import c_loop, cost, human, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

values = [float(x) for x in (sys.argv[1] if len(sys.argv) > 1 else "0,0.5,2,5,10,20,50").split(",")]
robot = rb.load()
gravity = float(robot.geometry.gravity)
cpu = C.resolve(C.defaults(False))
SETS = {"paper": S.stack([human.scenario("paper")], ["paper"]),
        "held_out": S.build(C.set_spec(cpu["evaluate"]), gravity),
        "partners": S.partner_range(gravity)}
run = c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, max(s.duration for s in SETS.values())))
params = P.stack([P.as_arrays(P.PAPER._replace(follow_yaw=v)) for v in values])
dt = robot.dt * sim.DECIMATION

rows = {}
for name, st in SETS.items():
    per = []  # (scenario, value) Metrics
    for i, label in enumerate(st.labels):
        one = jax.tree.map(lambda a: np.repeat(np.asarray(a)[i:i + 1], len(values), 0), st.scenarios)
        trace = run(params, one, n_steps=sim.n_steps_for(robot, st.durations[i]))
        per.append([cost.metrics(jax.tree.map(lambda a: a[j], trace), dt) for j in range(len(values))])
    fell = np.array([[float(m.fell) for m in row] for row in per])
    upright = ~fell.any(axis=1)
    rows[name] = [dict(rms=sum(float(row[j].force_rms) for row in per),
                       peak=max(float(row[j].force_peak) for row in per),
                       balance=np.mean([float(row[j].balance_rms) for row, u in zip(per, upright) if u]),
                       falls=int(fell[:, j].sum()), v_ratio=float(per[0][j].v_ratio)) for j in range(len(values))]
    print(f"{name}: {st.size} scenarios: {', '.join(st.labels)}", file=sys.stderr)

print("| follow_yaw 1/(kg m^2) | paper's scenario: RMS / peak / balance / V end/moving | held out: RMS sum / peak / balance / falls | partner range: RMS sum / peak / falls |")
print("| --- | --- | --- | --- |")
for j, v in enumerate(values):
    p, h, r = rows["paper"][j], rows["held_out"][j], rows["partners"][j]
    print(f"| {v:g}{' (off: the paper)' if v == 0 else ''} | {p['rms']:.2f} N / {p['peak']:.1f} N / {p['balance']:.4f} rad / {p['v_ratio']:.2f} "
          f"| {h['rms']:.1f} N / {h['peak']:.1f} N / {h['balance']:.4f} rad / {h['falls']} "
          f"| {r['rms']:.1f} N / {r['peak']:.1f} N / {r['falls']} |")
