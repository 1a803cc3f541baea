"""The row spool: a disk-backed buffer of one batch's rows.

The simulator produces rows time chunk by time chunk for a whole batch of flights, but shards are
sorted by (flight_id, timestamp). The spool bridges the two: one memory-mapped (flights × rows)
array per column in a temporary folder, filled chunk by chunk, read back flight group by flight
group. Host memory stays bounded by one chunk plus one shard; the OS pages the rest to disk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class BatchSpool:
    """Column name → memmap (n_flights, n_rows) in ``folder``."""

    def __init__(self, folder, n_flights: int, n_rows: int, dtypes: dict):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.arrays = {
            name: np.lib.format.open_memmap(self.folder / f"{name}.npy", mode="w+", dtype=dt, shape=(n_flights, n_rows))
            for name, dt in dtypes.items()
        }

    def put(self, row0: int, chunk: dict, n_valid_rows: int):
        """Store a chunk {name: (rows, flights)} at rows [row0, row0 + n_valid_rows)."""
        for name, arr in self.arrays.items():
            n_f = arr.shape[0]
            arr[:, row0 : row0 + n_valid_rows] = np.asarray(chunk[name])[:n_valid_rows, :n_f].T

    def flight(self, name: str, i: int, n_rows: int) -> np.ndarray:
        return np.asarray(self.arrays[name][i, :n_rows])

    def close(self):
        for arr in self.arrays.values():
            arr._mmap.close()
        self.arrays = {}
        for f in self.folder.glob("*.npy"):
            f.unlink()
        self.folder.rmdir()
