"""Reading a dataset back: its manifest, its flights' rows, its frames. The I/O edge for export and
the training loaders; needs nothing but pyarrow and OpenCV.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rfodg_jax.core.errors import RfodgError
from rfodg_jax.dataset.columns import PAPER_COLUMNS, REQUIRED_EXTRA


def sample_rows(stamp: np.ndarray) -> np.ndarray:
    """Rows that hold a sensor sample their predecessor did not: the zero-order hold of a
    ``*_stamp`` column undone (rows before the first sample excluded)."""
    s = np.nan_to_num(stamp, nan=-1.0)
    return np.flatnonzero((s >= 0) & np.r_[True, s[1:] != s[:-1]])


def named_rows(names: np.ndarray) -> np.ndarray:
    """Rows whose name column (``image_name``, ``depth_name``: object array, None where empty)
    names a file."""
    return np.flatnonzero(np.not_equal(names, None))


class DatasetError(RfodgError):
    """A folder that is not a complete, readable rfodg-jax dataset."""


class Dataset:
    """A dataset folder: ``manifest`` (dict) and per-flight row tables."""

    def __init__(self, root, require_complete: bool = True):
        self.root = Path(root).expanduser().resolve()
        man = self.root / "manifest.json"
        if not man.is_file():
            raise DatasetError(f"{self.root} holds no rfodg-jax dataset (no manifest.json)")
        try:
            self.manifest = json.loads(man.read_text())
        except ValueError as e:
            raise DatasetError(f"{man} is not valid JSON: {e}") from None
        if require_complete and not self.manifest.get("complete"):
            raise DatasetError(
                f"{self.root}: the dataset is incomplete (an interrupted run); rerun the same "
                "generate command to finish it"
            )
        shards = self.manifest.get("shards", [])
        if require_complete:
            missing = [s["path"] for s in shards if not (self.root / s["path"]).is_file()]
            if missing:
                raise DatasetError(
                    f"{self.root}: {len(missing)} shard(s) listed in manifest.json are missing: "
                    f"{', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}"
                )
        self._shard_of = {fid: s["path"] for s in shards for fid in s["flight_ids"]}

    @property
    def flight_ids(self) -> list[int]:
        return sorted(self._shard_of)

    @property
    def row_rate_hz(self) -> float:
        return float(self.manifest["rows"]["rate_hz"])

    def sensor(self, name: str) -> dict:
        return self.manifest["sensors"][name]

    @property
    def shard_paths(self) -> list[str]:
        return [s["path"] for s in self.manifest.get("shards", [])]

    def check_schema(self, shard: str) -> pa.Schema:
        """The shard's schema, checked against the dataset contract: the paper's 21 columns first,
        in the paper's order, then the required extras. Raises DatasetError naming the shard."""
        path = self.root / shard
        try:
            sch = pq.read_schema(path)
        except (OSError, pa.ArrowInvalid) as e:
            raise DatasetError(f"shard {path} is not a readable Parquet file: {e}") from None
        names = sch.names
        missing = [c for c in PAPER_COLUMNS if c not in names]
        if missing:
            raise DatasetError(f"shard {path} breaks the column schema: missing the paper's column(s) {missing}")
        bad = next((i for i, (a, b) in enumerate(zip(names, PAPER_COLUMNS)) if a != b), None)
        if bad is not None:
            raise DatasetError(
                f"shard {path} breaks the column schema: column {bad} is {names[bad]!r} where the "
                f"paper's order has {PAPER_COLUMNS[bad]!r}"
            )
        missing = [c for c in REQUIRED_EXTRA if c not in names]
        if missing:
            raise DatasetError(f"shard {path} breaks the column schema: missing column(s) {missing}")
        return sch

    def iter_flights(self, columns=None, shards=None):
        """Yield (flight_id, {column: NumPy array}) for every flight, reading each shard once (in
        the shards' order; flights in a shard sorted by flight_id)."""
        for shard in shards if shards is not None else self.shard_paths:
            t = pq.read_table(
                self.root / shard, columns=None if columns is None else list(dict.fromkeys(["flight_id", *columns]))
            )
            arrays = _to_numpy(t)
            fid = arrays["flight_id"]
            cuts = np.flatnonzero(np.diff(fid)) + 1
            for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(fid)]):
                if hi > lo:
                    yield int(fid[lo]), {k: v[lo:hi] for k, v in arrays.items()}

    def flight(self, flight_id: int, columns=None) -> pa.Table:
        """The rows of one flight, sorted by timestamp."""
        if flight_id not in self._shard_of:
            raise DatasetError(
                f"{self.root}: no flight {flight_id} (flights {self.flight_ids[:3]}…{self.flight_ids[-1:]})"
            )
        path = self.root / self._shard_of[flight_id]
        return pq.read_table(path, columns=columns, filters=[("flight_id", "=", int(flight_id))])

    def flight_arrays(self, flight_id: int, columns=None) -> dict:
        """{column: NumPy array} of one flight (strings as object arrays, nulls as None)."""
        return _to_numpy(self.flight(flight_id, columns))

    def image(self, rel_path: str) -> np.ndarray:
        """An RGB frame (H, W, 3) uint8, or a depth frame (H, W) uint16 as stored."""
        p = self.root / rel_path
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
        if img is None:
            raise DatasetError(f"frame {p} is missing or not a readable PNG")
        return img[..., ::-1].copy() if img.ndim == 3 else img


def _to_numpy(t: pa.Table) -> dict:
    out = {}
    for name in t.column_names:
        col = t.column(name)
        if pa.types.is_string(col.type):
            out[name] = np.asarray(col.to_pylist(), dtype=object)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out
