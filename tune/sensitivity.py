"""python -m tune.sensitivity: what each tunable parameter does to the loss, the burden and the
balance, one at a time: the working paper gains with one parameter divided and multiplied by a
factor (3 by default), evaluated on the default tuning run's training set (the same problem,
engine, horizon and loss as `python -m tune.optimize` on this device). The evidence behind the
default tuned set (params.DEFAULT_TUNED; docs/tuning.md, "Which parameters are tuned").

    python -m tune.sensitivity [--factor 3] [--params a,b,...] [--out FILE.csv]
"""
from __future__ import annotations

import argparse
import sys
import time

# what the tuner records (tune.problem.METRICS), beside the loss, per row
COLUMNS = ("force_rms", "force_peak", "balance_rms", "pitch_rate_rms", "v_ratio", "fell")


def one_at_a_time(names, base, low, high, factor: float):
    """[(param, factor, value)] and the (1 + 2 len(names), len(names)) values: the search's start
    (the base's, a term it leaves off at the middle of its bounds), then each parameter divided and
    multiplied by `factor`, kept strictly inside (low, high)."""
    import numpy as np

    from tune import transform as T

    theta0 = T.start_theta(np.array([float(getattr(base, n)) for n in names]), low, high)  # the search's start
    labels, thetas = [("base", 1.0, float("nan"))], [theta0]
    for j, n in enumerate(names):
        for f in (1.0 / factor, factor):
            th = theta0.copy()
            # inside the open box of the tuner's coordinates (a bound itself is z = +-inf)
            th[j] = np.clip(th[j] * f, low[j] * (1 + 1e-9), high[j] * (1 - 1e-9))
            labels.append((n, f, float(th[j])))
            thetas.append(th)
    return labels, np.array(thetas)


def table(factor: float = 3.0, names=None, gpu: bool | None = None):
    """A DataFrame, one row per (parameter, factor) and one for the base: the training set's
    metrics as the tuner records them (means over the scenarios, the worst peak and fall)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pandas as pd

    from tune import config as C
    from tune import problem as PR
    from tune import transform as T
    from twmm_jax import precision
    from twmm_jax import robot as rb
    from twmm_jax.control import params as P

    if not factor > 1.0:
        raise ValueError(f"--factor must be > 1, got {factor:g}")
    names = list(names or P.TUNABLE)
    for n in names:
        if n not in P.TUNABLE:
            raise ValueError(f"unknown parameter {n!r} in --params; tunable: {', '.join(P.TUNABLE)}")
    gpu = jax.default_backend() == "gpu" if gpu is None else gpu
    cfg = C.resolve(C.merge(C.defaults(gpu), {"tune": {"params": names, "engine": "mjx" if gpu else "c"}}))
    precision.set_precision(cfg["tune"]["precision"])
    problem = PR.build(cfg, rb.load())
    labels, thetas = one_at_a_time(names, problem.base, problem.low, problem.high, factor)
    z = T.to_z(thetas, problem.low, problem.high)
    ev = jax.device_get(problem.evaluate_batch(jnp.asarray(z), problem.scenarios.scenarios, problem.reference))
    rec = PR.record(ev)
    df = pd.DataFrame(labels, columns=["param", "factor", "value"])
    df["loss"] = np.asarray(ev.loss)
    for c in COLUMNS:
        df[c] = np.asarray(rec[c])
    return df, cfg


def format_table(df) -> str:
    lines = [f"{'param':16s} {'factor':>6s} {'value':>10s} {'loss':>8s} {'RMS|F| N':>8s} {'peak N':>7s} "
             f"{'balance':>7s} {'rate':>6s} {'V e/m':>6s} {'fell':>5s}"]
    for r in df.itertuples():
        lines.append(f"{r.param:16s} {r.factor:6.3g} {r.value:10.4g} {r.loss:8.3f} {r.force_rms:8.3f} {r.force_peak:7.2f} "
                     f"{r.balance_rms:7.4f} {r.pitch_rate_rms:6.3f} {r.v_ratio:6.3f} {r.fell:5.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tune.sensitivity", description=__doc__.split("\n\n")[0])
    ap.add_argument("--factor", type=float, default=3.0, help="each parameter divided and multiplied by this")
    ap.add_argument("--params", default="", help="comma-separated parameters (default: every tunable one)")
    ap.add_argument("--out", help="also write the table as CSV here")
    args = ap.parse_args(argv)
    try:
        names = [n for n in args.params.split(",") if n] or None
        t0 = time.time()
        df, cfg = table(args.factor, names)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t = cfg["tune"]
    print(f"tune.sensitivity: {len(df)} candidates x {cfg['scenarios']['n_random'] + len(cfg['scenarios']['names'])} "
          f"training scenarios x {t['horizon']:g} s, {t['engine']} engine, {t['precision']} ({time.time() - t0:.0f} s)")
    print(format_table(df))
    if args.out:
        df.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
