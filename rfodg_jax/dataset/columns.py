"""The dataset's column schema (DESIGN.md): the paper's 21 columns first, in the paper's order,
then ours. A column a later stage has not produced yet is absent, never reordered."""

from __future__ import annotations

import pyarrow as pa

PAPER_COLUMNS = [
    "timestamp", "image_name", "tx", "ty", "tz", "vel_x", "vel_y", "vel_z",
    "orientation_x", "orientation_y", "orientation_z",
    "angular_vel_x", "angular_vel_y", "angular_vel_z", "linear_acc_x", "linear_acc_y", "linear_acc_z",
    "latitude", "longitude", "lidar_range", "AMSL",
]

EXTRA_COLUMNS = [
    "flight_id", "qw", "qx", "qy", "qz", "gt_latitude", "gt_longitude", "gt_amsl", "terrain_elevation",
    "gt_angular_vel_x", "gt_angular_vel_y", "gt_angular_vel_z",
    "gt_linear_acc_x", "gt_linear_acc_y", "gt_linear_acc_z", "crashed",
    "gps_altitude", "baro_pressure", "imu_stamp", "gps_stamp", "baro_stamp", "lidar_stamp", "depth_name",
    "wind_x", "wind_y", "wind_z",
]

_F64 = {"timestamp", "latitude", "longitude", "gt_latitude", "gt_longitude", "imu_stamp", "gps_stamp", "baro_stamp",
        "lidar_stamp", "baro_pressure"}
_TYPES = {"flight_id": pa.int64(), "crashed": pa.bool_(), "image_name": pa.string(), "depth_name": pa.string()}

DESCRIPTIONS = {
    "timestamp": "simulation time since the flight's start, s",
    "tx": "ground-truth position, world x (east), m", "ty": "world y (north), m", "tz": "world z, m AMSL",
    "vel_x": "ground-truth velocity, world frame, m/s",
    "orientation_x": "roll, rad (Z-Y-X intrinsic, body→world)", "orientation_y": "pitch, rad",
    "orientation_z": "yaw, rad (0 = facing east, counter-clockwise)",
    "qw": "ground-truth attitude quaternion body→world (w, x, y, z)",
    "gt_latitude": "ground-truth WGS84 latitude, deg", "gt_longitude": "ground-truth WGS84 longitude, deg",
    "gt_amsl": "ground-truth height above mean sea level, m",
    "terrain_elevation": "DEM height under the vehicle (bilinear), m AMSL",
    "gt_angular_vel_x": "ground-truth angular velocity, body frame (FLU), rad/s",
    "crashed": "true from the physics step the vehicle touched the terrain on",
    "flight_id": "flight number, unique in the dataset",
    "image_name": "camera frame of this row, relative path; null on rows without a frame",
    "angular_vel_x": "IMU gyro measurement, body frame (imu_link), rad/s",
    "linear_acc_x": "IMU accelerometer measurement (specific force), body frame (imu_link), m/s²",
    "latitude": "GPS measurement, WGS84 latitude, deg (NaN during a dropout)",
    "longitude": "GPS measurement, WGS84 longitude, deg",
    "gps_altitude": "GPS measurement, altitude AMSL, m",
    "lidar_range": "LiDAR range measurement, m (NaN: no return)",
    "AMSL": "barometric (ISA pressure) altitude, m",
    "baro_pressure": "barometer static pressure measurement, Pa",
    "gt_linear_acc_x": "ground-truth specific force at the centre of mass, body frame, m/s²",
    "imu_stamp": "time of the IMU sample this row holds, s", "gps_stamp": "time of the GPS sample this row holds, s",
    "baro_stamp": "time of the barometer sample this row holds, s",
    "lidar_stamp": "time of the LiDAR sample this row holds, s",
    "wind_x": "true wind at the vehicle, world frame (east), m/s (0 in still air)",
    "wind_y": "true wind at the vehicle, world frame (north), m/s", "wind_z": "true wind at the vehicle, up, m/s",
}


def arrow_type(name: str) -> pa.DataType:
    if name in _TYPES:
        return _TYPES[name]
    return pa.float64() if name in _F64 else pa.float32()


def ordered(names) -> list[str]:
    """``names`` in the dataset's column order (unknown names last, alphabetically)."""
    names = set(names)
    order = [c for c in PAPER_COLUMNS + EXTRA_COLUMNS if c in names]
    return order + sorted(names - set(order))


def schema(names) -> pa.Schema:
    return pa.schema([pa.field(n, arrow_type(n)) for n in ordered(names)])
