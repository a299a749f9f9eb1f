"""python -m tune.seeds: one tuning configuration run with several search seeds, judged side by side.

    python -m tune.seeds --out DIR                      # the device's default, seeds 0 to 3
    python -m tune.seeds --out DIR --seeds 0,1 --budget 168 --horizon 5   # any tune.optimize flag

Each seed is one `python -m tune.optimize --out DIR/seedN --seed N` run with the other flags
(evaluation included: DIR/seedN/evaluation.csv, `tune.evaluate`'s table). A finished seed is kept,
a stopped one resumed: run the same command again after a crash or a Ctrl-C. Then DIR/seeds.csv
and the printed table put each seed's tuned gains against the working paper gains on the paper's
scenario, the held-out set, the partner range and its turning carries, with the checks the CPU
default is held to:

- RMS human force at least 50 % lower on the paper's scenario and held out, 30 % on the partners,
  not higher through the partners' turns (tune.evaluate's `turning` group);
- peak force not higher, balance deviation not worse, and no fall, in each group;
- the platform still reconfigures after the stop: V at the end at most half of V while moving on
  the paper's scenario.
Beside the checks, the saving over the scenarios where neither set fell (`tune.evaluate`'s
`upright`: a fall ends the human's force, so a set that falls looks light), and DIR/seeds.png:
each group's savings by seed against the one asked, a seed's falls marked.
A DIR keeps the seeds and flags it was started with: other ones on a later call are an error.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time
from typing import Any

SEEDS = "seeds.json"  # the seeds and flags DIR was started with, and each call's wall time per seed
FIGURE = "seeds.png"
GROUPS = ("paper", "held_out", "partners", "turning")
# the RMS force saving asked of each group (turning: none asked, only not more force; its other
# checks, no fall above all, are the others')
FORCE_CUT = {"paper": 0.5, "held_out": 0.5, "partners": 0.3, "turning": 0.0}
V_RATIO = 0.5  # V at the end over V while moving, on the paper's scenario


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tune.seeds", description=__doc__.splitlines()[0], allow_abbrev=False,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]) + "\nOther flags go to every tune.optimize run.")
    ap.add_argument("--out", required=True, help="the directory (one tuning run per seed in it)")
    ap.add_argument("--seeds", default="0,1,2,3", help="comma-separated search seeds (non-negative integers)")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args, rest = parser().parse_known_args(argv)
    try:
        return run(args, rest)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2]; anything but distinct non-negative integers is an error naming it."""
    seeds = []
    for item in [x.strip() for x in text.split(",") if x.strip()]:
        if not item.isdigit():
            raise ValueError(f"--seeds takes non-negative integers, got {item!r}")
        seeds.append(int(item))
    if not seeds:
        raise ValueError("--seeds is empty")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds repeats a seed: {text!r}")
    return seeds


