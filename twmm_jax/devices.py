"""Where batches run: a 1-D Mesh over the local devices (the batch axis), and multi-host start-up.

Every batched entry point (sweeps, the tuner's population) shards its leading axis over
`batch_mesh(n)` with `NamedSharding(mesh, PartitionSpec("batch"))`; the arrays it replicates
(scenario sets) use `PartitionSpec()`. Unbatched code never sees a device.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def initialize_distributed() -> bool:
    """jax.distributed.initialize() when the environment names a coordinator (multi-host runs).

    Reads JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID (or what a cluster
    manager such as SLURM sets, which JAX detects itself when TWMM_JAX_DISTRIBUTED=1). Returns True
    if it initialised. Call it before anything touches a device.
    """
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
        return True
    if os.environ.get("TWMM_JAX_DISTRIBUTED") == "1":
        jax.distributed.initialize()
        return True
    return False


def local_devices(limit: int | None = None) -> list:
    """This process's devices, the first `limit` of them; a one-line error if it asks for too many."""
    devices = jax.local_devices()
    if limit is None:
        return devices
    if limit < 1 or limit > len(devices):
        raise ValueError(f"--devices {limit}: this process has {len(devices)} device(s)")
    return devices[:limit]


def batch_mesh(devices: list) -> Mesh:
    """A 1-D mesh over `devices`, its axis named 'batch'."""
    return Mesh(np.asarray(devices), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def round_up(n: int, multiple: int) -> int:
    """The smallest multiple of `multiple` that is >= n."""
    return -(-n // multiple) * multiple


def describe(devices: list) -> str:
    """'4 x cpu' / '1 x NVIDIA H100 80GB HBM3' (the kind of the first device)."""
    d = devices[0]
    return f"{len(devices)} x {getattr(d, 'device_kind', d.platform)}"


__all__ = ["AXIS", "batch_mesh", "batch_sharding", "describe", "initialize_distributed", "local_devices",
           "replicated", "round_up"]
