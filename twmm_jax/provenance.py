"""What made a result: package, git commit, library versions, device and date (for file metadata)."""
from __future__ import annotations

import datetime
import importlib.metadata
import pathlib
import subprocess


def git_commit() -> str:
    """The checkout's HEAD commit (with '+dirty' if it has uncommitted changes), or 'unknown'."""
    root = pathlib.Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def record(devices=None) -> dict[str, str]:
    """Provenance of a run on `devices` (default: JAX's local devices)."""
    import jax

    devices = devices or jax.local_devices()
    d = devices[0]
    return {
        "package": f"twmm-jax {_version('twmm-jax')}",
        "git_commit": git_commit(),
        "jax": jax.__version__,
        "mujoco": _version("mujoco"),
        "mujoco_mjx": _version("mujoco-mjx"),
        "device": f"{len(devices)} x {getattr(d, 'device_kind', d.platform)} ({d.platform})",
        "processes": str(jax.process_count()),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


__all__ = ["git_commit", "record"]