def run(args, rest: list[str]) -> int:
    seeds = parse_seeds(args.seeds)
    for flag in ("--out", "--resume", "--seed", "--no-evaluate", "--stop-after"):
        if any(a == flag or a.startswith(flag + "=") for a in rest):
            raise ValueError(f"{flag} is set by tune.seeds itself; leave it out")
    from twmm_jax import rundir

    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / SEEDS).exists():
        raise ValueError(f"{out} is not empty and not a tune.seeds directory; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    with rundir.held(out):
        info = _started(out, seeds, rest)
        for seed in seeds:
            _search(out, seed, rest, args.no_progress, info)
        table = judge(out, seeds)
    table.to_csv(out / "seeds.csv", index=False)
    figure(table, out / FIGURE)
    print(format_table(table))
    print(f"wrote {out / 'seeds.csv'} and {out / FIGURE}", file=sys.stderr)
    return 0


def _started(out: pathlib.Path, seeds: list[int], rest: list[str]) -> dict[str, Any]:
    """DIR/seeds.json, written on the first call; a later call must pass the same seeds and flags."""
    path = out / SEEDS
    if path.exists():
        info = json.loads(path.read_text())
        if info["seeds"] != seeds or info["flags"] != rest:
            raise ValueError(f"{out} was started with --seeds {','.join(map(str, info['seeds']))} and flags "
                             f"{' '.join(info['flags']) or '(none)'}; pass the same or choose another --out")
        return info
    info = {"seeds": seeds, "flags": rest, "calls": {}}
    path.write_text(json.dumps(info, indent=1))
    return info


def _search(out: pathlib.Path, seed: int, rest: list[str], quiet: bool, info: dict[str, Any]) -> None:
    """Run (or resume, or keep) one seed's tuning run, its evaluation included."""
    run_dir = out / f"seed{seed}"
    if (run_dir / "evaluation.csv").exists():
        print(f"seed {seed}: finished in {run_dir}, kept", file=sys.stderr)
        return
    if (run_dir / "checkpoint.pkl").exists():
        cmd = ["--resume", str(run_dir)]
    else:
        cmd = ["--out", str(run_dir), f"--seed={seed}", *rest]
    cmd = [sys.executable, "-m", "tune.optimize", *cmd] + (["--no-progress"] if quiet else [])
    print(f"seed {seed}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    code = subprocess.call(cmd)
    info["calls"].setdefault(str(seed), []).append({"wall_s": round(time.perf_counter() - t0, 1), "exit": code})
    (out / SEEDS).write_text(json.dumps(info, indent=1))
    if code != 0 or not (run_dir / "evaluation.csv").exists():
        raise ValueError(f"seed {seed}'s run in {run_dir} stopped (exit code {code}); run the same command again "
                         f"to resume it")


def judge(out: pathlib.Path, seeds: list[int]):
    """One row per seed and group: the tuned gains against the working paper gains, and the checks."""
    import pandas as pd

    rows = []
    for seed in seeds:
        ev = pd.read_csv(out / f"seed{seed}" / "evaluation.csv")
        for group in GROUPS:
            g = ev[ev["group"] == group].set_index("params")
            if "tuned" not in g.index or "paper" not in g.index:
                raise ValueError(f"{out / f'seed{seed}' / 'evaluation.csv'} has no tuned and paper rows for {group}")
            t, p = g.loc["tuned"], g.loc["paper"]
            cut = 1.0 - t["force_rms"] / p["force_rms"]
            row = {"seed": seed, "group": group, "scenarios": int(t["scenarios"]),
                   "force_rms_paper": p["force_rms"], "force_rms_tuned": t["force_rms"], "force_cut": cut,
                   "peak_paper": p["force_peak"], "peak_tuned": t["force_peak"],
                   "balance_paper": p["balance_rms"], "balance_tuned": t["balance_rms"],
                   "falls_paper": int(p["falls"]), "falls_tuned": int(t["falls"]), "v_ratio_tuned": t["v_ratio"],
                   # where neither set fell (an evaluation.csv from before the column: NaN)
                   "upright": t.get("upright", float("nan")),
                   "force_cut_upright": -t.get("burden_vs_paper_upright", float("nan"))}
            checks = {"force": cut >= FORCE_CUT[group], "peak": t["force_peak"] <= p["force_peak"],
                      "balance": t["balance_rms"] <= p["balance_rms"], "no_fall": int(t["falls"]) == 0}
            if group == "paper":
                checks["reconfigures"] = t["v_ratio"] <= V_RATIO
            row.update({f"ok_{k}": bool(v) for k, v in checks.items()})
            row["ok"] = all(checks.values())
            rows.append(row)
    return pd.DataFrame(rows)


def format_table(df) -> str:
    """The seeds' table as text: forces in N, the saving, and each check (x where it misses)."""
    mark = lambda ok: "ok" if ok else "x"  # noqa: E731
    lines = [f"{'seed':>4} {'group':<9} {'n':>2} {'RMS paper':>9} {'tuned':>7} {'saving':>7} {'asked':>6} "
             f"{'upright':>7} {'peak p/t':>13} {'balance p/t':>13} {'falls p/t':>9} {'V end/mv':>8}  checks"]
    for r in df.to_dict("records"):
        failed = [k[3:] for k in r if k.startswith("ok_") and r[k] is False]
        v = f"{r['v_ratio_tuned']:8.3f}" if r["group"] == "paper" else f"{'':8}"
        lines.append(
            f"{r['seed']:>4} {r['group']:<9} {r['scenarios']:>2} {r['force_rms_paper']:9.2f} {r['force_rms_tuned']:7.2f} "
            f"{-100 * r['force_cut']:+6.0f}% {0.0 - 100 * FORCE_CUT[r['group']]:+5.0f}% {_percent(r['force_cut_upright']):>7} "
            f"{r['peak_paper']:6.1f}/{r['peak_tuned']:<6.1f} {r['balance_paper']:6.4f}/{r['balance_tuned']:<6.4f} "
            f"{r['falls_paper']:>4}/{r['falls_tuned']:<4} {v}  {mark(r['ok'])}{' (' + ', '.join(failed) + ')' if failed else ''}")
    met = sorted({r["seed"] for r in df.to_dict("records")} - {r["seed"] for r in df.to_dict("records") if not r["ok"]})
    which = f" (seed{'s' if len(met) > 1 else ''} {', '.join(map(str, met))})" if met else ""
    lines.append(f"seeds meeting every check: {len(met) or 'none'} of {df['seed'].nunique()}{which}")
    return "\n".join(lines)


def _percent(cut: float) -> str:
    """A saving as the table's change in percent ('-45%'), '-' where it is not known (NaN)."""
    return "-" if cut != cut else f"{-100 * cut:+.0f}%"


def figure(df, path: pathlib.Path) -> pathlib.Path:
    """DIR/seeds.png: one panel per group, each seed's RMS force saving against the working paper
    gains (bars; hatched where the tuned gains fall in the group), its saving where neither set
    fell (dots) and the saving asked (a dashed line)."""
    import numpy as np

    from twmm_jax import plots

    plt = plots.plt
    groups = [g for g in GROUPS if g in set(df["group"])]
    fig, axes = plt.subplots(1, len(groups), figsize=(2.6 * len(groups), 3.4), sharey=True, squeeze=False)
    for ax, group in zip(axes[0], groups):
        g = df[df["group"] == group]
        x = np.arange(len(g))
        fell = g["falls_tuned"].to_numpy() > 0
        ok = g["ok"].to_numpy()
        bars = ax.bar(x, 100 * g["force_cut"].to_numpy(), color=np.where(ok, "tab:green", "tab:red"))
        for bar, f in zip(bars, fell):
            if f:
                bar.set_hatch("//")
        ax.plot(x, 100 * g["force_cut_upright"].to_numpy(), "ko", ms=4)
        ax.axhline(100 * FORCE_CUT[group], ls="--", color="k", lw=1)
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_xticks(x, [str(s) for s in g["seed"]])
        ax.set_xlabel("seed")
        ax.set_title(f"{group} ({int(g['scenarios'].iloc[0])})")
    axes[0][0].set_ylabel("RMS human force saving, %")
    fig.suptitle("each seed against the working paper gains: bars all scenarios (red: a check missed, hatched: "
                 "the tuned gains fall), dots where neither fell, dashed the saving asked", fontsize=8)
    return plots.save(fig, path)


if __name__ == "__main__":
    sys.exit(main())
