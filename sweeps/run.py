"""Run a sweep: every row of a space through the library's batch evaluation (twmm_jax.batch:
one compiled, sharded, metrics-only function over the scenario set), chunk by chunk, each
chunk a Parquet part (see dataset.py), on MJX or MuJoCo's C engine."""
from __future__ import annotations

import pathlib
import sys
import time
from typing import Any

import numpy as np

from sweeps import dataset
from sweeps import space as SP

METRIC_COLUMNS = ("loss", "force_rms", "force_peak", "human_work", "balance_rms", "balance_max", "pitch_rate_rms",
                  "fall_margin", "lean_rms", "lean_max", "v_end", "v_moving", "v_ratio", "phi_change", "settle_time",
                  "tracking_rms")


def manifest(space: SP.Space, precision: str, engine: str) -> dict[str, Any]:
    """What identifies a sweep: the resolved space, the precision and the engine (the id names all three)."""
    resolved = SP.to_dict(space)
    sid = SP.sweep_id(space) + ("" if precision == "float64" else "-f32") + ("" if engine == "mjx" else f"-{engine}")
    return {"sweep_id": sid, "space": resolved, "precision": precision, "engine": engine}


def status_of(fell: np.ndarray, diverged: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """'ok', 'fell' or 'diverged' per row (a non-finite metric counts as diverged)."""
    return np.where(diverged | ~finite, "diverged", np.where(fell, "fell", "ok"))


def check_directory(out: str | pathlib.Path) -> None:
    """Refuse (ValueError) a directory that holds a run of the other kind, or files that are no sweep."""
    from twmm_jax import rundir

    rundir.refuse_other_kind(pathlib.Path(out), "sweep")
    rundir.refuse_foreign(pathlib.Path(out), "sweep")


def run(space: SP.Space, out: str | pathlib.Path, *, chunk_size: int = 1024, devices: int | None = None,
        resume: bool = False, precision: str = "float32", progress: bool = True, engine: str = "mjx") -> dict[str, Any]:
    """Evaluate every row of `space` not yet in `out`; returns a summary (rows written, time, rate).

    Checks everything it can before compiling: the output directory, the resume, the devices.
    """
    out = pathlib.Path(out)
    if chunk_size < 1:
        raise ValueError(f"--chunk-size must be positive, got {chunk_size}")
    man = manifest(space, precision, engine)
    from twmm_jax import rundir

    check_directory(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot write to {out}: {e.strerror or e}") from None
    import jax

    # a second process on this sweep is refused before it touches the directory (the processes of
    # one multi-host sweep, which share it by design, each hold their own)
    lock = rundir.LOCK if jax.process_count() == 1 else f"{rundir.LOCK}.p{jax.process_index()}"
    with rundir.held(out, lock):
        dataset.prepare(out, man, resume)
        return _run(space, out, man, chunk_size=chunk_size, devices=devices, precision=precision, progress=progress,
                    engine=engine)


def _run(space: SP.Space, out: pathlib.Path, man: dict[str, Any], *, chunk_size: int, devices: int | None,
         precision: str, progress: bool, engine: str) -> dict[str, Any]:
    """run's work once DIR is ready and locked."""
    from twmm_jax import precision as prec

    prec.set_precision(precision)
    import jax

    from twmm_jax import batch as B
    from twmm_jax import devices as D
    from twmm_jax import provenance
    from twmm_jax import robot as rb
    from twmm_jax import scenarios as S
    from twmm_jax import sim
    from twmm_jax.control import controller as ctl
    from twmm_jax.control import params as P

    devs = D.local_devices(devices)
    robot = rb.load()
    scen = S.build(space.scenarios, float(robot.geometry.gravity))
    n_steps = sim.n_steps_for(robot, space.horizon if space.horizon is not None else scen.duration)

    values = SP.values(space)
    total = SP.n_rows(space)
    base = P.BASES[space.base]
    todo = np.setdiff1d(np.arange(total), dataset.done_rows(out))
    # several hosts: each takes every process_count-th chunk of what is left
    chunk = D.round_up(min(chunk_size, max(total, 1)), len(devs))
    chunks = [todo[i:i + chunk] for i in range(0, todo.size, chunk)]
    chunks = chunks[jax.process_index()::jax.process_count()]
    meta = {**man, "scenarios": list(scen.labels), "horizon_steps": n_steps, "dt": robot.dt,
            "decimation": sim.DECIMATION, **provenance.record(devs)}
    tag = f"p{jax.process_index()}"
    if not chunks:
        print(f"sweep {man['sweep_id']}: all {total} rows are already in {out}", file=sys.stderr)
        return {"rows_written": 0, "rows_total": total, "seconds": 0.0, "rows_per_s": float("nan")}

    mesh = D.batch_mesh(devs) if engine == "mjx" else None  # the C engine's callback runs on the host
    evaluate = B.make_set_evaluate(robot, n_steps, engine=engine, design=ctl.Design(**space.controller))
    batched = B.Batched(evaluate, mesh=mesh)
    dtype = np.float64 if precision == "float64" else np.float32

    def params_for(rows: np.ndarray) -> P.Params:
        fields = {n: (values[n][rows] if n in values else np.full(rows.size, float(getattr(base, n)))) for n in P.FIELDS}
        return P.Params(**{n: v.astype(dtype) for n, v in fields.items()})

    bar = _bar(todo.size if jax.process_count() == 1 else sum(c.size for c in chunks), progress, man["sweep_id"])
    best = np.inf
    written = 0
    t0 = time.perf_counter()
    try:
        for rows in chunks:
            ev = batched(params_for(rows), scen.scenarios, chunk_size=chunk)  # a short chunk is padded, not recompiled
            n = rows.size
            m = {name: np.asarray(getattr(ev.metrics, name)).astype(np.float64) for name in METRIC_COLUMNS if name != "loss"}
            m["loss"] = np.asarray(ev.loss).astype(np.float64)
            fell = np.asarray(ev.metrics.fell) > 0.5
            diverged = np.asarray(ev.metrics.diverged) > 0.5
            finite = np.all(np.isfinite(np.stack([v for k, v in m.items() if k != "settle_time"])), axis=0)
            columns = {"sweep_id": np.full(n, man["sweep_id"]), "row": rows.astype(np.int64)}
            columns.update({a.name: values[a.name][rows] for a in space.axes})
            columns.update({name: m[name] for name in METRIC_COLUMNS})
            columns["fell"] = fell
            columns["status"] = status_of(fell, diverged, finite)
            dataset.write_part(out, columns, meta, tag)
            written += n
            ok = m["loss"][~fell & finite]
            best = min(best, float(ok.min())) if ok.size else best
            bar.update(n)
            bar.set_postfix(best_loss=f"{best:.4g}", rows_per_s=f"{written / (time.perf_counter() - t0):.3g}")
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {written} rows written this run, every part whole; continue with --resume",
              file=sys.stderr)
        raise
    bar.close()
    seconds = time.perf_counter() - t0
    return {"rows_written": written, "rows_total": total, "seconds": seconds, "rows_per_s": written / seconds,
            "horizon_steps": n_steps, "device": meta["device"], "sweep_id": man["sweep_id"], "engine": engine}


def _bar(total: int, enabled: bool, label: str):
    from tqdm import tqdm

    return tqdm(total=total, unit="row", desc=f"sweep {label}", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


__all__ = ["METRIC_COLUMNS", "manifest", "run", "status_of"]
