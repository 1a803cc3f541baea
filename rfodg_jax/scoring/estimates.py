"""Reading a localizer's estimates: CSV, Parquet or TUM trajectory files → one :class:`Estimates`
of arrays in the dataset's world frame (x east, y north, z AMSL, metres).

The accepted columns (docs/scoring.md, "Estimates input"): ``flight_id``; a key, ``timestamp`` (s
since the flight's start) or ``image_name`` (the dataset's frame path); a position, world ``x, y[,
z]`` (or ``tx, ty[, tz]``) or WGS84 ``lat, lon[, alt]``; optionally the attitude ``qw, qx, qy, qz``
(body→world) and a world-frame position covariance ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz``
(m²) or standard deviations ``std_x, std_y, std_z`` (m). Column names are matched case-insensitively.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from rfodg_jax.scoring.config import ScoreError

SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".txt": "tum", ".tum": "tum"}
TUM_COLUMNS = ("timestamp", "x", "y", "z", "qx", "qy", "qz", "qw")
_FLIGHT_IN_NAME = re.compile(r"flight[_-]?0*(\d+)", re.IGNORECASE)
_ALIASES = {"tx": "x", "ty": "y", "tz": "z", "latitude": "lat", "longitude": "lon"}


@dataclasses.dataclass
class Estimates:
    """Estimates of ``n`` rows, all arrays of length n. ``pos_m`` (n, dims) is world-frame x, y[, z]
    in metres; ``quat_wxyz`` (n, 4) body→world (None: no attitude given); ``cov_m2`` (n, dims, dims)
    world-frame position covariance (None: none given); ``flight_id`` int64 with ``flight_known``
    False where no flight was given (allowed only when keyed by image_name); ``timestamp_s`` (NaN
    where absent) and ``image_name`` (object, None where absent) are the keys; ``source`` indexes
    ``files``."""

    files: list
    flight_id: np.ndarray
    flight_known: np.ndarray
    timestamp_s: np.ndarray
    image_name: np.ndarray
    pos_m: np.ndarray
    quat_wxyz: np.ndarray | None
    cov_m2: np.ndarray | None
    source: np.ndarray
    position_input: str
    has_timestamp: bool
    has_image_name: bool

    @property
    def n(self) -> int:
        return len(self.flight_id)

    @property
    def dims(self) -> int:
        return self.pos_m.shape[1]


def expand_paths(paths) -> list[Path]:
    """The estimates files of ``paths`` (files, or folders whose .csv/.parquet/.pq/.txt/.tum files
    are all read, sorted by name). Raises ScoreError for a missing path or an empty folder."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in SUFFIXES)
            if not found:
                raise ScoreError(f"{p}: the folder holds no estimates files (.csv, .parquet, .pq, .txt, .tum)")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise ScoreError(f"{p}: no such estimates file or folder")
    if not out:
        raise ScoreError("no estimates file given")
    return out


def file_format(path: Path) -> str:
    """'csv', 'parquet' or 'tum' for an estimates file, from its suffix (Parquet also by its magic)."""
    with open(path, "rb") as f:
        head = f.read(4)
    if head == b"PAR1":
        return "parquet"
    fmt = SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise ScoreError(
            f"{path}: unknown estimates format {path.suffix!r} (expected .csv, .parquet, .pq, .txt or .tum)"
        )
    if fmt == "parquet":
        raise ScoreError(f"{path}: not a Parquet file (no PAR1 magic)")
    if not head:
        raise ScoreError(f"{path}: the file is empty")
    return fmt


