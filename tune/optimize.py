"""python -m tune.optimize: tune the controller against the human's burden and the robot's stability.

    python -m tune.optimize --out runs/tune                    # the default run (CPU- or GPU-sized)
    python -m tune.optimize --config my.toml --iterations 100 --out DIR
    python -m tune.optimize --method cmaes --out DIR            # a baseline, same rollout budget
    python -m tune.optimize --method hybrid --window 1.0 --out DIR   # CMA-ES + windowed gradient steps
    python -m tune.optimize --resume DIR                        # continue a killed run
    python -m tune.optimize --size cpu --out DIR                # the CPU default's size on any device

Every config key is a flag: [tune] keys as --key (dashes for underscores), the other sections as
--section.key (e.g. --weights.burden 2, --scenarios.n_random 3, --bounds.wheel_kp 100,5000).
Writes DIR/config.toml, history.parquet, checkpoint.pkl, best_params.json, loss_curves.png,
paper_vs_tuned.png and the held-out evaluation (tune.evaluate).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time
import tomllib
from typing import Any

from tune import checkpoint as CK
from tune import config as C

CONFIG = "config.toml"
# the flags a --resume may carry: they change neither the search nor its result
RESUME_FLAGS = ("resume", "devices", "no_evaluate", "no_progress", "stop_after")


def _flag_type(default):
    if isinstance(default, bool):
        return _boolean
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, (list, tuple)):
        return lambda s: [_scalar(x) for x in s.split(",") if x]
    return str


def _boolean(s: str) -> bool:
    if s.lower() in ("1", "true", "yes"):
        return True
    if s.lower() in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def _scalar(s: str):
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    return s


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tune.optimize", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--config", help="a TOML file of [tune], [bounds], [weights], [scenarios], [evaluate]")
    ap.add_argument("--out", help="the run directory")
    ap.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    ap.add_argument("--devices", type=int, default=None, help="use only this many local devices")
    ap.add_argument("--size", choices=("cpu", "gpu"), default=None,
                    help="the defaults of a CPU or a GPU run, whatever the device (default: the device's)")
    ap.add_argument("--no-evaluate", action="store_true", help="skip the held-out evaluation at the end")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # tests: stop cleanly
    base = C.defaults(gpu=False)
    for key, default in base["tune"].items():
        ap.add_argument(f"--{key.replace('_', '-')}", dest=f"tune.{key}", type=_flag_type(default), default=None,
                        help=f"[tune] {key} (default {default!r} on a CPU)")
    for section in ("weights", "controller", "scenarios", "evaluate"):
        for key, default in base[section].items():
            ap.add_argument(f"--{section}.{key}", dest=f"{section}.{key}", type=_flag_type(default), default=None,
                            help=f"[{section}] {key}")
    for name in C.DEFAULT_BOUNDS:
        ap.add_argument(f"--bounds.{name}", dest=f"bounds.{name}", type=_flag_type([]), default=None,
                        metavar="LOW,HIGH", help=argparse.SUPPRESS)
    return ap


def configuration(args, gpu: bool) -> dict[str, Any]:
    """Defaults for the device, then the file, then the flags; validated."""
    cfg = C.defaults(gpu)
    if args.config:
        try:
            with open(args.config, "rb") as f:
                cfg = C.merge(cfg, tomllib.load(f))
        except OSError as e:
            raise ValueError(f"cannot read config file {args.config}: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"config file {args.config} is not valid TOML: {e}") from None
    flags: dict[str, dict] = {}
    for dest, value in vars(args).items():
        if "." in dest and value is not None:
            section, key = dest.split(".", 1)
            flags.setdefault(section, {})[key] = value
    return C.resolve(C.merge(cfg, flags))


def _write_config(out: pathlib.Path, cfg: dict[str, Any]) -> None:
    import tomli_w

    (out / CONFIG).write_bytes(tomli_w.dumps(cfg).encode())


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        return run(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; the last checkpoint is kept: continue with --resume DIR", file=sys.stderr)
        return 130


def _device_is_gpu() -> bool:
    import jax

    return jax.default_backend() == "gpu"


def sized_for_gpu(args) -> bool:
    """Whether the defaults are a GPU run's: --size, or the device."""
    return _device_is_gpu() if args.size is None else args.size == "gpu"


def _changing_flags(args) -> list[str]:
    """The flags given with --resume that could change the run (every flag but RESUME_FLAGS)."""
    given = []
    for dest, value in vars(args).items():
        if dest in RESUME_FLAGS or value is None or value is False:
            continue
        section, _, key = dest.rpartition(".")
        given.append("--" + (key.replace("_", "-") if section in ("", "tune") else f"{section}.{key}"))
    return given


def config_digest(out: pathlib.Path) -> str:
    """The SHA-256 of DIR/config.toml as written: a resumed run must find the file it started with."""
    import hashlib

    return hashlib.sha256((out / CONFIG).read_bytes()).hexdigest()


