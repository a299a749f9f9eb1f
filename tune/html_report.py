"""One finished run's report as a self-contained HTML page (python -m tune.report DIR writes it).

The page embeds its figures (PNG and the animation as base64 data URIs: no network, no file beside
it) and holds the configuration, the search's progress (the best loss and its terms per iteration,
the loss curves), the best candidate, the evaluation's tables (per group and per scenario), the
engines' agreement where tune.evaluate checked it, and the provenance (version, commit, device,
time). It reads only what the run wrote in DIR, so it can be made again at any time.
"""
from __future__ import annotations

import base64
import datetime
import html
import json
import pathlib
from typing import Any

REPORT = "report.html"
PROVENANCE = "provenance.json"  # what made the run: tune.optimize writes it (twmm_jax.provenance.record)
TERMS = ("term_burden", "term_peak", "term_stability", "term_configuration", "term_fall", "term_guard")
_STYLE = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{font-size:1.25em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}th,td{border:1px solid #ddd;padding:.2em .5em;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}pre{background:#f7f7f7;padding:.8em;overflow:auto;font-size:.85em}
img{max-width:100%}.warn{color:#a00;font-weight:bold}.figs{display:flex;flex-wrap:wrap;gap:1em}.figs img{max-width:520px}.wide{overflow-x:auto}"""


def _embed(path: pathlib.Path) -> str | None:
    """An <img> of a PNG or GIF file as a data URI, or None where the file is absent."""
    if not path.exists():
        return None
    kind = {".png": "image/png", ".gif": "image/gif"}[path.suffix]
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.name)}" src="data:{kind};base64,{data}">'


def _table(df, digits: int = 4) -> str:
    table = df.to_html(index=False, float_format=lambda v: f"{v:.{digits}g}", border=0, na_rep="-")
    return f'<div class="wide">{table}</div>'  # a wide table scrolls within the page


def progress(history) -> Any:
    """Per iteration: the rollouts spent, the iteration's best loss and its terms, and the best so far."""
    import pandas as pd

    h = history[history["finite"]] if "finite" in history else history
    rows = []
    best = float("inf")
    for it, group in h.groupby("iteration"):
        row = group.loc[group["loss"].idxmin()]
        best = min(best, float(row["loss"]))
        rows.append({"iteration": int(it), "rollouts": int(group["rollouts"].max()), "best loss": float(row["loss"]),
                     **{t[5:]: float(row[t]) for t in TERMS if t in row}, "best so far": best,
                     "fell (share)": float(group["fell"].mean())})
    return pd.DataFrame(rows)


def write(out: str | pathlib.Path) -> pathlib.Path:
    """DIR/report.html of a finished run (best_params.json written); a one-line ValueError otherwise."""
    import pandas as pd

    out = pathlib.Path(out)
    for needed in ("config.toml", "history.parquet", "best_params.json"):
        if not (out / needed).exists():
            raise ValueError(f"{out} has no {needed}: not a finished tuning run")
    best = json.loads((out / "best_params.json").read_text())
    history = pd.read_parquet(out / "history.parquet")
    parts = [f"<h1>Tuning run {html.escape(out.name)}</h1>",
             f"<p>{html.escape(best['method'])}: {len(history)} candidates over "
             f"{history['iteration'].nunique()} iterations, {int(history['rollouts'].max())} rollouts.</p>"]
    if best.get("warning"):
        parts.append(f'<p class="warn">{html.escape(best["warning"])}</p>')
    ev = out / "evaluation.csv"
    if ev.exists():
        df = pd.read_csv(ev)
        parts += ["<h2>Evaluation: the tuned gains against the paper's</h2>",
                  "<p>Per group, from tune.evaluate (RMS and peak human force in N, balance deviation in rad, "
                  "falls, V at the end over V while moving; vs paper: the change in RMS force against the "
                  "working paper gains).</p>", _table(df)]
    figs = [f for f in (_embed(out / "paper_vs_tuned.png"), _embed(out / "loss_curves.png")) if f]
    if figs:
        parts += ["<h2>Figures</h2>", f'<div class="figs">{"".join(figs)}</div>']
    gif = _embed(out / "tuned.gif")
    if gif:
        parts += ["<h2>The tuned gains' run, animated</h2>", gif]
    parts += ["<h2>Search progress</h2>", _table(progress(history))]
    parts += ["<h2>Best candidate</h2>", f"<pre>{html.escape(json.dumps(best['best'], indent=1))}</pre>",
              _table(pd.DataFrame({"parameter": list(best["tuned"]), "tuned": list(best["tuned"].values()),
                                   "paper": [best["paper"][n] for n in best["tuned"]],
                                   "table_iv": [best["table_iv"][n] for n in best["tuned"]]}))]
    per = out / "evaluation_scenarios.csv"
    if per.exists():
        parts += ["<h2>Per scenario</h2>", _table(pd.read_csv(per))]
    engines = out / "engines.csv"
    if engines.exists():
        parts += ["<h2>The engines' agreement</h2>", _table(pd.read_csv(engines))]
    parts += ["<h2>Configuration</h2>", f"<pre>{html.escape((out / 'config.toml').read_text())}</pre>"]
    parts += ["<h2>Provenance</h2>", _table(pd.DataFrame(list(_provenance(out).items()), columns=["what", "value"]))]
    page = ("<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>twmm-jax run "
            f"{html.escape(out.name)}</title><style>{_STYLE}</style></head><body>" + "\n".join(parts) + "</body></html>")
    path = out / REPORT
    path.write_text(page, encoding="utf-8")
    return path


def _provenance(out: pathlib.Path) -> dict[str, str]:
    """What made the run (DIR/provenance.json, which tune.optimize writes at its end) and the report."""
    from twmm_jax import provenance

    run = out / PROVENANCE
    rows = {f"run {k}": str(v) for k, v in (json.loads(run.read_text()) if run.exists() else {}).items()}
    if not rows:
        rows["run"] = "not recorded (a run from before provenance.json)"
    rows.update({f"report {k}": str(v) for k, v in provenance.record().items()})
    rows["report written"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return rows


__all__ = ["PROVENANCE", "REPORT", "progress", "write"]
