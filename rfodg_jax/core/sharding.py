"""Spreading one batch of flights over all local accelerators with ``jax.sharding``.

The batch's leading (flight) axis is split over a 1-D mesh of the local devices; the terrain, the
MJX model and the controller are replicated. The rollout does not go through XLA's SPMD
partitioner: each device runs the single-device program on its own slice of the flights
(:func:`device_slices`, then :func:`join_flights` into arrays split over the mesh), because the
partitioned program rounds a few ops differently and a flight's rows would then depend on the
device count (issue 20). The renderer is still partitioned (its frames may differ by one level of
255 on rare pixels). On one device nothing changes. Tested on the CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``, where it writes the same shards as one device
at any batch size.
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


def device_slices(tree, mesh: Mesh):
    """Per device of the mesh, its own copy of ``tree``'s arrays: a sharded array's shard on that
    device (a replicated one's whole copy there), anything else put there. Run a single-device
    program on each (see :func:`rfodg_jax.job.batches.batch_chunks`) and join the results with
    :func:`join_flights`."""
    devs = list(mesh.devices.flat)

    def on(x, dev):
        if isinstance(x, jax.Array):
            for sh in x.addressable_shards:
                if sh.device == dev:
                    return sh.data
        return jax.device_put(x, dev)

    return [jax.tree_util.tree_map(lambda x, d=d: on(x, d), tree) for d in devs]


def join_flights(trees, mesh: Mesh, axis: int = 0):
    """One tree of global arrays split over the mesh along ``axis`` (the flight axis) from the per-device
    trees of :func:`device_slices` (no copy)."""
    spec = PartitionSpec(*([None] * axis + [AXIS]))
    s = NamedSharding(mesh, spec)

    def join(*xs):
        shape = list(xs[0].shape)
        shape[axis] *= len(xs)
        return jax.make_array_from_single_device_arrays(tuple(shape), s, list(xs))

    return jax.tree_util.tree_map(join, *trees)
