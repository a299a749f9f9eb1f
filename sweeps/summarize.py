"""Summarise a sweep from its Parquet files alone: best rows, the Pareto front, sensitivities."""
from __future__ import annotations

import pathlib
from typing import Any

from sweeps import dataset

# metric -> which way is better ("min" for every metric summarised here)
RANKED = ("loss", "force_rms", "force_peak", "human_work", "balance_rms", "pitch_rate_rms", "v_ratio", "tracking_rms")
SENSITIVITY = ("loss", "force_rms", "balance_rms", "v_ratio")


def summarize(out: str | pathlib.Path, *, top: int = 5) -> dict[str, Any]:
    """Write DIR/_summary/{best.csv, pareto.csv, pareto.png, sensitivity_<param>.png}; return the tables."""
    from twmm_jax import plots

    out = pathlib.Path(out)
    df = dataset.read(out)
    meta = dataset.metadata(out)
    params = list(meta["space"]["params"])
    dest = out / "_summary"  # "_": skipped by readers of DIR as a Parquet dataset
    dest.mkdir(exist_ok=True)
    ok = df[df["status"] == "ok"]
    best = {"loss": ok.nsmallest(top, "loss")}
    per_metric = ok.loc[[ok[m].idxmin() for m in RANKED]] if len(ok) else ok
    if len(ok):
        per_metric = per_metric.assign(best_by=list(RANKED))
    per_metric.to_csv(dest / "best.csv", index=False)
    front = ok.iloc[plots.pareto_front(ok["force_rms"].to_numpy(), ok["balance_rms"].to_numpy())] if len(ok) else ok
    front.to_csv(dest / "pareto.csv", index=False)
    figures = [plots.sweep_pareto(df, dest / "pareto.png")]
    for p in params:
        log = meta["space"]["params"][p]["scale"] == "log"
        figures.append(plots.sweep_sensitivity(df, p, SENSITIVITY, dest / f"sensitivity_{p}.png", log=log))
    counts = df["status"].value_counts().to_dict()
    return {"rows": len(df), "status": counts, "best": best["loss"], "best_by_metric": per_metric, "pareto": front,
            "figures": figures, "params": params, "meta": meta}


def report(summary: dict[str, Any]) -> str:
    """A text report of summarize()'s result."""
    cols = ["row", *summary["params"], "loss", "force_rms", "balance_rms", "v_ratio"]
    status = ", ".join(f"{k} {v}" for k, v in sorted(summary["status"].items()))
    lines = [f"sweep {summary['meta']['sweep_id']}: {summary['rows']} rows ({status}); "
             f"{summary['meta']['device']}, {summary['meta']['horizon_steps']} steps, {summary['meta']['precision']}"]
    if len(summary["best"]):
        lines += ["best rows by loss:", summary["best"][cols].to_string(index=False, float_format=lambda v: f"{v:.4g}")]
        lines += ["best row by each metric:",
                  summary["best_by_metric"][["best_by", *cols]].to_string(index=False, float_format=lambda v: f"{v:.4g}")]
    lines.append(f"Pareto front (burden vs balance deviation): {len(summary['pareto'])} rows")
    lines += [f"wrote {p}" for p in summary["figures"]]
    return "\n".join(lines)


__all__ = ["RANKED", "report", "summarize"]