def run(args) -> int:
    """The run of `args`, DIR locked for its life (rundir.held)."""
    import contextlib

    with contextlib.ExitStack() as stack:
        return _run(args, stack)


def _run(args, stack) -> int:
    from twmm_jax import devices as D
    from twmm_jax import rundir

    D.initialize_distributed()
    if args.resume:
        out = pathlib.Path(args.resume)
        changing = _changing_flags(args)
        if changing:
            raise ValueError(f"--resume continues a run as it was configured; {', '.join(changing)} would change it "
                             f"(start a new run with --out for another configuration)")
        rundir.refuse_other_kind(out, "tuning run")
        if not (out / CONFIG).exists():
            raise ValueError(f"{out} has no {CONFIG}: not a tuning run to resume")
        stack.enter_context(rundir.held(out))
        state = CK.load(out)
        started = state.get("config_digest")  # None: a checkpoint older than the digest
        if started is not None and started != config_digest(out):
            raise ValueError(f"{out / CONFIG} was edited after the run started; --resume continues the run as it was "
                             f"configured: restore the file, or start a new run with --out")
        with open(out / CONFIG, "rb") as f:
            cfg = C.saved(tomllib.load(f))
    else:
        if not args.out:
            raise ValueError("--out DIR is required (or --resume DIR)")
        gpu = _device_is_gpu()
        cfg = configuration(args, sized_for_gpu(args))
        if cfg["tune"]["engine"] == "auto":  # resolved once, and written: a resumed run keeps it
            cfg["tune"]["engine"] = "mjx" if gpu else "c"
        out = pathlib.Path(args.out)
        rundir.refuse_other_kind(out, "tuning run")
        rundir.refuse_foreign(out, "tuning run")
        if (out / CK.CHECKPOINT).exists():
            raise ValueError(f"{out} already holds a tuning run; continue it with --resume {out} or choose another --out")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"cannot write to {out}: {e.strerror or e}") from None
        stack.enter_context(rundir.held(out))
        try:
            _write_config(out, cfg)
        except OSError as e:
            raise ValueError(f"cannot write to {out}: {e.strerror or e}") from None
        state = None
    return _optimize(cfg, out, state, args)


