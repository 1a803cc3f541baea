"""Writing rows: a disk-backed spool for one batch, and atomic Parquet shards.

The simulator produces rows time chunk by time chunk for a whole batch of flights, but shards are
sorted by (flight_id, timestamp). The spool bridges the two: one memory-mapped (flights × rows)
array per column in a temporary folder, filled chunk by chunk, read back flight group by flight
group. Host memory stays bounded by one chunk plus one shard; the OS pages the rest to disk.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rfodg_jax.dataset import columns as cols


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
            arr._mmap.close()  # noqa: SLF001  (release the file before the folder is removed)
        self.arrays = {}
        for f in self.folder.glob("*.npy"):
            f.unlink()
        self.folder.rmdir()


def sha256_of(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(path, columns: dict, metadata: dict | None = None, compression: str = "zstd") -> dict:
    """Write one Parquet shard from {column: 1-D array}; complete or absent (temp name + rename).

    Returns {"rows", "sha256"}."""
    path = Path(path)
    schema = cols.schema(columns)
    fields = []
    for f in schema:
        desc = cols.DESCRIPTIONS.get(f.name)
        fields.append(f.with_metadata({"description": desc}) if desc else f)
    meta = {b"rfodg_jax": json.dumps(metadata or {}, sort_keys=True).encode()}
    schema = pa.schema(fields, metadata=meta)
    table = pa.table([pa.array(np.asarray(columns[f.name]), type=f.type) for f in schema], schema=schema)
    tmp = path.with_name(path.name + ".tmp")
    try:
        pq.write_table(table, tmp, compression=compression, row_group_size=1 << 17, write_statistics=True)
        digest = sha256_of(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"rows": table.num_rows, "sha256": digest}


def write_json_atomic(path, obj) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=False, allow_nan=False, default=_json_default)
        f.write("\n")
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
