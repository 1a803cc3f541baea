"""The row spool: a disk-backed buffer of one batch's rows.

The simulator produces rows time chunk by time chunk for a whole batch of flights, but shards are
sorted by (flight_id, timestamp). The spool bridges the two: one memory-mapped (flights × rows)
array per column in a temporary folder, filled chunk by chunk, read back flight group by flight
group. Host memory stays bounded by one chunk plus one shard; the OS pages the rest to disk.

The files' blocks are allocated up front (posix_fallocate): a memory-mapped file that is only
sparse gets its blocks when a page is first written, and on a full disk that is a SIGBUS that kills
the process; allocated, a full disk is an ordinary OSError (ENOSPC) when the spool is made.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np


class BatchSpool:
    """Column name → memmap (n_flights, n_rows) in ``folder``."""

    def __init__(self, folder, n_flights: int, n_rows: int, dtypes: dict):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.arrays = {}
        try:
            for name, dt in dtypes.items():
                path = self.folder / f"{name}.npy"
                self.arrays[name] = np.lib.format.open_memmap(path, mode="w+", dtype=dt, shape=(n_flights, n_rows))
                _allocate(path)
        except BaseException:
            self.close()
            raise

    def put(self, row0: int, chunk: dict, n_valid_rows: int):
        """Store a chunk {name: (rows, flights)} at rows [row0, row0 + n_valid_rows)."""
        for name, arr in self.arrays.items():
            n_f = arr.shape[0]
            arr[:, row0 : row0 + n_valid_rows] = np.asarray(chunk[name])[:n_valid_rows, :n_f].T

    def flight(self, name: str, i: int, n_rows: int) -> np.ndarray:
        return np.asarray(self.arrays[name][i, :n_rows])

    def close(self):
        """Unmap and remove the spool's files (also after a failed start)."""
        for arr in self.arrays.values():
            arr._mmap.close()
        self.arrays = {}
        for f in self.folder.glob("*.npy"):
            f.unlink()
        self.folder.rmdir()


def _allocate(path: Path) -> None:
    """Reserve the file's blocks now (see the module docstring)."""
    fd = os.open(path, os.O_RDWR)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as e:
        # a filesystem that cannot preallocate keeps the sparse file (the old behaviour)
        if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, getattr(errno, "ENOTSUP", errno.EOPNOTSUPP)):
            raise
    finally:
        os.close(fd)
