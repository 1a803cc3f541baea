"""Spreading one batch of flights over all local accelerators with ``jax.sharding``.

The batch's leading (flight) axis is split over a 1-D mesh of the local devices; the terrain, the
MJX model and the controller are replicated. The step functions are written for one flight and
vmapped, so XLA's sharding propagation keeps every flight on its device through the whole scan,
with no communication between devices. On one device nothing changes. Tested on the CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``, where it writes the same shards as one device.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "flights"


def flight_mesh(devices=None) -> Mesh | None:
    """A 1-D mesh over the local devices, or None when there is only one."""
    devices = list(devices if devices is not None else jax.local_devices())
    return Mesh(np.array(devices), (AXIS,)) if len(devices) > 1 else None


def device_count(mesh: Mesh | None) -> int:
    return 1 if mesh is None else mesh.devices.size


def round_batch(batch: int, mesh: Mesh | None, multiple_of: int = 1) -> int:
    """The smallest batch ≥ ``batch`` that is a multiple of both the device count and ``multiple_of``,
    and at least 2 flights a device: XLA compiles a batch of 1 without its batch dimension, into a
    program whose rounding differs from every larger batch's (issue 20: results must not depend on
    the batch size), so a lone flight is simulated beside a copy of itself."""
    m = int(np.lcm(device_count(mesh), multiple_of))
    batch = max(batch, 2 * device_count(mesh))
    return -(-batch // m) * m


def shard_flights(tree, mesh: Mesh | None):
    """Put every array of ``tree`` on the mesh, split along its leading (flight) axis."""
    if mesh is None:
        return tree
    s = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, s), tree)


def replicate(tree, mesh: Mesh | None):
    """Put every array of ``tree`` on every device of the mesh."""
    if mesh is None:
        return tree
    s = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, s), tree)
