"""python -m tune.evaluate DIR: the tuned parameters against Table IV's, the working paper gains
and a controller that never reconfigures (K_p^phi = 0), on five groups of scenarios:

- paper: the paper's scenario alone (the task the results are judged on);
- trained: the run's training set (its [scenarios] section);
- held_out: the run's [evaluate] section (other trajectories, other humans and objects);
- partners: the range of partners a user will meet (scenarios.partner_range: humans from half to
  twice Tsuji's impedance, objects from 0.5 to 2.5 kg, a creep and a brisk carry);
- turning: the same range through a 90-degree turn (scenarios.turning_carries, the grid of
  python -m twmm_jax.turning: 0.5 to 2 kg at 0.3 m/s and 2.5 kg at 0.2 m/s, half to twice
  Tsuji's impedance, the turn over 1.5 s, and over 3 s for 2 kg).

Per parameter set and group: the human's burden (RMS |F_hum| averaged over the group, its change
against the paper's gains over the whole group and over the scenarios in which neither set fell
(`upright`: a fall ends the human's force, so a fallen rollout looks light), and the peak),
stability (balance deviation, fall margin, falls), the configuration reached (V at the end over V while moving, settling time) and the loss, run on the
run's engine over each scenario's whole length (whatever horizon the run trained on). Then the
paper's scenario again on both engines (MJX and MuJoCo's C engine) side by side: a tuned
improvement that holds in one engine only is flagged (on a CPU, where MJX is the slow engine, over
its first CPU_ENGINE_CHECK_S seconds unless --engines-horizon says otherwise). Writes
DIR/evaluation.csv, DIR/evaluation_scenarios.csv (the same metrics per scenario: which one a set
falls in, which one a group's mean hides), DIR/engines.csv, DIR/paper_vs_tuned.png (from the paper
group's rollouts) and, from the command, DIR/tuned.gif (the tuned gains on the paper's scenario,
animated).
Under the table, a line names each scenario in which the tuned gains fall and the paper's gains
do not (new_falls): a group's fall count hides it when the paper's gains fall elsewhere.
With --first N the same judgement is made of the best candidate of the run's first N iterations,
in DIR/first_N (first_iterations): what a shorter black-box run would have returned.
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
GROUPS = ("paper", "trained", "held_out", "partners", "turning")
ENGINE_TOL = 0.10  # the tuned-vs-paper change in RMS force may differ by this much between the engines


def candidates(best: dict[str, Any]):
    from twmm_jax.control import params as P

    tuned = P.PAPER._replace(**best["all_tuned_params"])
    return {"table_iv": P.TABLE_IV, "paper": P.PAPER, "tuned": tuned,
            "never_reconfigures": P.PAPER._replace(config_kp=0.0)}


def load_config(out: pathlib.Path) -> dict[str, Any]:
    with open(out / "config.toml", "rb") as f:
        return C.saved(tomllib.load(f))


def _row(group: str, name: str, engine: str, m, loss, cols, terms=None, weights=None) -> dict[str, Any]:
    """A row of the tables: the metrics over the scenarios `cols` selects, and with `terms` (one
    candidate's cost.loss_terms, per scenario) each weighted term's mean there, `term_<name>`:
    what the loss column is the sum of."""
    import numpy as np

    pick = lambda a: np.asarray(a)[cols]  # noqa: E731
    row = {
        "group": group, "params": name, "engine": engine, "scenarios": int(np.sum(cols)),
        "force_rms": float(np.mean(pick(m.force_rms))), "force_peak": float(np.max(pick(m.force_peak))),
        "balance_rms": float(np.mean(pick(m.balance_rms))), "fall_margin": float(np.min(pick(m.fall_margin))),
        "falls": int(np.sum(pick(m.fell) > 0.5)), "v_ratio": float(np.mean(pick(m.v_ratio))),
        "settle_time": float(np.max(pick(m.settle_time))), "loss": float(np.mean(pick(loss))),
    }
    for term, value in (terms or {}).items():
        if getattr(weights, term):
            row[f"term_{term}"] = float(getattr(weights, term) * np.mean(pick(value)))
    return row


def _upright_change(m, i: int, paper: int, cols) -> dict[str, Any]:
    """The change in mean RMS force against the paper's gains over the group's scenarios in which
    neither fell: a fall ends the human's force (the trace holds 0 N from then on), so a set that
    falls looks lighter than it is; `upright` counts the scenarios compared."""
    import numpy as np

    fell = np.asarray(m.fell) > 0.5
    both = np.asarray(cols) & ~fell[i] & ~fell[paper]
    f = np.asarray(m.force_rms)
    change = float(np.mean(f[i, both]) / np.mean(f[paper, both]) - 1.0) if both.any() else float("nan")
    return {"upright": int(both.sum()), "burden_vs_paper_upright": change}


def _traces(robot, cfg, batch, sets, engine: str) -> list:
    """The rollouts' traces (candidates x scenarios) of each of [(scenario set, seconds), ...] on one
    engine, each set over its seconds: on the C engine every set's in one host loop (twmm_jax.c_loop)."""
    import jax
    import jax.numpy as jnp

    from twmm_jax import sim
    from twmm_jax.control import controller as ctl

    jobs = [(jax.tree.map(jnp.asarray, sset.scenarios), sim.n_steps_for(robot, seconds)) for sset, seconds in sets]
    controller = ctl.make(robot, ctl.Design(**cfg["controller"]))
    if engine == "c":  # every (candidate, scenario) of every set in one host-driven loop
        from twmm_jax import c_loop

        run = c_loop.make_batch_rollout(robot, max(n for _, n in jobs), controller=controller)
        return c_loop.over_sets(run, [(batch, scenarios, n) for scenarios, n in jobs])
    out = []
    for scenarios, n_steps in jobs:
        rollout = sim.make_rollout(robot, n_steps, engine=engine, controller=controller)
        out.append(jax.device_get(jax.jit(jax.vmap(jax.vmap(rollout, in_axes=(None, 0)), in_axes=(0, None)))(batch, scenarios)))
    return out


def _run(robot, cfg, batch, sset, engine: str, seconds: float):
    """Evaluations (candidates x scenarios) of one scenario set on one engine over `seconds`."""
    from twmm_jax import batch as B
    from twmm_jax import cost, sim

    (tr,) = _traces(robot, cfg, batch, [(sset, seconds)], engine)
    return B.evaluation_over_rows(tr, robot.dt * sim.DECIMATION, [tr.t.shape[2]] * tr.t.shape[1],
                                  cost.LossWeights(**cfg["weights"]))


BASE_SET = {"paper": "paper", "table-iv": "table_iv"}  # the candidate that is each tune.base


def _guarded(ev, base: int, cfg, holds):
    """Evaluations (candidates x scenarios) with the loss's reference taken from candidate `base` on
    each scenario (its balance for the guard, its configuration ratio for the configuration
    term's hinge), as the training loss's (the base gains'), so that the loss column is the loss
    the run minimised (its force too, for the relative burden); a run with neither the guard nor the
    relative burden had no reference: ev unchanged. holds: each scenario's hold after its stop
    (scenarios.holds), for weights.configuration_hold."""
    import jax
    import numpy as np

    from twmm_jax import batch as B
    from twmm_jax import cost

    weights = cost.LossWeights(**cfg["weights"])
    if not cost.uses_reference(weights):
        return ev
    reference = cost.reference_of(jax.tree.map(lambda a: a[base][None, :], ev.metrics), weights, np.asarray(holds)[None, :])
    return jax.device_get(B.guarded(ev, reference, weights))


# MJX on a CPU runs at about 1 % of the C engine's speed: there, by default, the engine check covers
# the walk, the stop and the start of the reconfiguration rather than the whole scenario.
CPU_ENGINE_CHECK_S = 6.0


def evaluate(out: str | pathlib.Path, *, robot=None, engine: str | None = None, check_engines: bool = True,
             horizon: float = 0.0, engines_horizon: float | None = None, animate: bool = False):
    """(groups DataFrame, engines DataFrame): one row per (group, parameter set[, engine]).

    horizon: seconds of every scenario (0: each scenario whole: a batch runs to its longest, and
    each scenario is judged over its own length).
    engines_horizon: seconds of the paper scenario on both engines (None: the whole scenario, or
    CPU_ENGINE_CHECK_S on a CPU where MJX is the slow engine; 0: the whole scenario).
    animate: also write DIR/tuned.gif, the tuned gains on the paper's scenario (side and top views).
    """
    import jax
    import numpy as np
    import pandas as pd

    from twmm_jax import batch as B
    from twmm_jax import cost, sim
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax.control import params as P

    out = pathlib.Path(out)
    cfg = load_config(out)
    best = report.load_best(out)
    robot = robot or rb.load()
    engine = engine or cfg["tune"]["engine"]
    cpu = jax.default_backend() != "gpu"
    if engine == "auto":
        engine = "c" if cpu else "mjx"
    g = float(robot.geometry.gravity)
    sets = {
        "paper": S.build(S.SetSpec(names=("paper",)), g),
        "trained": S.build(C.set_spec(cfg["scenarios"]), g),
        "held_out": S.build(C.set_spec(cfg["evaluate"]), g),
        "partners": S.partner_range(g),
        "turning": S.turning_carries(g),
    }
    cands = candidates(best)
    batch = P.stack(list(cands.values()))
    # groups of about the same length share a batch (one compiled function each): fewer padded steps;
    # with a horizon every rollout runs it, so all groups share one batch (one compilation)
    rows, per_scenario = [], []
    # the turning carries in a batch of their own: a batch's size moves XLA's rounding by a few ulp,
    # which after a wheel's lift-off can decide a fall (docs/fidelity.md), so the other groups keep
    # the batches they had without them
    buckets = [tuple(sets)] if horizon else _buckets({k: v for k, v in sets.items() if k != "turning"}) + [("turning",)]
    stacked = []
    for bucket in buckets:
        labels = [(grp, label) for grp in bucket for label in sets[grp].labels]
        items = [jax.tree.map(lambda a, i=i: a[i], sets[grp].scenarios) for grp in bucket for i in range(sets[grp].size)]
        own = [sets[grp].durations[i] for grp in bucket for i in range(sets[grp].size)]
        stacked.append((labels, S.stack(items, [f"{grp}:{label}" for grp, label in labels], durations=own)))
    traces = _traces(robot, cfg, batch, [(every, horizon or every.duration) for _, every in stacked], engine)
    for bucket, (labels, every), tr in zip(buckets, stacked, traces):
        groups_of = np.array([grp for grp, _ in labels])
        # each scenario over its own length (a batch runs to its longest), or all over the horizon
        own_rows = [tr.t.shape[2]] * every.size if horizon else [
            sim.n_steps_for(robot, d) // sim.DECIMATION for d in every.durations]
        ev = B.evaluation_over_rows(tr, robot.dt * sim.DECIMATION, own_rows, cost.LossWeights(**cfg["weights"]))
        ev = _guarded(ev, list(cands).index(BASE_SET[cfg["tune"]["base"]]), cfg, S.holds(every, horizon))
        if "paper" in bucket:  # the figure from the same rollouts: the paper's and the tuned gains
            col = int(np.flatnonzero(groups_of == "paper")[0])
            names = list(cands)
            tuned = jax.tree.map(lambda a: a[names.index("tuned"), col], tr)
            report.plot_paper_vs_tuned(
                {"paper gains": jax.tree.map(lambda a: a[names.index("paper"), col], tr), "tuned": tuned},
                out / "paper_vs_tuned.png")
            if animate:
                from twmm_jax import plots

                plots.animate(tuned, robot, out / "tuned.gif", title="paper scenario, tuned gains")
        paper = list(cands).index("paper")
        weights = cost.LossWeights(**cfg["weights"])
        for grp in bucket:
            for i, name in enumerate(cands):
                row = _row(grp, name, engine, jax.tree.map(lambda a, i=i: a[i], ev.metrics), ev.loss[i], groups_of == grp,
                           {k: v[i] for k, v in ev.terms.items()}, weights)
                rows.append({**row, **_upright_change(ev.metrics, i, paper, groups_of == grp)})
        for j, (grp, label) in enumerate(labels):
            one = np.zeros(len(labels), bool)
            one[j] = True
            for i, name in enumerate(cands):
                row = _row(grp, name, engine, jax.tree.map(lambda a, i=i: a[i], ev.metrics), ev.loss[i], one,
                           {k: v[i] for k, v in ev.terms.items()}, weights)
                del row["scenarios"]
                per_scenario.append({"group": grp, "scenario": label, **row})
    df = _in_group_order(pd.DataFrame(rows))
    ref = df[df["params"] == "paper"].set_index("group")["force_rms"]
    df["burden_vs_paper"] = df["force_rms"] / df["group"].map(ref) - 1.0
    df.to_csv(out / "evaluation.csv", index=False)
    _in_group_order(pd.DataFrame(per_scenario)).to_csv(out / "evaluation_scenarios.csv", index=False)

    engines = None
    if check_engines:
        if engines_horizon is None:
            engines_horizon = CPU_ENGINE_CHECK_S if cpu and not horizon else horizon
        seconds = engines_horizon or sets["paper"].duration
        picked = {n: cands[n] for n in ("table_iv", "paper", "tuned")}
        small = P.stack(list(picked.values()))
        erows = []
        for eng in ("mjx", "c"):
            e = _guarded(_run(robot, cfg, small, sets["paper"], eng, seconds), list(picked).index(
                BASE_SET[cfg["tune"]["base"]]), cfg, S.holds(sets["paper"], seconds))
            for i, name in enumerate(picked):
                erows.append(_row("paper", name, eng, jax.tree.map(lambda a, i=i: a[i], e.metrics), e.loss[i],
                                  np.ones(1, bool)))
        engines = pd.DataFrame(erows)
        engines["seconds"] = float(seconds)
        change = {}
        for eng in ("mjx", "c"):
            d = engines[engines["engine"] == eng].set_index("params")["force_rms"]
            change[eng] = d["tuned"] / d["paper"] - 1.0
        engines["tuned_vs_paper_mjx"] = change["mjx"]
        engines["tuned_vs_paper_c"] = change["c"]
        engines["engines_agree"] = abs(change["mjx"] - change["c"]) <= ENGINE_TOL
        engines.to_csv(out / "engines.csv", index=False)
    return df, engines


def first_iterations(out: str | pathlib.Path, n: int) -> pathlib.Path:
    """DIR/first_N: the run's config.toml and a best_params.json for the best candidate of its first
    n iterations (report.best_row over them), to be judged as evaluate(DIR/first_N).

    For CMA-ES and random search (a fixed population, one seed) that candidate is what the same run
    with an n-iteration budget would have returned: a generation depends only on the earlier ones.
    For the gradient it is not (its learning-rate schedule spans the run's iterations).
    """
    import shutil

    import pandas as pd

    from tune import checkpoint as CK

    out = pathlib.Path(out)
    if not (out / CK.HISTORY).exists():
        raise ValueError(f"{out} has no {CK.HISTORY}: not a tuning run")
    history = pd.read_parquet(out / CK.HISTORY)
    done = int(history["iteration"].max()) + 1
    if int(n) != n or not 1 <= n <= done:
        raise ValueError(f"--first must be an iteration count from 1 to the run's {done}, got {n!r}")
    rows = [{k: v.item() if hasattr(v, "item") else v for k, v in r.items()}
            for r in history[history["iteration"] < n].to_dict("records")]
    sub = out / f"first_{int(n)}"
    sub.mkdir(exist_ok=True)
    shutil.copy(out / "config.toml", sub / "config.toml")
    report.write_best(sub, load_config(sub), report.best_row(rows))
    return sub


def _in_group_order(frame):
    """The rows sorted by GROUPS' order (stable: within a group, as they came)."""
    import pandas as pd

    frame = frame.assign(group=pd.Categorical(frame["group"], GROUPS, ordered=True))
    frame = frame.sort_values(["group"], kind="stable").reset_index(drop=True)
    return frame.assign(group=frame["group"].astype(str))


def _buckets(sets) -> list[tuple[str, ...]]:
    """The groups split into batches of similar duration (scenarios.length_buckets over the groups')."""
    from twmm_jax import scenarios as S

    names = list(sets)
    return [tuple(names[i] for i in sorted(b, key=lambda i: -sets[names[i]].duration))
            for b in S.length_buckets([sets[n].duration for n in names])]


def format_table(df) -> str:
    head = (f"{'group':<9}{'params':<19}{'n':>3}{'RMS|F| N':>9}{'vs paper':>9}{'upright':>9}{'peak N':>8}"
            f"{'balance':>8}{'margin':>7}{'falls':>6}{'V end/mv':>9}{'settle s':>9}{'loss':>10}")
    lines = [head]
    for r in df.itertuples():
        lines.append(f"{r.group:<9}{r.params:<19}{r.scenarios:>3}{r.force_rms:>9.3f}{r.burden_vs_paper:>+9.0%}"
                     f"{r.burden_vs_paper_upright:>+9.0%}{r.force_peak:>8.1f}{r.balance_rms:>8.3f}"
                     f"{r.fall_margin:>7.2f}{r.falls:>6}{r.v_ratio:>9.3f}{r.settle_time:>9.2f}{r.loss:>10.3f}")
    return "\n".join(lines)


def new_falls(per):
    """The rows of a per-scenario frame (evaluation_scenarios.csv's) in which the tuned gains fall and
    the working paper gains do not: what a group's fall count hides when the paper gains fall
    elsewhere (1 fall against 2 reads as better)."""
    key = ["group", "scenario"]
    tuned = per[per["params"] == "tuned"].set_index(key)
    paper = per[per["params"] == "paper"].set_index(key)
    fell = (tuned["falls"] > 0) & ~(paper["falls"].reindex(tuned.index) > 0)
    return tuned[fell].reset_index()


def format_new_falls(per) -> str:
    """A warning line per scenario of new_falls(per), or one line saying there is none."""
    rows = new_falls(per)
    if rows.empty:
        return "the tuned gains fall in no scenario in which the working paper gains stay up"
    lines = [f"WARNING: the tuned gains fall in {len(rows)} scenario(s) in which the working paper gains stay up:"]
    lines += [f"  {r.group} {r.scenario}: peak {r.force_peak:.1f} N" for r in rows.itertuples()]
    return "\n".join(lines)


def new_falls_line(out: str | pathlib.Path) -> str:
    """format_new_falls of a judged run's DIR/evaluation_scenarios.csv."""
    import pandas as pd

    return format_new_falls(pd.read_csv(pathlib.Path(out) / "evaluation_scenarios.csv"))


def format_engines(df) -> str:
    title = f"the paper's scenario ({df.iloc[0].seconds:g} s) on both engines:"
    lines = [title, f"{'params':<12}{'engine':>7}{'RMS|F| N':>9}{'peak N':>8}{'balance':>8}{'falls':>6}{'V end/mv':>9}"]
    for r in df.itertuples():
        lines.append(f"{r.params:<12}{r.engine:>7}{r.force_rms:>9.3f}{r.force_peak:>8.1f}{r.balance_rms:>8.3f}"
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
    ap.add_argument("--horizon", type=float, default=0.0, help="seconds of every scenario (default 0: each whole)")
    ap.add_argument("--no-animation", action="store_true", help="skip DIR/tuned.gif")
    ap.add_argument("--precision", choices=("float32", "float64"), default=None,
                    help="of the rollouts (default: the run's; float64 judges a float32 run more exactly)")
    ap.add_argument("--first", type=int, default=None, metavar="N",
                    help="judge the best candidate of the run's first N iterations instead, in DIR/first_N "
                         "(for CMA-ES and random search: what an N-iteration run would have returned)")
    ap.add_argument("--engines-horizon", type=float, default=None,
                    help=f"seconds of the paper scenario on both engines (0: whole; default: whole, or "
                         f"{CPU_ENGINE_CHECK_S:g} s on a CPU)")
    args = ap.parse_args(argv)
    try:
        out = pathlib.Path(args.dir)
        if not (out / "config.toml").exists():
            raise ValueError(f"{out} has no config.toml: not a tuning run")
        with open(out / "config.toml", "rb") as f:
            prec = args.precision or tomllib.load(f).get("tune", {}).get("precision", "float32")
        from twmm_jax import precision

        precision.set_precision(prec)
        precision.enable_compilation_cache()
        if args.horizon < 0 or (args.engines_horizon is not None and args.engines_horizon < 0):
            raise ValueError("--horizon and --engines-horizon must be >= 0 seconds")
        if args.first is not None:
            out = first_iterations(out, args.first)
            best = report.load_best(out)["best"]
            print(f"the best of the first {args.first} iterations: iteration {best['iteration']}, candidate "
                  f"{best['start']}, training loss {best['loss']:.4f}, {best['rollouts']} rollouts; judged in {out}")
        df, engines = evaluate(out, engine=args.engine, check_engines=not args.no_engine_check, horizon=args.horizon,
                               engines_horizon=args.engines_horizon, animate=not args.no_animation)
        print(format_table(df))
        print(new_falls_line(out))
        if engines is not None:
            print(format_engines(engines))
        print(f"wrote {out / 'evaluation.csv'}, {out / 'evaluation_scenarios.csv'}"
              + (f" and {out / 'engines.csv'}" if engines is not None else ""))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
