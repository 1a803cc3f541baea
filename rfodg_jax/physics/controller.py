"""Geometric tracking controller on SE(3) (Lee, Leok & McClamroch 2010) with differential-flatness
feed-forward (Mellinger & Kumar 2011): reference acceleration in the thrust, reference jerk and
yaw rate in the angular-velocity target. Pure function of one vehicle's state; vmap for many.

Gains are given as natural frequencies and damping ratios, so they scale with the vehicle:
k_x = m ω_p², k_v = 2 ζ_p ω_p m; k_R = J ω_a², k_Ω = 2 ζ_a ω_a J (per body axis).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from rfodg_jax.core.constants import GRAVITY_MPS2
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.math3d import quat_to_rot, vee
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.flights.parametric import Reference
from rfodg_jax.physics.vehicle import QuadrotorParams


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    position_freq_radps: float = 3.0
    position_damping: float = 1.0
    attitude_freq_radps: float = 18.0
    attitude_damping: float = 0.9
    yaw_freq_radps: float = 6.0
    yaw_damping: float = 1.0

    @classmethod
    def from_cfg(cls, c) -> ControllerConfig:
        out = cls(**{f.name: float(c[f.name]) for f in dataclasses.fields(cls) if f.name in c})
        for f in dataclasses.fields(cls):
            v = getattr(out, f.name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"controller.{f.name} must be a positive number, got {v}")
        return out


@pytree_dataclass
class ControllerParams:
    mass_kg: jnp.ndarray
    inertia_kgm2: jnp.ndarray  # (3,)
    kx: jnp.ndarray
    kv: jnp.ndarray
    kR: jnp.ndarray  # (3,)
    kW: jnp.ndarray  # (3,)
    alloc_inv: jnp.ndarray  # (4, 4): rotor thrusts = alloc_inv @ [f, Mx, My, Mz]
    max_thrust_n: jnp.ndarray


def make_params(vehicle: QuadrotorParams, cfg: ControllerConfig) -> ControllerParams:
    m, J = vehicle.mass_kg, np.asarray(vehicle.inertia_kgm2)
    wa = np.array([cfg.attitude_freq_radps, cfg.attitude_freq_radps, cfg.yaw_freq_radps])
    za = np.array([cfg.attitude_damping, cfg.attitude_damping, cfg.yaw_damping])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return ControllerParams(
        mass_kg=f32(m),
        inertia_kgm2=f32(J),
        kx=f32(m * cfg.position_freq_radps**2),
        kv=f32(2 * cfg.position_damping * cfg.position_freq_radps * m),
        kR=f32(J * wa**2),
        kW=f32(2 * za * wa * J),
        alloc_inv=f32(np.linalg.inv(vehicle.allocation())),
        max_thrust_n=f32(vehicle.max_thrust_per_rotor_n),
    )


def desired_attitude(cp: ControllerParams, ref: Reference, force_w):
    """Desired body→world rotation and body angular velocity for a desired force (world, N)."""
    fnorm = jnp.maximum(jnp.linalg.norm(force_w), 1e-6)
    b3 = force_w / fnorm
    xc = jnp.array([jnp.cos(ref.yaw_rad), jnp.sin(ref.yaw_rad), 0.0])
    b2 = jnp.cross(b3, xc)
    b2 = b2 / jnp.maximum(jnp.linalg.norm(b2), 1e-6)
    b1 = jnp.cross(b2, b3)
    Rd = jnp.stack([b1, b2, b3], axis=1)
    h = (cp.mass_kg / fnorm) * (ref.j_mps3 - jnp.dot(b3, ref.j_mps3) * b3)
    Wd = jnp.array([-jnp.dot(h, b2), jnp.dot(h, b1), ref.yaw_rate_radps * b3[2]])
    return Rd, Wd


def feedforward_force(cp: ControllerParams, ref: Reference):
    """Force (world, N) that flies the reference exactly with zero tracking error."""
    return cp.mass_kg * (ref.a_mps2 + jnp.array([0.0, 0.0, GRAVITY_MPS2]))


def control(cp: ControllerParams, ref: Reference, pos_w, quat_wxyz, vel_w, omega_b):
    """Rotor thrust commands (4,) in newtons, clipped to [0, max_thrust_n]."""
    R = quat_to_rot(quat_wxyz)
    force = -cp.kx * (pos_w - ref.p_m) - cp.kv * (vel_w - ref.v_mps) + feedforward_force(cp, ref)
    Rd, Wd = desired_attitude(cp, ref, force)
    thrust = jnp.maximum(jnp.dot(force, R[:, 2]), 0.0)
    eR = 0.5 * vee(Rd.T @ R - R.T @ Rd)
    eW = omega_b - R.T @ Rd @ Wd
    J = cp.inertia_kgm2
    moment = -cp.kR * eR - cp.kW * eW + jnp.cross(omega_b, J * omega_b)
    u = cp.alloc_inv @ jnp.concatenate([thrust[None], moment])
    return jnp.clip(u, 0.0, cp.max_thrust_n)
