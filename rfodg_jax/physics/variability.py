"""Hardware variability: every flight flies its own copy of the vehicle and its sensors.

Real airframes of one type differ: their mass and inertia (battery, payload, wiring), their
motors and propellers (thrust and torque coefficients, motor time constant), how their IMU sits on
the board (misalignment, scale factors), how their camera and GPS antenna are mounted. Each flight
draws these, uniformly in ±(the configured spread) around the nominal vehicle, from
(seed, flight_id) through the ``VARIABILITY`` random domain (:mod:`rfodg_jax.core.prng`):

==========================  ============================================================  ================
field                       acts on                                                       default spread
==========================  ============================================================  ================
``mass_pct``                the airframe's mass (physics)                                 ±3 %
``inertia_pct``             each principal moment of inertia (physics)                   ±5 %
``thrust_coeff_pct``        each rotor's thrust per command (k_η; physics)                ±3 %
``torque_coeff_pct``        each rotor's reaction torque per newton (physics)            ±5 %
``motor_time_constant_pct`` the motors' first-order lag (physics)                          ±20 %
``imu_misalignment_deg``    IMU axes vs imu_link, each of roll, pitch, yaw (sensor)       ±0.3°
``accel_scale_pct``         accelerometer scale factor per axis (sensor)                  ±0.3 %
``gyro_scale_pct``          gyro scale factor per axis (sensor)                           ±0.3 %
``camera_mount_deg``        camera mount angles, each of roll, pitch, yaw (frames)        ±0.5°
``gps_lever_arm_m``         GPS antenna position per axis (sensor)                        ±0.02 m
==========================  ============================================================  ================

The drawn values change the *data*, never the controller's or the estimator's model of the
vehicle (they fly on the nominal one, as a real autopilot does) and, unless
``calibration: drawn``, not the dataset's recorded calibration either: the manifest's ``sensors``
block keeps the nominal extrinsics a user would have from the vehicle's drawings, and each
flight's ``hardware`` block holds the truth, so a localizer can be tested against calibration
error. With ``calibration: drawn`` each flight's block also carries its true extrinsics as its
calibration. ``enabled: false`` flies the nominal vehicle on every flight.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core.config import boolean, choice, read_number
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.math3d import so3_exp
from rfodg_jax.core.pytree import pytree_dataclass

SPREADS = (
    "mass_pct",
    "inertia_pct",
    "thrust_coeff_pct",
    "torque_coeff_pct",
    "motor_time_constant_pct",
    "imu_misalignment_deg",
    "accel_scale_pct",
    "gyro_scale_pct",
    "camera_mount_deg",
    "gps_lever_arm_m",
)
CALIBRATIONS = ("nominal", "drawn")


@dataclasses.dataclass(frozen=True)
class VariabilityConfig:
    enabled: bool = False
    mass_pct: float = 0.0
    inertia_pct: float = 0.0
    thrust_coeff_pct: float = 0.0
    torque_coeff_pct: float = 0.0
    motor_time_constant_pct: float = 0.0
    imu_misalignment_deg: float = 0.0
    accel_scale_pct: float = 0.0
    gyro_scale_pct: float = 0.0
    camera_mount_deg: float = 0.0
    gps_lever_arm_m: float = 0.0
    calibration: str = "nominal"

    @classmethod
    def from_cfg(cls, c) -> VariabilityConfig:
        if c is None:
            return cls()
        # every value is checked, even when off (the nominal vehicle flies: the defaults)
        enabled = boolean(c.get("enabled", False), "vehicle.variability.enabled")
        vals = {}
        for name in SPREADS:
            vals[name] = read_number(c, name, 0.0, "vehicle.variability", positive=False)
        for name in ("mass_pct", "inertia_pct", "thrust_coeff_pct", "torque_coeff_pct", "motor_time_constant_pct"):
            if vals[name] >= 50.0:
                raise ConfigError(
                    f"vehicle.variability.{name} must be < 50 (±{vals[name]}% is no longer one vehicle type)"
                )
        cal = choice(c.get("calibration", "nominal"), "vehicle.variability.calibration", CALIBRATIONS)
        return cls(True, **vals, calibration=cal) if enabled else cls()

    def manifest(self) -> dict:
        d = dataclasses.asdict(self)
        d["distribution"] = "uniform in ±spread around the nominal value, per flight from (seed, flight_id)"
        return d


@pytree_dataclass
class Hardware:
    """One flight's drawn deviations from the nominal vehicle (float32; identity values when off)."""

    mass_scale: jnp.ndarray  # ()
    inertia_scale: jnp.ndarray  # (3,)
    thrust_scale: jnp.ndarray  # (4,) actual thrust per commanded newton, per rotor
    torque_scale: jnp.ndarray  # (4,) reaction-torque coefficient factor, per rotor
    motor_tau_scale: jnp.ndarray  # ()
    imu_misalignment_rad: jnp.ndarray  # (3,) rotation vector in the nominal imu_link: R_base_imu = R_nominal · Exp(φ)
    accel_scale: jnp.ndarray  # (3,) 1 + scale-factor error
    gyro_scale: jnp.ndarray  # (3,)
    camera_misalignment_rad: jnp.ndarray  # (3,) rotation vector in base_link: R_base_camera = Exp(φ) · R_nominal
    gps_lever_offset_m: jnp.ndarray  # (3,) added to the antenna's nominal position in base_link

    def imu_rotation(self):
        """True IMU axes relative to the nominal imu_link (3×3)."""
        return so3_exp(self.imu_misalignment_rad)


