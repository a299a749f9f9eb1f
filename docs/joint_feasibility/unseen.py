"""The oracle's gains (best.json, tuned on the judged sets themselves) on partners none of its
generations saw, against the working gains: the held-out set of another seed (the four named
scenarios, the oracle's own, and 8 new partners drawn at seed 2000) and 8 partners over the partner range's
distribution on drawn trajectories (tune.config.PARTNERS, seed 3000). C engine, float64, each
scenario over its own length.

    python docs/joint_feasibility/unseen.py
"""
import json
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
from tune import config as C
from twmm_jax import batch as B
from twmm_jax import c_loop, sim
from twmm_jax import robot as rb
from twmm_jax import scenarios as S
from twmm_jax.control import params as P

HERE = pathlib.Path(__file__).parent
robot = rb.load()
gravity = float(robot.geometry.gravity)
found = P.PAPER._replace(**json.loads((HERE / "best.json").read_text())["params"])
sets = {"held_out, seed 2000": S.build(S.held_out(seed=2000, n_random=8), gravity),
        "drawn partners, seed 3000": S.build(S.SetSpec(names=("paper",), n_random=8, seed=3000, trajectories="random",
                                                       impedance_sigma=C.PARTNERS["impedance_sigma"],
                                                       mass_range=tuple(C.PARTNERS["mass_range"])), gravity)}
both = P.stack([P.as_arrays(P.PAPER), P.as_arrays(found)])
for name, st in sets.items():
    if name.startswith("drawn"):  # the partners alone, without the paper's scenario they are drawn beside
        st = S.stack([jax.tree.map(lambda a: a[i], st.scenarios) for i in range(1, st.size)], st.labels[1:], st.durations[1:])
    tr = c_loop.over_set(c_loop.make_batch_rollout(robot, sim.n_steps_for(robot, st.duration)), both, st.scenarios)
    m = B.evaluation_over_rows(tr, robot.dt * sim.DECIMATION, [sim.n_steps_for(robot, d) // sim.DECIMATION for d in st.durations]).metrics
    print(f"{name} ({st.size} scenarios): {', '.join(st.labels)}")
    for i, who in enumerate(("working", "found")):
        each = " ".join(f"{f:.1f}{'(fell)' if x else ''}" for f, x in zip(m.force_rms[i], m.fell[i]))
        print(f"  {who:7s} RMS|F| total {m.force_rms[i].sum():6.2f} N  peak {m.force_peak[i].max():6.1f} N  "
              f"balance {m.balance_rms[i].mean():.4f} rad  falls {int(m.fell[i].sum())}  per scenario: {each}")
