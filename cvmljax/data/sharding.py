"""Data-parallel sharding: the mesh (one axis, "data"), its two shardings, multi-host start-up.

A Mesh over all devices with one axis "data"; each batch is split along "data", the state is
replicated, and XLA inserts the gradient and BatchNorm-statistics reductions, so BatchNorm sees
the global batch exactly as on one device. The same code runs on one CPU, several GPUs of one
host, or several hosts (the README's "GPUs and several hosts" says how to launch them).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def maybe_initialize_distributed() -> bool:
    """Calls jax.distributed.initialize when the environment asks for it (the README says how to launch).

    CVML_COORDINATOR=host:port with CVML_NUM_PROCESSES and CVML_PROCESS_ID, or CVML_DISTRIBUTED=1
    to let JAX detect the cluster (SLURM, Cloud TPU). Returns whether it initialised.
    """
    coordinator = os.environ.get("CVML_COORDINATOR")
    if coordinator:
        try:
            num_processes = int(os.environ["CVML_NUM_PROCESSES"])
            process_id = int(os.environ["CVML_PROCESS_ID"])
        except (KeyError, ValueError):
            raise ValueError(
                "CVML_COORDINATOR is set: CVML_NUM_PROCESSES and CVML_PROCESS_ID must be integers"
            ) from None
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
        return True
    if os.environ.get("CVML_DISTRIBUTED", "") in ("1", "true", "yes"):
        jax.distributed.initialize()
        return True
    return False


def make_mesh() -> Mesh:
    """A 1-D mesh over every device of every process, axis "data"."""
    return Mesh(np.asarray(jax.devices()), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))
