"""Reading a dataset back: its manifest, its flights' rows, its frames. The I/O edge for export and
the training loaders; needs nothing but pyarrow and OpenCV.

Every path the manifest names is checked to stay inside the dataset, every shard is checked
against the manifest's sha256 and row count before its first use, and every frame is checked to be
a whole PNG before it is decoded (:mod:`rfodg_jax.dataset.integrity`; ``verify=False`` skips the
sha256, the one costly check).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rfodg_jax.dataset.columns import PAPER_COLUMNS, REQUIRED_EXTRA
from rfodg_jax.dataset.integrity import (
    DatasetError,
    FrameError,
    IntegrityError,
    check_png,
    check_tiff,
    inside,
    png_bytes,
    verify_shard,
)

__all__ = ["Dataset", "DatasetError", "FrameError", "IntegrityError", "named_rows", "sample_rows"]

REGION_RASTERS = ("dem", "dsm", "ortho")  # region keys that name GeoTIFFs (region.overview is a PNG)


def sample_rows(stamp: np.ndarray) -> np.ndarray:
    """Rows that hold a sensor sample their predecessor did not: the zero-order hold of a
    ``*_stamp`` column undone (rows before the first sample excluded)."""
    s = np.nan_to_num(stamp, nan=-1.0)
    return np.flatnonzero((s >= 0) & np.r_[True, s[1:] != s[:-1]])


def named_rows(names: np.ndarray) -> np.ndarray:
    """Rows whose name column (``image_name``, ``depth_name``: object array, None where empty)
    names a file."""
    return np.flatnonzero(np.not_equal(names, None))


class Dataset:
    """A dataset folder: ``manifest`` (dict) and per-flight row tables.

    ``verify`` (default True): check each shard's sha256 against the manifest before this object
    first reads it (once per shard; the verdict is kept), at the cost of reading the shard's bytes
    once more (docs/dataset.md gives the throughput). ``verify=False`` skips only that hash; paths,
    row counts and PNG structure are always checked."""

    def __init__(self, root, require_complete: bool = True, verify: bool = True):
        self.root = Path(root).expanduser().resolve()
        self.verify = bool(verify)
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
        # path → (the manifest key naming it, its record); every path contained before any is opened
        self._records = {}
        for i, s in enumerate(shards):
            what = f"manifest key shards[{i}].path"
            inside(self.root, s.get("path"), what)
            self._records[s["path"]] = (what, s)
        if require_complete:
            missing = [s["path"] for s in shards if not (self.root / s["path"]).is_file()]
            if missing:
                raise DatasetError(
                    f"{self.root}: {len(missing)} shard(s) listed in manifest.json are missing: "
                    f"{', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}"
                )
        self._shard_of = {fid: s["path"] for s in shards for fid in s["flight_ids"]}
        self._checked: dict = {}  # shard → its verdict: the sha256 computed (None unhashed), or the error
        self._region_checked: dict = {}

    @property
    def digests(self) -> dict:
        """{shard: sha256} of the shards this object has hashed and found as the manifest records."""
        return {k: v for k, v in self._checked.items() if isinstance(v, str)}

    def shard_file(self, shard: str) -> Path:
        """The file of a shard named in the manifest, checked before this object first uses it:
        inside the dataset, its sha256 (when ``verify``) and its row count as the manifest records
        them. Raises IntegrityError naming the shard, or DatasetError."""
        if shard not in self._records:
            raise DatasetError(f"{self.root}: {shard!r} is not a shard listed in manifest.json")
        what, rec = self._records[shard]
        path = inside(self.root, shard, what)
        verdict = self._checked.get(shard, ...)
        if verdict is ...:
            try:
                verdict = verify_shard(path, rec, what, digest=self.verify)
            except DatasetError as e:
                verdict = e
            self._checked[shard] = verdict
        if isinstance(verdict, DatasetError):
            raise verdict
        return path

    def check_shards(self, flight_ids=None) -> None:
        """Check now (:meth:`shard_file`) every shard holding one of ``flight_ids`` (default: every
        shard), so that a command stops before it writes anything."""
        if flight_ids is None:
            shards = self.shard_paths
        else:
            shards = dict.fromkeys(self._shard_of[f] for f in flight_ids if f in self._shard_of)
        for shard in shards:
            self.shard_file(shard)

    def region_path(self, key: str) -> Path:
        """The file of manifest key ``region.<key>`` (dem, dsm, ortho, overview), contained in the
        dataset; the rasters (dem, dsm, ortho) are checked to be TIFF files when they exist. The file
        need not exist. Raises DatasetError naming the key."""
        rel = (self.manifest.get("region") or {}).get(key)
        if rel is None:
            raise DatasetError(f"{self.root}: manifest.json has no region.{key}")
        what = f"manifest key region.{key}"
        p = inside(self.root, rel, what)
        if key in REGION_RASTERS and key not in self._region_checked:
            self._region_checked[key] = check_tiff(p, what)
        return p

    def frame_path(self, rel_path, column: str = "image_name") -> Path:
        """The file a name column's value (``image_name``, ``depth_name``) names, contained in the
        dataset (not opened). Raises DatasetError naming the column."""
        return inside(self.root, rel_path, column)

    def frame_file(self, rel_path, column: str = "image_name") -> Path:
        """:meth:`frame_path`, checked to be a whole PNG (signature and IEND chunk). Raises
        FrameError naming the file when it is missing or truncated."""
        return check_png(self.frame_path(rel_path, column))

    def frame_bytes(self, rel_path, column: str = "image_name") -> bytes:
        """The PNG bytes of a frame as written, checked as :meth:`frame_file` (one read)."""
        return png_bytes(self.frame_path(rel_path, column))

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
        path = self.shard_file(shard)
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
        the shards' order; flights in a shard sorted by flight_id), each shard checked
        (:meth:`shard_file`) before it is read."""
        for shard in shards if shards is not None else self.shard_paths:
            cols = None if columns is None else list(dict.fromkeys(["flight_id", *columns]))
            t = pq.read_table(self.shard_file(shard), columns=cols)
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
        path = self.shard_file(self._shard_of[flight_id])
        return pq.read_table(path, columns=columns, filters=[("flight_id", "=", int(flight_id))])

    def flight_arrays(self, flight_id: int, columns=None) -> dict:
        """{column: NumPy array} of one flight (strings as object arrays, nulls as None)."""
        return _to_numpy(self.flight(flight_id, columns))

    def image(self, rel_path: str, column: str = "image_name") -> np.ndarray:
        """An RGB frame (H, W, 3) uint8, or a depth frame (H, W) uint16 as stored. ``column`` names
        the column ``rel_path`` came from, for errors. Raises FrameError naming the file when it is
        missing, truncated or undecodable; DatasetError when the name leaves the dataset."""
        p = self.frame_path(rel_path, column)
        data = png_bytes(p)  # checked before decoding: OpenCV may decode a truncated PNG in part
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FrameError(f"frame {p} is not a readable PNG")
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
