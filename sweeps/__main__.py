"""python -m sweeps run|summarize: the sweep command.

    python -m sweeps run --out runs/sweep               # the default space (the tuner's default parameters)
    python -m sweeps run --space my.toml --out DIR --resume
    python -m sweeps summarize DIR
"""
from __future__ import annotations

import argparse
import sys
import tomllib


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sweeps", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="evaluate every row of a space into a Parquet dataset")
    r.add_argument("--space", help="a space TOML file (default: the built-in space)")
    r.add_argument("--out", required=True, help="the dataset directory")
    r.add_argument("--rows", type=int, help="override the space's row count (not for grid)")
    r.add_argument("--horizon", type=float, help="override the seconds simulated")
    r.add_argument("--chunk-size", type=int, default=None,
                   help="rows per compiled call (default 4096 on a GPU, 256 with the C engine)")
    r.add_argument("--engine", choices=("auto", "mjx", "c"), default="auto",
                   help="physics engine: mjx, c (MuJoCo's C engine), auto (mjx on a GPU, c on a CPU)")
    r.add_argument("--devices", type=int, default=None, help="use only this many local devices")
    r.add_argument("--precision", choices=("float32", "float64"), default="float32")
    r.add_argument("--deterministic", action="store_true",
                   help="XLA's deterministic GPU kernels: the same rows give the same bits (cost: docs/gpu.md)")
    r.add_argument("--resume", action="store_true", help="continue a sweep in --out, skipping rows written")
    r.add_argument("--no-progress", action="store_true")
    s = sub.add_parser("summarize", help="best rows, Pareto front and sensitivity plots of a dataset")
    s.add_argument("dir")
    s.add_argument("--top", type=int, default=5)
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    interrupted, restore = _watch_sigint()
    try:
        if args.command == "summarize":
            from sweeps import summarize as SU

            print(SU.report(SU.summarize(args.dir, top=args.top)))
            return 0
        return _run(args)
    except KeyboardInterrupt:
        return 130
    except Exception as e:
        # a Ctrl-C that reached a callback inside XLA or a Parquet write comes back wrapped in that
        # library's own error: it is still an interrupt (every part on disk is whole)
        if interrupted():
            print(f"interrupted ({type(e).__name__}); every part written is whole: continue with --resume",
                  file=sys.stderr)
            return 130
        if isinstance(e, ValueError):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    finally:
        restore()


def _watch_sigint():
    """Record a SIGINT (then raise KeyboardInterrupt as Python does): (was there one?, restore the
    handler there was before)."""
    import signal
    import threading

    seen = []
    if threading.current_thread() is not threading.main_thread():
        return (lambda: False), (lambda: None)  # signals are only delivered to the main thread
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        seen.append(signum)
        signal.default_int_handler(signum, frame)

    signal.signal(signal.SIGINT, handler)
    return (lambda: bool(seen)), (lambda: signal.signal(signal.SIGINT, previous))


def _run(args) -> int:
    from sweeps import space as SP

    if args.space:
        try:
            with open(args.space, "rb") as f:
                raw = tomllib.load(f)
        except OSError as e:
            raise ValueError(f"cannot read space file {args.space}: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"space file {args.space} is not valid TOML: {e}") from None
        space = SP.from_dict(raw)
    else:
        space = SP.default_space()
    if args.rows is not None:
        if args.rows < 1:
            raise ValueError(f"--rows must be positive, got {args.rows}")
        space = space._replace(rows=args.rows)
    if args.horizon is not None:
        if not 0 < args.horizon < float("inf"):
            raise ValueError(f"--horizon must be a positive, finite number of seconds, got {args.horizon}")
        space = space._replace(horizon=args.horizon)
    from twmm_jax import devices as D
    from twmm_jax import precision

    precision.set_deterministic(args.deterministic)
    D.initialize_distributed()
    precision.enable_compilation_cache()  # forward executables only: safe to cache (see precision.py)
    import jax

    from sweeps import run as R

    gpu = jax.default_backend() == "gpu"
    engine = args.engine if args.engine != "auto" else ("mjx" if gpu else "c")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ValueError(f"--chunk-size must be a positive number of rows, got {args.chunk_size}")
    chunk = args.chunk_size or (4096 if engine == "mjx" else 256)
    R.check_directory(args.out)  # before the header: a refused sweep prints its error alone
    print(f"sweep of {SP.n_rows(space)} rows ({space.design}) over {', '.join(a.name for a in space.axes)} "
          f"on {jax.default_backend()} with the {engine} engine; chunks of {chunk}", file=sys.stderr)
    summary = R.run(space, args.out, chunk_size=chunk, devices=args.devices, resume=args.resume,
                    precision=args.precision, progress=not args.no_progress, engine=engine)
    print(f"wrote {summary['rows_written']} of {summary['rows_total']} rows to {args.out} "
          f"in {summary['seconds']:.1f} s ({summary['rows_per_s']:.3g} rows/s, compilation included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
