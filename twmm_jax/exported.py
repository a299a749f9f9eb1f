"""Traced programs kept on disk between processes (`jax.export`), so that a run pays a program's
Python trace once per code and configuration instead of once per process.

JAX's persistent compilation cache skips XLA's compilation, but a warm cache still traces and
lowers every program in Python first: for the hybrid's windowed gradient that is about a minute
of a GPU run's first generation (benchmarks/NOTES.md). `jit(fn, name, config, directory)` behaves
as `jax.jit(fn)`, except that the program it runs is the StableHLO that `jax.export` serialised
into `directory` the first time these arguments' shapes came with this name, configuration, code
and JAX: later processes deserialise it (well under a second) and trace nothing. Every process,
the first included, runs the exported program, so a run gives the same bits whether it found the
file or wrote it. Its numbers are `jax.jit(fn)`'s to round-off, not bit for bit (XLA fuses the
exported module differently; tests/test_exported.py).

The key holds everything the traced program depends on that its arguments do not carry: `name`
and `config` (what the closure was built from: the caller's job to pass all of it), the SHA-256
of this package's and `tune`'s source files and the robot's MJCF, the versions of jax, jaxlib,
MuJoCo and MJX, the backend, x64 and the matmul precision, and the arguments' tree and shapes.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import pathlib
import pickle
import warnings
from typing import Any, Callable

import jax

SUFFIX = ".jaxexport"


PACKAGES = ("twmm_jax", "tune")  # the project's packages a traced program's closures come from


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 over the sources of PACKAGES (installed beside this one) and the robot's MJCF: what
    a traced program of this project is built from."""
    root = pathlib.Path(__file__).parent.parent
    h = hashlib.sha256()
    for pkg in (root / name for name in PACKAGES):
        for f in sorted(p for p in pkg.rglob("*") if p.suffix in (".py", ".xml") and p.is_file()):
            h.update(str(f.relative_to(pkg.parent)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def model_digest(model) -> str:
    """SHA-256 of a loaded mujoco.MjModel as MuJoCo saves it (its binary MJB): a program that closes
    over a robot is another program for another variant (robot.load(variant=...)) or edited model."""
    import mujoco
    import numpy as np

    buf = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return hashlib.sha256(buf.tobytes()).hexdigest()


def _versions() -> dict[str, str]:
    import jaxlib
    import mujoco

    try:
        from importlib.metadata import version

        mjx = version("mujoco-mjx")
    except Exception:  # noqa: BLE001 - an uninstalled MJX is part of the key too
        mjx = "?"
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "mujoco": mujoco.__version__, "mjx": mjx,
            "backend": jax.default_backend(), "x64": str(jax.config.jax_enable_x64),
            "matmul": str(jax.config.jax_default_matmul_precision)}


def _spec(x) -> jax.ShapeDtypeStruct:
    """The abstract value of an argument's leaf (an array, a Python scalar or a ShapeDtypeStruct)."""
    if not (hasattr(x, "shape") and hasattr(x, "dtype")):
        x = jax.numpy.asarray(x)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=bool(getattr(x, "weak_type", False)))


def key_of(name: str, config: Any, args: tuple) -> str:
    """The file name's digest for `name` and `config` called with `args`."""
    leaves, tree = jax.tree.flatten(args)
    avals = [(tuple(s.shape), str(s.dtype), bool(s.weak_type)) for s in map(_spec, leaves)]
    blob = json.dumps({"name": name, "config": config, "code": code_digest(), "versions": _versions(),
                       "tree": str(tree), "avals": avals}, sort_keys=True, default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def export(fn: Callable, args: tuple):
    """(exported, out_tree): fn over args' leaves exported (jax.export; args may be abstract); its
    outputs' tree beside it."""
    from jax import export as jax_export

    leaves, tree = jax.tree.flatten(args)
    out_tree = []

    def flat(*xs):
        out = fn(*jax.tree.unflatten(tree, xs))
        ys, t = jax.tree.flatten(out)
        out_tree.append(t)
        return ys

    return jax_export.export(jax.jit(flat))(*map(_spec, leaves)), out_tree[0]


def write(path: pathlib.Path, exported, out_tree) -> None:
    """path atomically (a reader sees the whole file or none): the serialised module and the tree."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(pickle.dumps({"module": bytes(exported.serialize()), "out_tree": out_tree}))
    os.replace(tmp, path)


def read(path: pathlib.Path):
    """(exported, out_tree) as `write` kept them."""
    from jax import export as jax_export

    saved = pickle.loads(path.read_bytes())
    return jax_export.deserialize(bytearray(saved["module"])), saved["out_tree"]


def _on_several_devices(leaves) -> bool:
    return any(len(getattr(getattr(x, "sharding", None), "device_set", ())) > 1 for x in leaves)


def jit(fn: Callable, name: str, config: Any, directory: str | os.PathLike | None) -> Callable:
    """jax.jit(fn), its traced program kept in `directory` (None: plain jax.jit(fn), nothing kept).

    `config` is a JSON-able description of everything fn closes over (with `name`, the program's
    identity beyond its arguments). Arguments are pytrees of arrays; fn's outputs come back in its
    own tree. An unreadable or stale file is replaced. Arguments sharded over several devices, and
    a program jax.export cannot export (a warning says why), take plain jax.jit(fn)."""
    plain = jax.jit(fn)
    if directory is None:
        return plain
    folder = pathlib.Path(directory)
    loaded: dict[str, tuple[Callable, Any] | None] = {}

    def call(*args):
        leaves = jax.tree.leaves(args)
        if _on_several_devices(leaves):
            return plain(*args)
        key = key_of(name, config, args)
        if key not in loaded:
            loaded[key] = _load_or_export(fn, name, args, folder / f"{name}-{key}{SUFFIX}")
        if loaded[key] is None:
            return plain(*args)
        run, out_tree = loaded[key]
        return jax.tree.unflatten(out_tree, run(*leaves))

    return call


def _load_or_export(fn: Callable, name: str, args: tuple, path: pathlib.Path):
    """(the exported program jitted, its outputs' tree) from path, or exported now and written
    there; None where jax.export cannot export fn."""
    try:
        exported, out_tree = read(path)
    except Exception:  # noqa: BLE001 - missing, partial or unreadable: export it anew
        try:
            exported, out_tree = export(fn, args)
        except Exception as e:  # noqa: BLE001 - e.g. a custom call jax.export does not guarantee
            warnings.warn(f"twmm_jax.exported: {name} is traced in every process (jax.export failed: "
                          f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})", stacklevel=3)
            return None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write(path, exported, out_tree)
        except OSError:
            pass  # a read-only cache: this process keeps its own export
    return jax.jit(exported.call), out_tree


__all__ = ["PACKAGES", "SUFFIX", "code_digest", "export", "jit", "key_of", "model_digest", "read", "write"]