def nominal() -> Hardware:
    one, z3 = jnp.float32(1.0), jnp.zeros(3, jnp.float32)
    return Hardware(
        one,
        jnp.ones(3, jnp.float32),
        jnp.ones(4, jnp.float32),
        jnp.ones(4, jnp.float32),
        one,
        z3,
        jnp.ones(3, jnp.float32),
        jnp.ones(3, jnp.float32),
        z3,
        z3,
    )


def draw(cfg: VariabilityConfig, key) -> Hardware:
    """One flight's hardware from its VARIABILITY key (the nominal vehicle when disabled)."""
    if not cfg.enabled:
        return nominal()
    ks = jax.random.split(key, 10)

    def u(k, spread, shape=()):
        return jax.random.uniform(k, shape, jnp.float32, -spread, spread)

    pct = lambda k, s, shape=(): 1.0 + u(k, s / 100.0, shape)
    deg = math.pi / 180.0
    return Hardware(
        pct(ks[0], cfg.mass_pct),
        pct(ks[1], cfg.inertia_pct, (3,)),
        pct(ks[2], cfg.thrust_coeff_pct, (4,)),
        pct(ks[3], cfg.torque_coeff_pct, (4,)),
        pct(ks[4], cfg.motor_time_constant_pct),
        u(ks[5], cfg.imu_misalignment_deg * deg, (3,)),
        pct(ks[6], cfg.accel_scale_pct, (3,)),
        pct(ks[7], cfg.gyro_scale_pct, (3,)),
        u(ks[8], cfg.camera_mount_deg * deg, (3,)),
        u(ks[9], cfg.gps_lever_arm_m, (3,)),
    )


def record(hw: Hardware) -> dict:
    """One flight's drawn values (host floats) for the manifest."""
    f = lambda x: [float(v) for v in np.ravel(np.asarray(x))]
    return {
        "mass_scale": float(hw.mass_scale),
        "inertia_scale": f(hw.inertia_scale),
        "thrust_scale": f(hw.thrust_scale),
        "torque_scale": f(hw.torque_scale),
        "motor_time_constant_scale": float(hw.motor_tau_scale),
        "imu_misalignment_rotvec_rad": f(hw.imu_misalignment_rad),
        "accel_scale": f(hw.accel_scale),
        "gyro_scale": f(hw.gyro_scale),
        "camera_misalignment_rotvec_rad": f(hw.camera_misalignment_rad),
        "gps_lever_offset_m": f(hw.gps_lever_offset_m),
        "conventions": "scales multiply the nominal value; R_base_imu = R_nominal Exp(imu rotvec) (in imu_link); "
        "R_base_camera = Exp(camera rotvec) R_nominal (in base_link); the lever offset adds to the nominal "
        "antenna position in base_link",
    }
