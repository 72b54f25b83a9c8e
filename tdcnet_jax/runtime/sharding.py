"""Device mesh and batch sharding: the one place where data meets devices.

Data parallel only: a 1-D mesh over every device of every process, axis ``"data"``. Parameters and
optimizer state are replicated; batches are split along their leading axis. Each process loads its
own slice of the global batch (the global size / the process count) and ``host_to_global``
assembles the slices into global ``jax.Array``s without gathering them anywhere.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tdcnet_jax.errors import UserError

DATA_AXIS = "data"


def create_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: all devices of all hosts)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``"data"``, everything else whole."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_batch_size(global_batch_size: int, mesh: Mesh) -> None:
    """Raises UserError unless the global batch splits evenly over devices and processes."""
    n_dev = mesh.devices.size
    if global_batch_size % n_dev:
        raise UserError(
            f"batch size {global_batch_size} is not divisible by the {n_dev} devices of the mesh; "
            f"use a multiple of {n_dev}"
        )
    if global_batch_size % jax.process_count():
        raise UserError(
            f"batch size {global_batch_size} is not divisible by {jax.process_count()} processes"
        )


def host_to_global(host_batch: Mapping[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """Assembles per-process numpy batches into global arrays sharded along ``"data"``.

    host_batch: arrays whose leading axis is this process's slice of the global batch (processes
    hold consecutive slices, in process order). Keys whose values are not arrays (ids, strings)
    are left out: they stay on the host.
    """
    sharding = batch_sharding(mesh)
    out = {}
    for key, value in host_batch.items():
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
            continue
        out[key] = jax.make_array_from_process_local_data(sharding, value)
    return out


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places a pytree (params, optimizer state) on every device of the mesh."""
    return jax.device_put(tree, replicated_sharding(mesh))
