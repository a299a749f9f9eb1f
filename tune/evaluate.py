"""python -m tune.evaluate DIR: the tuned parameters against Table IV's, the working paper gains
and a controller that never reconfigures (K_p^phi = 0), on the scenario trained on and on the
held-out set of the run's [evaluate] section (other trajectories, other humans and objects).

Per parameter set and scenario group: the human's burden (RMS |F_hum|, the mean over scenarios,
and its change against Table IV), stability (max |q0| over them, falls), the configuration
outcome (V at the end of the hold, heading change) and the loss. Writes DIR/evaluation.csv.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import tomllib
from typing import Any

from tune import config as C
from tune import report

SETS = ("table_iv", "paper", "tuned", "never_reconfigures")


def candidates(best: dict[str, Any]):
    from twmm_jax.control import params as P

    tuned = P.PAPER._replace(**best["all_tuned_params"])
    return {"table_iv": P.TABLE_IV, "paper": P.PAPER, "tuned": tuned,
            "never_reconfigures": P.PAPER._replace(config_kp=0.0)}


def evaluate(out: str | pathlib.Path, *, robot=None):
    """A pandas DataFrame: one row per (parameter set, scenario group)."""
    import jax
    import numpy as np
    import pandas as pd

    from tune import problem as PR
    from twmm_jax import batch as B
    from twmm_jax import cost
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    out = pathlib.Path(out)
    with open(out / "config.toml", "rb") as f:
        cfg = C.resolve(C.merge(C.defaults(False), tomllib.load(f)))
    best = report.load_best(out)
    robot = robot or rb.load()
    groups = {"trained": C.set_spec({**cfg["scenarios"], "n_random": 0}), "held_out": C.set_spec(cfg["evaluate"])}
    cands = candidates(best)
    batch = P.stack(list(cands.values()))
    # both groups in one batch: one compiled function, one call
    sets = {g: S.build(spec, float(robot.geometry.gravity)) for g, spec in groups.items()}
    labels = [(g, label) for g, sset in sets.items() for label in sset.labels]
    items = [jax.tree.map(lambda a, i=i: a[i], sset.scenarios) for sset in sets.values() for i in range(sset.size)]
    every = S.stack(items, [f"{g}:{label}" for g, label in labels])
    n = PR.n_steps_for(robot, cfg["tune"]["horizon"], every)
    one = B.make_evaluate(robot, n, PR.DECIMATION, weights=cost.LossWeights(**cfg["weights"]))
    fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None)))
    ev = jax.device_get(fn(batch, every.scenarios))
    m = ev.metrics
    groups_of = np.array([g for g, _ in labels])
    rows = []
    for group in sets:
        cols = groups_of == group
        for i, name in enumerate(cands):
            rows.append({
                "group": group, "params": name, "scenarios": int(cols.sum()),
                "force_rms": float(np.mean(m.force_rms[i, cols])), "pitch_max": float(np.max(m.pitch_max[i, cols])),
                "falls": int(np.sum(m.fell[i, cols] > 0.5)), "v_end": float(np.mean(m.v_end[i, cols])),
                "phi_change": float(np.mean(np.abs(m.phi_change[i, cols]))), "loss": float(np.mean(ev.loss[i, cols])),
            })
    df = pd.DataFrame(rows)
    ref = df[df["params"] == "table_iv"].set_index("group")["force_rms"]
    df["burden_vs_table_iv"] = df["force_rms"] / df["group"].map(ref) - 1.0
    ref = df[df["params"] == "paper"].set_index("group")["force_rms"]
    df["burden_vs_paper"] = df["force_rms"] / df["group"].map(ref) - 1.0
    df.to_csv(out / "evaluation.csv", index=False)
    return df


def format_table(df) -> str:
    lines = [f"{'group':<9}{'params':<20}{'n':>3}{'RMS|F| N':>10}{'vs T.IV':>9}{'vs paper':>9}{'max|q0|':>9}"
             f"{'falls':>6}{'V end m':>9}{'|dphi|':>8}{'loss':>9}"]
    for r in df.itertuples():
        lines.append(f"{r.group:<9}{r.params:<20}{r.scenarios:>3}{r.force_rms:>10.3f}{r.burden_vs_table_iv:>+9.0%}"
                     f"{r.burden_vs_paper:>+9.0%}{r.pitch_max:>9.3f}{r.falls:>6}{r.v_end:>9.4f}{r.phi_change:>8.2f}{r.loss:>9.3f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tune.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    args = ap.parse_args(argv)
    try:
        out = pathlib.Path(args.dir)
        if not (out / "config.toml").exists():
            raise ValueError(f"{out} has no config.toml: not a tuning run")
        with open(out / "config.toml", "rb") as f:
            prec = tomllib.load(f).get("tune", {}).get("precision", "float32")
        from twmm_jax import precision

        precision.set_precision(prec)
        print(format_table(evaluate(out)))
        print(f"wrote {out / 'evaluation.csv'}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