def _optimize(cfg: dict[str, Any], out: pathlib.Path, state, args) -> int:
    t = cfg["tune"]
    from twmm_jax import precision

    precision.set_deterministic(t["deterministic"])
    precision.set_precision(t["precision"])
    if os.environ.get("TWMM_JAX_NO_CACHE") != "1":  # a warm cache turns minutes of compilation into seconds
        precision.enable_compilation_cache()
    import jax
    import numpy as np
    from tqdm import tqdm

    from tune import methods as M
    from tune import problem as PR
    from tune import report
    from twmm_jax import devices as D
    from twmm_jax import robot as rb

    devs = D.local_devices(args.devices)
    robot = rb.load()
    problem = PR.build(cfg, robot)
    method = t["method"]
    d, n_sc = len(problem.names), problem.scenarios.size
    lam = M.population_size(method, t, d)
    sharding = D.batch_sharding(D.batch_mesh(devs)) if len(devs) > 1 and lam % len(devs) == 0 else None
    opt = M.METHODS[method](problem, t, sharding, cfg)
    total = M.iterations_for(method, t, d, n_sc)
    engine = "mjx (gradient)" if method == "gradient" else f"{problem.engine} engine"
    steps = (f"x {problem.n_steps} steps" if len(problem.buckets) == 1 else  # batches of different lengths
             "(" + " + ".join(f"{len(idx)} x {n}" for idx, n in problem.buckets) + " steps)")
    polished = (f" ({total - t['polish']} generations, then {t['polish']} compass step{'s' * (t['polish'] > 1)} of {2 * d} candidates)"
                if method == "cmaes" and t["polish"] else "")
    print(f"tune.optimize: {method} over {d} parameters, {lam} candidates x {n_sc} scenarios {steps}, "
          f"{total} iterations{polished}, on {D.describe(devs)} ({jax.default_backend()}, {t['precision']}, {engine})", file=sys.stderr)
    if state is None:
        rng = np.random.default_rng(t["seed"])
        state = {"iteration": 0, "method": method, "search": opt.init(rng), "history": [], "elapsed": 0.0,
                 "config_digest": config_digest(out)}
        CK.save(out, state)
    elif state["iteration"] >= total:
        print(f"{out}: all {total} iterations are done", file=sys.stderr)
    bar = tqdm(total=total, initial=state["iteration"], unit="it", disable=args.no_progress, file=sys.stderr,
               dynamic_ncols=True, desc=method)
    best = min((r["loss"] for r in state["history"] if r["finite"] and r["fell"] < 0.5), default=np.inf)
    skipped = sum(1 for r in state["history"] if not r["finite"])
    dropped = sum(int(r["dropped"]) for r in state["history"])
    windows = sum(int(r.get("windows", 0)) for r in state["history"])  # the hybrid's windowed gradients
    stop_at = total if args.stop_after is None else min(total, args.stop_after)
    time_limit = float(t["time_limit"])

    def out_of_time() -> bool:  # tune.time_limit: the search's seconds (elapsed_s), checked between iterations
        return time_limit > 0 and state["elapsed"] >= time_limit

    while state["iteration"] < stop_at and not out_of_time():
        t0 = time.perf_counter()
        search, z, loss, aux, gnorm, finite = opt.advance(state["search"])
        dt = time.perf_counter() - t0
        i = state["iteration"]
        rollouts = (state["history"][-1]["rollouts"] if state["history"] else 0) + len(z) * n_sc  # a polish step: 2 d
        new_rows = M.rows(method, i, problem, z, loss, aux, gnorm, finite, state["elapsed"] + dt, dt, rollouts)
        state = {**state, "iteration": i + 1, "search": search, "history": state["history"] + new_rows,
                 "elapsed": state["elapsed"] + dt}
        ok = np.asarray(finite) & (np.asarray(aux["fell"]) < 0.5)
        if ok.any():
            best = min(best, float(np.min(np.asarray(loss)[ok])))
        if method == "gradient":
            skipped += int(np.sum(~np.asarray(finite)))
        if method in ("gradient", "hybrid"):
            dropped += int(np.sum(aux["dropped"]))
            windows += int(np.sum(aux.get("windows", 0)))
        j = int(np.nanargmin(np.where(np.isfinite(loss), loss, np.inf)))
        bar.update(1)
        post = dict(loss=f"{float(loss[j]):.4g}", best=f"{best:.4g}", burden=f"{float(aux['force_rms'][j]):.3g}N",
                    balance=f"{float(aux['balance_rms'][j]):.3g}", falls=int(np.sum(np.asarray(aux["fell"]) > 0.5)))
        if method == "gradient":
            post.update(gnorm=f"{float(gnorm[j]):.3g}", skipped=skipped, dropped=dropped)
        if method == "hybrid":
            post.update(gnorm=f"{float(np.nanmax(np.where(np.isfinite(gnorm), gnorm, np.nan), initial=0.0)):.3g}",
                        windows_dropped=f"{dropped}/{windows}")
        bar.set_postfix(**post)
        if state["iteration"] % t["checkpoint_every"] == 0 or state["iteration"] == total:
            CK.save(out, state)
    bar.close()
    CK.save(out, state)
    if method == "hybrid":
        print(f"{dropped} of {windows} windows left out of the hybrid's gradients (fallen, before a fall, "
              f"not finite, or past tune.window_outlier)", file=sys.stderr)
    if method == "gradient":
        updates = sum(1 for r in state["history"])
        print(f"{skipped} of {updates} updates skipped for a gradient no scenario gave finitely; "
              f"{dropped} scenario gradients left out of their set's mean as non-finite", file=sys.stderr)
    if out_of_time() and state["iteration"] < total:
        print(f"the time limit ({time_limit:g} s) ended the search after {state['iteration']} of {total} iterations "
              f"({state['elapsed']:.1f} s)", file=sys.stderr)
    elif state["iteration"] < total:
        print(f"stopped after {state['iteration']} of {total} iterations; continue with --resume {out}", file=sys.stderr)
        return 0
    summary = report.finish(out, cfg, problem, state["history"], robot, figure=args.no_evaluate)
    print(json.dumps(summary["best"], indent=1))
    if not args.no_evaluate:
        from tune import evaluate as EV

        # a run on MJX is checked in MuJoCo's C engine; a run on the C engine already is the C
        # engine's (tune.evaluate DIR adds MJX, which a CPU runs at ~1 % of the C engine's speed)
        on_mjx = cfg["tune"]["engine"] == "mjx"
        df, engines = EV.evaluate(out, robot=robot, check_engines=on_mjx, animate=True)
        print(EV.format_table(df))
        print(EV.new_falls_line(out))
        if on_mjx:
            print(EV.format_engines(engines))
        else:
            print(f"trained and evaluated in MuJoCo's C engine; `python -m tune.evaluate {out}` adds the paper's "
                  f"scenario in MJX beside it")
    from tune import html_report
    from twmm_jax import provenance

    (out / html_report.PROVENANCE).write_text(json.dumps(provenance.record(), indent=1))
    print(f"wrote {html_report.write(out)}", file=sys.stderr)
    if summary.get("warning"):
        print(summary["warning"], file=sys.stderr)  # again as the last line, after the tables
    return 0


if __name__ == "__main__":
    sys.exit(main())
