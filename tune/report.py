"""A finished run's outputs: best_params.json (tuned beside Table IV's and the working paper
gains), the loss curves, and paper-vs-tuned time series on the paper's scenario; and
`python -m tune.report DIR`, which writes DIR/report.html (tune/html_report.py).

    python -m tune.report DIR        # DIR/report.html: one self-contained page of the run
"""
from __future__ import annotations

import json
import pathlib
from typing import Any

import numpy as np

from twmm_jax.control import params as P

BEST = "best_params.json"


def best_row(history: list[dict[str, Any]]) -> dict[str, Any]:
    """The lowest-loss candidate that neither fell nor went non-finite (else the lowest at all)."""
    ok = [r for r in history if r["finite"] and r["fell"] < 0.5 and np.isfinite(r["loss"])]
    pool = ok or [r for r in history if np.isfinite(r["loss"])] or history
    return min(pool, key=lambda r: r["loss"])


def tuned_params(cfg: dict[str, Any], best: dict[str, Any]) -> P.Params:
    return P.BASES[cfg["tune"]["base"]]._replace(**{n: best[n] for n in cfg["tune"]["params"]})


def write_best(out: pathlib.Path, cfg: dict[str, Any], best: dict[str, Any]) -> dict[str, Any]:
    """DIR/best_params.json for the history row `best`: the tuned values beside Table IV's and the
    working paper gains, and every parameter of the tuned controller (all_tuned_params: what
    tune.evaluate reads)."""
    tuned = tuned_params(cfg, best)
    names = cfg["tune"]["params"]
    summary = {
        "method": cfg["tune"]["method"],
        "best": {k: best[k] for k in ("iteration", "start", "loss", "force_rms", "force_peak", "balance_rms", "v_ratio", "fell", "rollouts")},
        "tuned": {n: float(getattr(tuned, n)) for n in names},
        "table_iv": {n: float(getattr(P.TABLE_IV, n)) for n in names},
        "paper": {n: float(getattr(P.PAPER, n)) for n in names},
        "all_tuned_params": {f: float(getattr(tuned, f)) for f in P.FIELDS},
        "bounds": cfg["bounds"],
    }
    warning = fallen_warning(best)
    if warning:
        summary["warning"] = warning
    (out / BEST).write_text(json.dumps(summary, indent=1))
    return summary


def fallen_warning(best: dict[str, Any]) -> str | None:
    """A line saying that the best candidate fell or went non-finite (every candidate did), else None."""
    if best["fell"] >= 0.5 or not best.get("finite", True) or not np.isfinite(best["loss"]):
        return (f"WARNING: every candidate fell or went non-finite; the best ({'loss ' + format(best['loss'], '.4g') if np.isfinite(best['loss']) else 'no finite loss'}, "
                f"falls {best['fell']:.2f}) is not a working controller: widen the search or lengthen the horizon")
    return None


def finish(out: pathlib.Path, cfg: dict[str, Any], problem, history: list[dict[str, Any]], robot, *,
           figure: bool = True) -> dict[str, Any]:
    """best_params.json, loss_curves.png and (with `figure`) paper_vs_tuned.png; tune.evaluate draws
    the latter from its own rollouts of the paper's scenario when it follows."""
    best = best_row(history)
    tuned = tuned_params(cfg, best)
    summary = write_best(out, cfg, best)
    loss_curves(history, out / "loss_curves.png")
    if figure:
        paper_vs_tuned(robot, tuned, out / "paper_vs_tuned.png", horizon=cfg["tune"]["figure_horizon"],
                       engine=cfg["tune"]["engine"])
    return summary


def load_best(out: pathlib.Path) -> dict[str, Any]:
    path = pathlib.Path(out) / BEST
    if not path.exists():
        raise ValueError(f"{out} has no {BEST}: the run has not finished")
    return json.loads(path.read_text())


def loss_curves(history: list[dict[str, Any]], path: pathlib.Path) -> pathlib.Path:
    from twmm_jax import plots

    plt = plots.plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    starts = sorted({r["start"] for r in history})
    method = history[0]["method"]
    if method == "gradient":
        for s in starts:
            rs = [r for r in history if r["start"] == s]
            a.plot([r["iteration"] for r in rs], [r["loss"] for r in rs], lw=1, label=f"start {s}" if s < 8 else None)
        a.set_title("loss of each start")
    else:
        a.scatter([r["iteration"] for r in history], [r["loss"] for r in history], s=4)
        a.set_title(f"loss of each {method} candidate")
    a.set_xlabel("iteration")
    a.set_ylabel("loss")
    a.set_yscale("log")
    by_rollouts: dict[int, float] = {}
    for r in history:
        by_rollouts[r["rollouts"]] = min(by_rollouts.get(r["rollouts"], np.inf), r["loss"])
    xs = sorted(by_rollouts)
    b.plot(xs, np.minimum.accumulate([by_rollouts[x] for x in xs]))
    b.set_xlabel("rollouts")
    b.set_ylabel("best loss so far")
    b.set_yscale("log")
    if method == "gradient":
        a.legend(fontsize=7)
    return plots.save(fig, path)


def paper_vs_tuned(robot, tuned: P.Params, path: pathlib.Path, horizon: float = 0.0, engine: str = "c") -> pathlib.Path:
    """Human force, balance deviation, V and k on the paper's scenario (its first `horizon` seconds
    if > 0, else the whole of it), with the working paper gains and the tuned ones (one batch of two
    on `engine`)."""
    import jax

    from twmm_jax import human, sim

    sc = human.scenario("paper")
    n = sim.n_steps_for(robot, horizon if horizon > 0 else human.duration(sc))
    rollout = jax.jit(jax.vmap(sim.make_rollout(robot, n, engine=engine), in_axes=(0, None)))
    both = rollout(P.stack([P.PAPER, tuned]), sc)
    return plot_paper_vs_tuned({"paper gains": jax.tree.map(lambda a: a[0], both),
                                "tuned": jax.tree.map(lambda a: a[1], both)}, path)


def plot_paper_vs_tuned(runs: dict[str, Any], path: pathlib.Path) -> pathlib.Path:
    """The figure of paper_vs_tuned from two traces ({"paper gains": trace, "tuned": trace})."""
    import jax

    from twmm_jax import plots

    plt = plots.plt
    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
    for label, tr in runs.items():
        tr = jax.tree.map(np.asarray, tr)
        style = "--" if label == "paper gains" else "-"
        axes[0].plot(tr.t, np.linalg.norm(tr.f_hum[:, :2], axis=1), style, label=label)
        axes[1].plot(tr.t, tr.q0 - tr.q0_cmd, style)
        axes[2].plot(tr.t, tr.manipulability, style)
        axes[3].plot(tr.t, tr.k, style)
    for ax, name in zip(axes, ("|F_hum| [N]", "q0 - q0_cmd [rad]", "V", "k")):
        ax.set_ylabel(name)
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    return plots.save(fig, path)


__all__ = ["BEST", "best_row", "finish", "load_best", "loss_curves", "paper_vs_tuned", "plot_paper_vs_tuned", "tuned_params"]


def main(argv=None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m tune.report",
                                 description="Write DIR/report.html: a finished tuning run on one self-contained page.")
    ap.add_argument("dir", help="a finished tune.optimize run directory")
    args = ap.parse_args(argv)
    from tune import html_report

    try:
        path = html_report.write(args.dir)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
