"""python -m tune.evaluate DIR: the tuned parameters against Table IV's, the working paper gains
and a controller that never reconfigures (K_p^phi = 0), on four groups of scenarios:

- paper: the paper's scenario alone (the task the results are judged on);
- trained: the run's training set (its [scenarios] section);
- held_out: the run's [evaluate] section (other trajectories, other humans and objects);
- partners: the range of partners a user will meet (scenarios.partner_range: humans from half to
  twice Tsuji's impedance, objects from 0.5 to 2.5 kg, a creep and a brisk carry).

Per parameter set and group: the human's burden (RMS |F_hum| averaged over the group, its change
against the paper's gains, and the peak), stability (balance deviation, fall margin, falls), the
configuration reached (V at the end over V while moving, settling time) and the loss, run on the
run's engine. Then the paper's scenario again on both engines (MJX and MuJoCo's C engine) side by
side: a tuned improvement that holds in one engine only is flagged. Writes DIR/evaluation.csv and
DIR/engines.csv.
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
GROUPS = ("paper", "trained", "held_out", "partners")
ENGINE_TOL = 0.10  # the tuned-vs-paper change in RMS force may differ by this much between the engines


def candidates(best: dict[str, Any]):
    from twmm_jax.control import params as P

    tuned = P.PAPER._replace(**best["all_tuned_params"])
    return {"table_iv": P.TABLE_IV, "paper": P.PAPER, "tuned": tuned,
            "never_reconfigures": P.PAPER._replace(config_kp=0.0)}


def load_config(out: pathlib.Path) -> dict[str, Any]:
    with open(out / "config.toml", "rb") as f:
        return C.resolve(C.merge(C.defaults(False), tomllib.load(f)))


def _row(group: str, name: str, engine: str, m, loss, cols) -> dict[str, Any]:
    import numpy as np

    pick = lambda a: np.asarray(a)[cols]  # noqa: E731
    return {
        "group": group, "params": name, "engine": engine, "scenarios": int(np.sum(cols)),
        "force_rms": float(np.mean(pick(m.force_rms))), "force_peak": float(np.max(pick(m.force_peak))),
        "balance_rms": float(np.mean(pick(m.balance_rms))), "fall_margin": float(np.min(pick(m.fall_margin))),
        "falls": int(np.sum(pick(m.fell) > 0.5)), "v_ratio": float(np.mean(pick(m.v_ratio))),
        "settle_time": float(np.max(pick(m.settle_time))), "loss": float(np.mean(pick(loss))),
    }


def _run(robot, cfg, batch, sset, engine: str):
    """Evaluations (candidates x scenarios) of one scenario set on one engine."""
    import jax
    import jax.numpy as jnp

    from twmm_jax import batch as B
    from twmm_jax import cost, sim
    from twmm_jax.control import controller as ctl

    n = sim.n_steps_for(robot, cfg["tune"]["horizon"] if cfg["tune"]["horizon"] > 0 else sset.duration)
    one = B.make_evaluate(robot, n, weights=cost.LossWeights(**cfg["weights"]), engine=engine,
                          design=ctl.Design(**cfg["controller"]))
    fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None)))
    return jax.device_get(fn(batch, jax.tree.map(jnp.asarray, sset.scenarios)))


def evaluate(out: str | pathlib.Path, *, robot=None, engine: str | None = None, check_engines: bool = True):
    """(groups DataFrame, engines DataFrame): one row per (group, parameter set[, engine])."""
    import jax
    import numpy as np
    import pandas as pd

    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    out = pathlib.Path(out)
    cfg = load_config(out)
    best = report.load_best(out)
    robot = robot or rb.load()
    engine = engine or cfg["tune"]["engine"]
    if engine == "auto":
        engine = "mjx" if jax.default_backend() == "gpu" else "c"
    g = float(robot.geometry.gravity)
    sets = {
        "paper": S.build(S.SetSpec(names=("paper",)), g),
        "trained": S.build(C.set_spec(cfg["scenarios"]), g),
        "held_out": S.build(C.set_spec(cfg["evaluate"]), g),
        "partners": S.partner_range(g),
    }
    cands = candidates(best)
    batch = P.stack(list(cands.values()))
    # every group in one set: one compiled function, one call
    labels = [(grp, label) for grp, sset in sets.items() for label in sset.labels]
    items = [jax.tree.map(lambda a, i=i: a[i], sset.scenarios) for sset in sets.values() for i in range(sset.size)]
    every = S.stack(items, [f"{grp}:{label}" for grp, label in labels])
    ev = _run(robot, cfg, batch, every, engine)
    groups_of = np.array([grp for grp, _ in labels])
    rows = [_row(grp, name, engine, jax.tree.map(lambda a, i=i: a[i], ev.metrics), ev.loss[i], groups_of == grp)
            for grp in sets for i, name in enumerate(cands)]
    df = pd.DataFrame(rows)
    ref = df[df["params"] == "paper"].set_index("group")["force_rms"]
    df["burden_vs_paper"] = df["force_rms"] / df["group"].map(ref) - 1.0
    df.to_csv(out / "evaluation.csv", index=False)

    engines = None
    if check_engines:
        picked = {n: cands[n] for n in ("table_iv", "paper", "tuned")}
        small = P.stack(list(picked.values()))
        erows = []
        for eng in ("mjx", "c"):
            e = _run(robot, cfg, small, sets["paper"], eng)
            for i, name in enumerate(picked):
                erows.append(_row("paper", name, eng, jax.tree.map(lambda a, i=i: a[i], e.metrics), e.loss[i],
                                  np.ones(1, bool)))
        engines = pd.DataFrame(erows)
        change = {}
        for eng in ("mjx", "c"):
            d = engines[engines["engine"] == eng].set_index("params")["force_rms"]
            change[eng] = d["tuned"] / d["paper"] - 1.0
        engines["tuned_vs_paper_mjx"] = change["mjx"]
        engines["tuned_vs_paper_c"] = change["c"]
        engines["engines_agree"] = abs(change["mjx"] - change["c"]) <= ENGINE_TOL
        engines.to_csv(out / "engines.csv", index=False)
    return df, engines


def format_table(df) -> str:
    head = (f"{'group':<9}{'params':<19}{'n':>3}{'RMS|F| N':>9}{'vs paper':>9}{'peak N':>8}{'balance':>8}"
            f"{'margin':>7}{'falls':>6}{'V end/mv':>9}{'settle s':>9}{'loss':>8}")
    lines = [head]
    for r in df.itertuples():
        lines.append(f"{r.group:<9}{r.params:<19}{r.scenarios:>3}{r.force_rms:>9.3f}{r.burden_vs_paper:>+9.0%}"
                     f"{r.force_peak:>8.1f}{r.balance_rms:>8.3f}{r.fall_margin:>7.2f}{r.falls:>6}{r.v_ratio:>9.3f}"
                     f"{r.settle_time:>9.2f}{r.loss:>8.3f}")
    return "\n".join(lines)


def format_engines(df) -> str:
    lines = [f"paper scenario on both engines: {'params':<10}{'engine':>7}{'RMS|F| N':>9}{'peak N':>8}{'balance':>8}"
             f"{'falls':>6}{'V end/mv':>9}"]
    for r in df.itertuples():
        lines.append(f"{'':<31}{r.params:<10}{r.engine:>7}{r.force_rms:>9.3f}{r.force_peak:>8.1f}{r.balance_rms:>8.3f}"
                     f"{r.falls:>6}{r.v_ratio:>9.3f}")
    r = df.iloc[0]
    verdict = "agree" if bool(r.engines_agree) else "DISAGREE: the tuned result holds in one engine only"
    lines.append(f"tuned vs paper gains, RMS force: {r.tuned_vs_paper_mjx:+.0%} in MJX, {r.tuned_vs_paper_c:+.0%} in the "
                 f"C engine: the engines {verdict}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tune.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--engine", choices=("mjx", "c"), default=None, help="engine of the group table (default: the run's)")
    ap.add_argument("--no-engine-check", action="store_true", help="skip the paper scenario on both engines")
    args = ap.parse_args(argv)
    try:
        out = pathlib.Path(args.dir)
        if not (out / "config.toml").exists():
            raise ValueError(f"{out} has no config.toml: not a tuning run")
        with open(out / "config.toml", "rb") as f:
            prec = tomllib.load(f).get("tune", {}).get("precision", "float32")
        from twmm_jax import precision

        precision.set_precision(prec)
        precision.enable_compilation_cache()
        df, engines = evaluate(out, engine=args.engine, check_engines=not args.no_engine_check)
        print(format_table(df))
        if engines is not None:
            print(format_engines(engines))
        print(f"wrote {out / 'evaluation.csv'}" + (f" and {out / 'engines.csv'}" if engines is not None else ""))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
