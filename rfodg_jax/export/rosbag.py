"""ROS 2 bags (rosbag2: MCAP by default, sqlite3 optional) written with the pure-Python ``rosbags``
library — no ROS installation needed. One bag per flight, stamped in simulation time (the flight's
``timestamp``, from 0), with a message per sensor *sample* (not per row: a 5 Hz GPS gives 5 fixes a
second, stamped with its own ``gps_stamp``):

  /imu/data               sensor_msgs/Imu           imu_link; no orientation (covariance[0] = −1, REP 145)
  /gps/fix                sensor_msgs/NavSatFix     gps_link; altitude is AMSL as in the dataset; dropouts NO_FIX
  /baro/pressure          sensor_msgs/FluidPressure base_link
  /lidar/range            sensor_msgs/Range         lidar_link; no return = +inf (REP 117)
  /camera/image_raw       sensor_msgs/Image         camera_optical_frame, rgb8
  /camera/depth/image_raw sensor_msgs/Image         16UC1 in the dataset's depth scale (mm by default), if rendered
  /camera/camera_info     sensor_msgs/CameraInfo    with every frame
  /tf_static              tf2_msgs/TFMessage        the mounts from manifest.json tf (latched QoS)
  /tf                     tf2_msgs/TFMessage        world → base_link, the true pose, every row
  /ground_truth/odom      nav_msgs/Odometry         world → base_link, twist in base_link, every row
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from rfodg_jax.core.constants import ISA_G0_MPS2, ISA_LAPSE_K_PER_M, ISA_R_AIR_J_PER_KG_K, ISA_T0_K
from rfodg_jax.core.math3d import rpy_to_quat_wxyz
from rfodg_jax.dataset.poses import rotations
from rfodg_jax.dataset.reader import Dataset, DatasetError, sample_rows

TYPESTORE = Stores.ROS2_HUMBLE
WORLD = "world"

# /tf_static is latched (transient local), as tf2's static broadcaster offers it.
_INF = QosTime(sec=2147483647, nsec=4294967295)
_LATCHED = [
    Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=_INF,
        lifespan=_INF,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INF,
        avoid_ros_namespace_conventions=False,
    )
]


def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


class _Bag:
    def __init__(self, writer, ts):
        self.w, self.ts, self.conns, self.counts = writer, ts, {}, {}
        T = ts.types
        self.Time, self.Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def header(self, t_s, frame):
        ns = _ns(t_s)
        return self.Header(stamp=self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame)

    def write(self, topic, msgtype, msg, t_s, latched=False):
        if topic not in self.conns:
            kw = {"offered_qos_profiles": _LATCHED} if latched else {}
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts, **kw)
        self.w.write(self.conns[topic], _ns(t_s), self.ts.serialize_cdr(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1


def write_flight_bag(ds: Dataset, flight_id: int, path, storage: str = "mcap") -> dict:
    """One flight → a rosbag2 folder at ``path``; returns {topic: message count}."""
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
    if plugin is None:
        raise DatasetError(f"unknown rosbag storage {storage!r}: use mcap or sqlite3")
    ts = get_typestore(TYPESTORE)
    a = ds.flight_arrays(flight_id)
    m = ds.manifest
    imu, gps, baro, lidar, cam = (m["sensors"][k] for k in ("imu", "gps", "baro", "lidar", "camera"))
    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    # Written in a hidden folder under the same name (rosbags names the storage file after it)
    # and moved into place when complete.
    tmp = path.parent / f".tmp-{path.name}" / path.name
    if tmp.parent.exists():
        shutil.rmtree(tmp.parent)
    tmp.parent.mkdir(parents=True)
    with Writer(tmp, version=8, storage_plugin=plugin) as w:
        bag = _Bag(w, ts)
        _write_tf_static(bag, m["tf"])
        _write_imu(bag, a, imu)
        _write_gps(bag, a, gps)
        _write_baro(bag, a, baro)
        _write_lidar(bag, a, lidar)
        _write_camera(bag, ds, a, cam)
        _write_truth(bag, a)
        counts = dict(bag.counts)
    tmp.rename(path)  # the bag is complete or absent
    tmp.parent.rmdir()
    return counts


def _write_tf_static(bag: _Bag, mounts: list) -> None:
    """/tf_static: every mount of manifest.json's tf, once, at t = 0 (latched)."""
    T = bag.ts.types
    Vec3, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Transform, TfStamped = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/TransformStamped"]
    TFMessage = T["tf2_msgs/msg/TFMessage"]
    # /tf_static: every mount, once, at t = 0.
    statics = []
    for f in mounts:
        qw, qx, qy, qz = (float(v) for v in rpy_to_quat_wxyz(*f["rotation_rpy"]))
        statics.append(
            TfStamped(
                header=bag.header(0.0, f["parent"]),
                child_frame_id=f["child"],
                transform=Transform(
                    translation=Vec3(x=f["translation"][0], y=f["translation"][1], z=f["translation"][2]),
                    rotation=Quat(x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )
    bag.write("/tf_static", "tf2_msgs/msg/TFMessage", TFMessage(transforms=statics), 0.0, latched=True)


def _write_imu(bag: _Bag, a: dict, imu: dict) -> None:
    """/imu/data: a sensor_msgs/Imu per IMU sample, without orientation."""
    T = bag.ts.types
    Vec3, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Imu = T["sensor_msgs/msg/Imu"]
    acc_var, gyr_var = imu["accel_noise_sigma_mps2"] ** 2, imu["gyro_noise_sigma_radps"] ** 2
    for i in sample_rows(a["imu_stamp"]):
        bag.write(
            "/imu/data",
            "sensor_msgs/msg/Imu",
            Imu(
                header=bag.header(a["imu_stamp"][i], imu.get("frame_id", "imu_link")),
                orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.r_[-1.0, np.zeros(8)],
                angular_velocity=Vec3(
                    x=float(a["angular_vel_x"][i]), y=float(a["angular_vel_y"][i]), z=float(a["angular_vel_z"][i])
                ),
                angular_velocity_covariance=np.diag([gyr_var] * 3).ravel(),
                linear_acceleration=Vec3(
                    x=float(a["linear_acc_x"][i]), y=float(a["linear_acc_y"][i]), z=float(a["linear_acc_z"][i])
                ),
                linear_acceleration_covariance=np.diag([acc_var] * 3).ravel(),
            ),
            a["imu_stamp"][i],
        )


def _write_gps(bag: _Bag, a: dict, gps: dict) -> None:
    """/gps/fix: a sensor_msgs/NavSatFix per GPS sample (NO_FIX in a dropout)."""
    T = bag.ts.types
    Fix, Status = T["sensor_msgs/msg/NavSatFix"], T["sensor_msgs/msg/NavSatStatus"]
    hv, vv = gps["horizontal_sigma_m"] ** 2, gps["vertical_sigma_m"] ** 2
    for i in sample_rows(a["gps_stamp"]):
        ok = bool(np.isfinite(a["latitude"][i]))
        bag.write(
            "/gps/fix",
            "sensor_msgs/msg/NavSatFix",
            Fix(
                header=bag.header(a["gps_stamp"][i], gps.get("frame_id", "gps_link")),
                status=Status(status=0 if ok else -1, service=1),
                latitude=float(a["latitude"][i]),
                longitude=float(a["longitude"][i]),
                altitude=float(a["gps_altitude"][i]),
                position_covariance=np.diag([hv, hv, vv]).ravel(),
                position_covariance_type=2,
            ),
            a["gps_stamp"][i],
        )


def _write_baro(bag: _Bag, a: dict, baro: dict) -> None:
    """/baro/pressure: a sensor_msgs/FluidPressure per barometer sample, its variance in Pa²."""
    Pressure = bag.ts.types["sensor_msgs/msg/FluidPressure"]
    for i in sample_rows(a["baro_stamp"]):
        p = float(a["baro_pressure"][i])
        temp = ISA_T0_K - ISA_LAPSE_K_PER_M * float(a["gt_amsl"][i])  # ISA: dp/dh = −ρ g, for the variance only
        sigma_pa = p / (ISA_R_AIR_J_PER_KG_K * temp) * ISA_G0_MPS2 * baro["altitude_noise_sigma_m"]
        bag.write(
            "/baro/pressure",
            "sensor_msgs/msg/FluidPressure",
            Pressure(header=bag.header(a["baro_stamp"][i], "base_link"), fluid_pressure=p, variance=sigma_pa**2),
            a["baro_stamp"][i],
        )


def _write_lidar(bag: _Bag, a: dict, lidar: dict) -> None:
    """/lidar/range: a sensor_msgs/Range per LiDAR sample, +inf without a return."""
    Range = bag.ts.types["sensor_msgs/msg/Range"]
    for i in sample_rows(a["lidar_stamp"]):
        r = float(a["lidar_range"][i])
        bag.write(
            "/lidar/range",
            "sensor_msgs/msg/Range",
            Range(
                header=bag.header(a["lidar_stamp"][i], lidar.get("frame_id", "lidar_link")),
                radiation_type=1,
                field_of_view=0.01,
                min_range=float(lidar["min_range_m"]),
                max_range=float(lidar["max_range_m"]),
                range=r if math.isfinite(r) else math.inf,
            ),
            a["lidar_stamp"][i],
        )


def _write_camera(bag: _Bag, ds: Dataset, a: dict, cam: dict) -> None:
    """/camera/image_raw and /camera/camera_info per frame, and /camera/depth/image_raw where depth was rendered."""
    T = bag.ts.types
    Image, Info = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"]
    RoI = T["sensor_msgs/msg/RegionOfInterest"]
    t = a["timestamp"]
    ci = cam["camera_info"]
    frame = "camera_optical_frame"
    for i in np.flatnonzero([n is not None for n in a["image_name"]]):
        rgb = ds.image(a["image_name"][i])
        h, wd = rgb.shape[:2]
        bag.write(
            "/camera/image_raw",
            "sensor_msgs/msg/Image",
            Image(
                header=bag.header(t[i], frame),
                height=h,
                width=wd,
                encoding="rgb8",
                is_bigendian=0,
                step=3 * wd,
                data=np.ascontiguousarray(rgb).ravel(),
            ),
            t[i],
        )
        bag.write(
            "/camera/camera_info",
            "sensor_msgs/msg/CameraInfo",
            Info(
                header=bag.header(t[i], frame),
                height=ci["height"],
                width=ci["width"],
                distortion_model=ci["distortion_model"],
                d=np.asarray(ci["D"], float),
                k=np.asarray(ci["K"], float),
                r=np.asarray(ci["R"], float),
                p=np.asarray(ci["P"], float),
                binning_x=0,
                binning_y=0,
                roi=RoI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            ),
            t[i],
        )
        if "depth_name" in a and a["depth_name"][i] is not None:
            _write_depth(bag, ds.image(a["depth_name"][i]).astype("<u2"), t[i], frame)


def _write_depth(bag: _Bag, d, t_s: float, frame: str) -> None:
    """/camera/depth/image_raw: one 16UC1 depth frame (the dataset's depth scale)."""
    Image = bag.ts.types["sensor_msgs/msg/Image"]
    bag.write(
        "/camera/depth/image_raw",
        "sensor_msgs/msg/Image",
        Image(
            header=bag.header(t_s, frame),
            height=d.shape[0],
            width=d.shape[1],
            encoding="16UC1",
            is_bigendian=0,
            step=2 * d.shape[1],
            data=np.frombuffer(d.tobytes(), np.uint8),
        ),
        t_s,
    )


def _write_truth(bag: _Bag, a: dict) -> None:
    """/tf (world → base_link) and /ground_truth/odom (twist in base_link): the true pose, every row."""
    T = bag.ts.types
    Vec3, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Point, Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Pose"]
    Transform, TfStamped = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/TransformStamped"]
    TFMessage = T["tf2_msgs/msg/TFMessage"]
    t = a["timestamp"]
    Odom = T["nav_msgs/msg/Odometry"]
    PoseCov, TwistCov, Twist = (
        T["geometry_msgs/msg/PoseWithCovariance"],
        T["geometry_msgs/msg/TwistWithCovariance"],
        T["geometry_msgs/msg/Twist"],
    )
    qw, qx, qy, qz = a["qw"], a["qx"], a["qy"], a["qz"]
    # Odometry's twist is in the child frame (base_link): Rᵀ v for every row at once.
    R = rotations(a)
    v_body = np.einsum("nij,ni->nj", R, np.stack([a["vel_x"], a["vel_y"], a["vel_z"]], -1).astype(np.float64))
    for i in range(len(t)):
        q = Quat(x=float(qx[i]), y=float(qy[i]), z=float(qz[i]), w=float(qw[i]))
        pos = (float(a["tx"][i]), float(a["ty"][i]), float(a["tz"][i]))
        bag.write(
            "/tf",
            "tf2_msgs/msg/TFMessage",
            TFMessage(
                transforms=[
                    TfStamped(
                        header=bag.header(t[i], WORLD),
                        child_frame_id="base_link",
                        transform=Transform(translation=Vec3(x=pos[0], y=pos[1], z=pos[2]), rotation=q),
                    )
                ]
            ),
            t[i],
        )
        v_b = v_body[i]
        bag.write(
            "/ground_truth/odom",
            "nav_msgs/msg/Odometry",
            Odom(
                header=bag.header(t[i], WORLD),
                child_frame_id="base_link",
                pose=PoseCov(
                    pose=Pose(position=Point(x=pos[0], y=pos[1], z=pos[2]), orientation=q), covariance=np.zeros(36)
                ),
                twist=TwistCov(
                    twist=Twist(
                        linear=Vec3(x=float(v_b[0]), y=float(v_b[1]), z=float(v_b[2])),
                        angular=Vec3(
                            x=float(a["gt_angular_vel_x"][i]),
                            y=float(a["gt_angular_vel_y"][i]),
                            z=float(a["gt_angular_vel_z"][i]),
                        ),
                    ),
                    covariance=np.zeros(36),
                ),
            ),
            t[i],
        )


def export_rosbag(ds: Dataset, out_dir, flight_ids=None, storage: str = "mcap") -> dict:
    """``out_dir/flight_NNNNNN/`` (a rosbag2 folder) per flight; returns {flight_id: counts}."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return {
        fid: write_flight_bag(ds, fid, out_dir / f"flight_{fid:06d}", storage)
        for fid in (flight_ids if flight_ids is not None else ds.flight_ids)
    }
