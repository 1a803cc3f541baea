"""Copies between the host and the device: device → host copies that overlap the device's next
work, and host arrays the CPU backend takes without a copy.

Rows and frames leave the device in big blocks (a packed chunk of rows, a chunk of frames). Copied
into ordinary (pageable) NumPy memory they cross at 1.5-2.0 GB/s on an H100 host, which caps a
job at about 1e7 rows/s or 8e3 frames/s; into page-locked (pinned) host memory, which the DMA
engine writes directly, at 48-54 GB/s (``scripts/bench.py`` ceilings).
"""

from __future__ import annotations

import jax
import numpy as np

# XLA on the CPU uses a host array as its own buffer when the data starts on a 64-byte boundary;
# otherwise it copies it (NumPy's large arrays start 16 bytes past one).
XLA_CPU_ALIGN = 64


def aligned_empty(shape, dtype) -> np.ndarray:
    """An uninitialised NumPy array whose data starts on a 64-byte boundary, so that on the CPU
    ``jnp.asarray`` / a jitted call takes it as it is instead of copying it into fresh memory (the
    kernel then zeroes every new page: on a 2-core machine a second of system time per few hundred
    MB). On an accelerator it is copied to the device as any array. Filled by the caller; once
    handed to JAX it must not be written while JAX may still read it."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.empty(n + XLA_CPU_ALIGN, np.uint8)
    off = -raw.ctypes.data % XLA_CPU_ALIGN
    return raw[off : off + n].view(dtype).reshape(shape)


def start_host_copy(x: jax.Array) -> jax.Array:
    """Start copying ``x`` to the host and return at once; ``np.asarray`` of the result waits for it.

    On an accelerator the copy goes into page-locked (pinned) host memory, which the DMA engine
    writes directly: 48-54 GB/s on an H100 host against 1.5-2.0 GB/s into ordinary NumPy memory
    (``scripts/bench.py`` ceilings). It is enqueued behind the computation that makes ``x``, so it
    overlaps whatever the device runs next. On the CPU the array already is host memory."""
    if jax.default_backend() == "cpu":
        return x
    try:
        return jax.device_put(x, x.sharding.with_memory_kind("pinned_host"))
    except (ValueError, TypeError, NotImplementedError, jax.errors.JaxRuntimeError):  # no pinned host memory here
        x.copy_to_host_async()
        return x
