"""The dataset's column table: every column's name, type, where it comes from, what it means and
whether readers may rely on it — the one definition that the writer, the spool, the reader, the
loaders, the evaluation and the exports read.

Order is the dataset's contract: the paper's 21 columns first, in the paper's order, then ours. A
column a job does not produce (``depth_name`` without depth frames) is absent, never reordered.

``source`` names the rollout row field a column is copied from (:func:`rfodg_jax.physics.rollout.flight_step`'s
row), ``component`` its index along the field's last axis; a column with no source is made on the
host when a shard is assembled (time, ids, WGS84 via pyproj, stamps, frame names). A vector's
description sits on its first component, as the Parquet field metadata has always carried it.
Fields the device produces but no shard stores (the reference, GPS in world metres, sample
indices) are :data:`SPOOL_ONLY`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa

F32, F64, I64, BOOL, STR = pa.float32(), pa.float64(), pa.int64(), pa.bool_(), pa.string()


@dataclasses.dataclass(frozen=True)
class Column:
    name: str
    dtype: pa.DataType
    description: str = ""  # Parquet field metadata; "" stores none
    source: str | None = None  # rollout row field, or None: made on the host
    component: int | None = None  # index along the source's last axis (None: a scalar field)
    required: bool = False  # readers may rely on it (the paper's 21 and DESIGN's "then at least")
    paper: bool = False  # one of the paper's 21 columns


def _vec(names, dtype, source, descriptions=(), required=False, paper=False) -> list[Column]:
    descriptions = list(descriptions) + [""] * (len(names) - len(descriptions))
    return [Column(n, dtype, d, source, j, required, paper) for j, (n, d) in enumerate(zip(names, descriptions))]


def _xyz(prefix: str) -> tuple:
    return tuple(f"{prefix}{a}" for a in "xyz")


_PAPER = [
    Column("timestamp", F64, "simulation time since the flight's start, s", required=True, paper=True),
    Column(
        "image_name",
        STR,
        "camera frame of this row, relative path; null on rows without a frame",
        required=True,
        paper=True,
    ),
    *_vec(
        ("tx", "ty", "tz"),
        F32,
        "pos_m",
        ("ground-truth position, world x (east), m", "world y (north), m", "world z, m AMSL"),
        True,
        True,
    ),
    *_vec(_xyz("vel_"), F32, "vel_mps", ("ground-truth velocity, world frame, m/s",), True, True),
    *_vec(
        _xyz("orientation_"),
        F32,
        "rpy_rad",
        ("roll, rad (Z-Y-X intrinsic, body→world)", "pitch, rad", "yaw, rad (0 = facing east, counter-clockwise)"),
        True,
        True,
    ),
    *(
        Column(n, F32, d, "imu_meas", 3 + j, True, True)
        for j, (n, d) in enumerate(
            zip(_xyz("angular_vel_"), ("IMU gyro measurement, body frame (imu_link), rad/s", "", ""))
        )
    ),
    *(
        Column(n, F32, d, "imu_meas", j, True, True)
        for j, (n, d) in enumerate(
            zip(
                _xyz("linear_acc_"),
                ("IMU accelerometer measurement (specific force), body frame (imu_link), m/s²", "", ""),
            )
        )
    ),
    Column("latitude", F64, "GPS measurement, WGS84 latitude, deg (NaN during a dropout)", required=True, paper=True),
    Column("longitude", F64, "GPS measurement, WGS84 longitude, deg", required=True, paper=True),
    Column("lidar_range", F32, "LiDAR range measurement, m (NaN: no return)", "lidar_meas", 0, True, True),
    Column("AMSL", F32, "barometric (ISA pressure) altitude, m", "baro_meas", 1, True, True),
]

_OURS = [
    Column("flight_id", I64, "flight number, unique in the dataset", required=True),
    *_vec(
        ("qw", "qx", "qy", "qz"), F32, "quat_wxyz", ("ground-truth attitude quaternion body→world (w, x, y, z)",), True
    ),
    Column("gt_latitude", F64, "ground-truth WGS84 latitude, deg", required=True),
    Column("gt_longitude", F64, "ground-truth WGS84 longitude, deg", required=True),
    Column("gt_amsl", F32, "ground-truth height above mean sea level, m", required=True),
    Column(
        "terrain_elevation",
        F32,
        "DEM height under the vehicle, m AMSL (bilinear; MuJoCo's triangles with terrain contact); "
        "with a DSM, the bare-earth DEM (bilinear) under it",
        "terrain_m",
        required=True,
    ),
    Column(
        "surface_elevation",
        F32,
        "DSM height under the vehicle, m AMSL: the surface the LiDAR, camera and contact see (only with terrain.dsm)",
    ),
    *_vec(_xyz("gt_angular_vel_"), F32, "omega_radps", ("ground-truth angular velocity, body frame (FLU), rad/s",)),
    *_vec(
        _xyz("gt_linear_acc_"),
        F32,
        "gt_specific_force_mps2",
        ("ground-truth specific force at the centre of mass, body frame, m/s²",),
    ),
    Column("crashed", BOOL, "true from the physics step the vehicle touched the terrain on", "crashed"),
    Column("gps_altitude", F32, "GPS measurement, altitude AMSL, m", "gps_meas", 2, required=True),
    Column("baro_pressure", F64, "barometer static pressure measurement, Pa", "baro_meas", 0, required=True),
    Column("imu_stamp", F64, "time of the IMU sample this row holds, s"),
    Column("gps_stamp", F64, "time of the GPS sample this row holds, s", required=True),
    Column("baro_stamp", F64, "time of the barometer sample this row holds, s", required=True),
    Column("lidar_stamp", F64, "time of the LiDAR sample this row holds, s", required=True),
    Column("depth_name", STR),
    *_vec(
        _xyz("wind_"),
        F32,
        "wind_mps",
        (
            "true wind at the vehicle, world frame (east), m/s (0 in still air)",
            "true wind at the vehicle, world frame (north), m/s",
            "true wind at the vehicle, up, m/s",
        ),
    ),
    *_vec(
        ("est_tx", "est_ty", "est_tz"),
        F32,
        "est_pos_m",
        ("onboard EKF position estimate, world x (east), m", "world y (north), m", "world z, m AMSL"),
    ),
    *_vec(_xyz("est_vel_"), F32, "est_vel_mps", ("onboard EKF velocity estimate, world frame, m/s",)),
    *_vec(
        ("est_qw", "est_qx", "est_qy", "est_qz"),
        F32,
        "est_quat_wxyz",
        ("onboard EKF attitude estimate, quaternion body→world (w, x, y, z)",),
    ),
    *_vec(
        ("est_pos_std_x", "est_pos_std_y", "est_pos_std_z"),
        F32,
        "est_pos_std_m",
        (
            "onboard EKF position standard deviation, world x, m (√ of its covariance diagonal)",
            "world y, m",
            "world z, m",
        ),
    ),
]

COLUMNS: list[Column] = _PAPER + _OURS
BY_NAME: dict[str, Column] = {c.name: c for c in COLUMNS}
PAPER_COLUMNS: list[str] = [c.name for c in COLUMNS if c.paper]
REQUIRED_COLUMNS: list[str] = [c.name for c in COLUMNS if c.required]
REQUIRED_EXTRA: list[str] = [c for c in REQUIRED_COLUMNS if c not in PAPER_COLUMNS]

# The sensors whose sample time each row carries as ``<sensor>_stamp`` (and the device as ``<sensor>_k``).
STAMPED_SENSORS = ("imu", "gps", "baro", "lidar")

# Row fields the spool keeps that become other columns on the host, not columns themselves:
# the reference (→ tracking error in the manifest), GPS in world metres (→ latitude / longitude
# through pyproj), and each sensor's sample index (→ *_stamp = k / rate_hz).
SPOOL_ONLY: list[Column] = [
    *_vec(("ref_x", "ref_y", "ref_z"), F32, "ref_pos_m"),
    Column("gps_x", F32, source="gps_meas", component=0),
    Column("gps_y", F32, source="gps_meas", component=1),
    *(Column(f"{n}_k", pa.int32(), source=f"{n}_k") for n in STAMPED_SENSORS),
]


def _device_dtype(c: Column) -> np.dtype:
    """The dtype the device makes a column in: float32 (widened to float64 only when written),
    bool, or int32 sample indices."""
    return np.dtype(np.bool_ if c.dtype == BOOL else np.int32 if c.dtype == pa.int32() else np.float32)


# Every column the device fills, stored or spool-only: {name: NumPy dtype} of the row spool.
SPOOL_DTYPES: dict[str, np.dtype] = {c.name: _device_dtype(c) for c in COLUMNS + SPOOL_ONLY if c.source is not None}


def _device_columns() -> dict[str, list[Column]]:
    """{row field: its columns}, in the order the fields appear in the table."""
    out: dict[str, list[Column]] = {}
    for c in COLUMNS + SPOOL_ONLY:
        if c.source is not None:
            out.setdefault(c.source, []).append(c)
    return out


_BY_SOURCE = _device_columns()


def rows_to_columns(rows: dict, to_host: bool = True) -> dict:
    """Rollout rows {field: (T, B[, k])} → columns {name: (T, B)}: NumPy on the host (the spool's),
    or, with ``to_host=False``, views of the device arrays (the in-memory stream's)."""
    out = {}
    for field, cols in _BY_SOURCE.items():
        arr = np.asarray(rows[field]) if to_host else rows[field]
        for c in cols:
            out[c.name] = arr if c.component is None else arr[..., c.component]
    return out


def arrow_type(name: str) -> pa.DataType:
    """The column's Arrow type (float32 for a name outside the table)."""
    c = BY_NAME.get(name)
    return c.dtype if c is not None else F32


def ordered(names) -> list[str]:
    """``names`` in the dataset's column order (unknown names last, alphabetically)."""
    names = set(names)
    order = [c.name for c in COLUMNS if c.name in names]
    return order + sorted(names - set(order))


def schema(names, metadata: dict | None = None) -> pa.Schema:
    """The Arrow schema of a shard holding ``names``: the table's order and types, each field's
    description as its ``description`` metadata."""
    fields = []
    for n in ordered(names):
        c = BY_NAME.get(n)
        f = pa.field(n, arrow_type(n))
        fields.append(f.with_metadata({"description": c.description}) if c is not None and c.description else f)
    return pa.schema(fields, metadata=metadata)