def read_columns(path: Path) -> dict:
    """{lower-case column name: NumPy array} of one estimates file (numbers as float64 with NaN for
    nulls, strings as object arrays with None). Raises ScoreError when it cannot be read."""
    fmt = file_format(path)
    if fmt == "tum":
        return _read_tum(path)
    try:
        t = pq.read_table(path) if fmt == "parquet" else pacsv.read_csv(path)
    except (pa.ArrowException, OSError, ValueError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ScoreError(f"{path}: not a readable {fmt.upper()} file: {msg}") from None
    cols = {}
    for name in t.column_names:
        key = _ALIASES.get(name.strip().lstrip("#").strip().lower(), name.strip().lstrip("#").strip().lower())
        col = t.column(name)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            cols[key] = np.asarray(col.to_pylist(), dtype=object)
        elif pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
            cols[key] = pc.cast(col, pa.float64()).to_numpy(zero_copy_only=False)
        else:
            cols[key] = np.asarray(col.to_pylist(), dtype=object)
    return cols  # no rows is fine: nothing is scored, coverage 0


def _read_tum(path: Path) -> dict:
    """A TUM trajectory file: 'timestamp tx ty tz qx qy qz qw' per line, '#' comments."""
    try:
        with open(path, encoding="utf-8") as f:
            a = np.loadtxt(f, comments="#", dtype=np.float64, ndmin=2)
    except (ValueError, UnicodeDecodeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ScoreError(
            f"{path}: not a TUM trajectory file ('timestamp tx ty tz qx qy qz qw' per line): {msg}"
        ) from None
    if a.size == 0:  # comments only: no poses, nothing scored
        return {k: np.zeros(0) for k in TUM_COLUMNS}
    if a.shape[1] != 8:
        raise ScoreError(
            f"{path}: a TUM trajectory line has 8 values (timestamp tx ty tz qx qy qz qw), this file has {a.shape[1]}"
        )
    return dict(zip(TUM_COLUMNS, a.T))


def _numbers(cols: dict, name: str, path: Path) -> np.ndarray:
    v = cols[name]
    if v.dtype != object:
        return v.astype(np.float64)
    try:
        return np.array([np.nan if x is None or x == "" else float(x) for x in v], np.float64)
    except (TypeError, ValueError):
        raise ScoreError(f"{path}: column {name!r} is not numeric") from None


def _position(cols: dict, path: Path, want: str, world_frame) -> tuple[np.ndarray, str]:
    """(pos_m (n, 2|3) world frame, 'xyz'|'lla') of one file's columns."""
    has_xyz, has_lla = {"x", "y"} <= set(cols), {"lat", "lon"} <= set(cols)
    use = want if want != "auto" else ("xyz" if has_xyz else "lla" if has_lla else None)
    if use is None or (use == "xyz" and not has_xyz) or (use == "lla" and not has_lla):
        need = {"auto": "x, y[, z] or lat, lon[, alt]", "xyz": "x, y[, z]", "lla": "lat, lon[, alt]"}[want]
        raise ScoreError(f"{path}: no usable position columns (need {need}); the file has columns {sorted(cols)[:20]}")
    if use == "xyz":
        x, y = _numbers(cols, "x", path), _numbers(cols, "y", path)
        z = _numbers(cols, "z", path) if "z" in cols else None
    else:
        lat, lon = _numbers(cols, "lat", path), _numbers(cols, "lon", path)
        x, y = world_frame.from_wgs84(lon, lat)
        x, y = np.where(np.isfinite(lat + lon), x, np.nan), np.where(np.isfinite(lat + lon), y, np.nan)
        z = _numbers(cols, "alt", path) if "alt" in cols else None
    return np.stack([x, y] if z is None else [x, y, z], 1), use


def _attitude(cols: dict, path: Path) -> np.ndarray | None:
    names = ("qw", "qx", "qy", "qz")
    given = [k for k in names if k in cols]
    if not given:
        return None
    if len(given) < 4:
        raise ScoreError(f"{path}: attitude needs all of qw, qx, qy, qz; the file has only {given}")
    q = np.stack([_numbers(cols, k, path) for k in names], 1)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(norm > 1e-9, q / np.where(norm > 0, norm, 1.0), np.nan)


def _covariance(cols: dict, path: Path, dims: int) -> np.ndarray | None:
    """(n, dims, dims) from cov_* (preferred) or std_* columns, or None."""
    ax = "xyz"[:dims]
    cov_names = [f"cov_{ax[i]}{ax[j]}" for i in range(dims) for j in range(i, dims)]
    if any(k.startswith("cov_") for k in cols):
        missing = [k for k in cov_names if k not in cols]
        if missing:
            raise ScoreError(f"{path}: covariance columns {missing} are missing (need {', '.join(cov_names)})")
        n = len(cols[cov_names[0]])
        cov = np.empty((n, dims, dims))
        for i in range(dims):
            for j in range(i, dims):
                cov[:, i, j] = cov[:, j, i] = _numbers(cols, f"cov_{ax[i]}{ax[j]}", path)
        return cov
    if any(k.startswith("std_") for k in cols):
        missing = [f"std_{a}" for a in ax if f"std_{a}" not in cols]
        if missing:
            raise ScoreError(f"{path}: standard-deviation columns {missing} are missing (need std_{', std_'.join(ax)})")
        std = np.stack([_numbers(cols, f"std_{a}", path) for a in ax], 1)
        return np.einsum("ni,ij->nij", std**2, np.eye(dims))
    return None


def _flights(cols: dict, path: Path, option: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(flight_id int64, known bool) of one file: its flight_id column, else the option, else its name."""
    n = len(next(iter(cols.values())))
    if "flight_id" in cols:
        f = _numbers(cols, "flight_id", path)
        ok = np.isfinite(f)
        if np.any(ok & (f != np.round(np.where(ok, f, 0)))):
            raise ScoreError(f"{path}: column 'flight_id' holds non-integer values")
        return np.where(ok, f, -1).astype(np.int64), ok
    m = _FLIGHT_IN_NAME.search(path.stem)
    fid = option if option is not None else (int(m.group(1)) if m else None)
    if fid is None:
        return np.full(n, -1, np.int64), np.zeros(n, bool)
    return np.full(n, fid, np.int64), np.ones(n, bool)


def read_file(path: Path, world_frame, position: str = "auto", flight_option: int | None = None) -> dict:
    """One estimates file's rows as a dict of Estimates' fields (without ``files``/``source``)."""
    cols = read_columns(path)
    pos, used = _position(cols, path, position, world_frame)
    n = len(pos)
    fid, known = _flights(cols, path, flight_option)
    has_t, has_img = "timestamp" in cols, "image_name" in cols
    if not has_t and not has_img:
        raise ScoreError(f"{path}: no key column (need 'timestamp' or 'image_name'); the file has {sorted(cols)[:20]}")
    if not has_img and "flight_id" not in cols and not known.any():
        raise ScoreError(
            f"{path}: no flight given: add a 'flight_id' column, name the file flight_NNNNNN.*, or pass flight_id=N"
        )
    img = np.full(n, None, object)
    if has_img:
        img = np.array([_norm_name(v) for v in cols["image_name"]], dtype=object)
    t = _numbers(cols, "timestamp", path) if has_t else np.full(n, np.nan)
    return {
        "flight_id": fid,
        "flight_known": known,
        "timestamp_s": t,
        "image_name": img,
        "pos_m": pos,
        "quat_wxyz": _attitude(cols, path),
        "cov_m2": _covariance(cols, path, pos.shape[1]),
        "position_input": used,
        "has_timestamp": has_t,
        "has_image_name": has_img,
    }


def _norm_name(v):
    """An image_name as the dataset writes it: relative, '/'-separated, no leading './'."""
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return None
    s = str(v).strip().replace("\\", "/")
    while s.startswith("./"):
        s = s[2:]
    i = s.find("data_recordings/")
    return (s[i:] if i > 0 else s) or None


def read_estimates(paths, world_frame, position: str = "auto", flight_option: int | None = None) -> Estimates:
    """All estimates of ``paths`` (files or folders) in one :class:`Estimates`. Files without z
    (or alt) make the whole set 2-D; attitude and covariance are NaN for files that lack them."""
    files = expand_paths(paths)
    parts = [read_file(p, world_frame, position, flight_option) for p in files]
    dims = min(p["pos_m"].shape[1] for p in parts)
    inputs = sorted({p["position_input"] for p in parts})

    def cat(k, fill_shape):
        if all(p[k] is None for p in parts):
            return None
        return np.concatenate(
            [p[k] if p[k] is not None else np.full((len(p["pos_m"]), *fill_shape), np.nan) for p in parts]
        )

    covs = [p["cov_m2"][:, :dims, :dims] if p["cov_m2"] is not None else None for p in parts]
    for p, c in zip(parts, covs):
        p["cov_m2"] = c
    return Estimates(
        files=[str(p) for p in files],
        flight_id=np.concatenate([p["flight_id"] for p in parts]),
        flight_known=np.concatenate([p["flight_known"] for p in parts]),
        timestamp_s=np.concatenate([p["timestamp_s"] for p in parts]),
        image_name=np.concatenate([p["image_name"] for p in parts]),
        pos_m=np.concatenate([p["pos_m"][:, :dims] for p in parts]),
        quat_wxyz=cat("quat_wxyz", (4,)),
        cov_m2=cat("cov_m2", (dims, dims)),
        source=np.concatenate([np.full(len(p["pos_m"]), i) for i, p in enumerate(parts)]),
        position_input="+".join(inputs),
        has_timestamp=any(p["has_timestamp"] for p in parts),
        has_image_name=any(p["has_image_name"] for p in parts),
    )
