"""Geometric tracking controller on SE(3) (Lee, Leok & McClamroch 2010) with differential-flatness
feed-forward (Mellinger & Kumar 2011): reference acceleration in the thrust, reference jerk and
yaw rate in the angular-velocity target. Pure function of one vehicle's state; vmap for many.
Rotor thrusts come from `allocate`: under saturation roll/pitch come first, then collective thrust,
and yaw gets the headroom left.

Gains are given as natural frequencies and damping ratios, so they scale with the vehicle:
k_x = m ω_p², k_v = 2 ζ_p ω_p m; k_R = J ω_a², k_Ω = 2 ζ_a ω_a J (per body axis).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from rfodg_jax.core.config import boolean, positive_float
from rfodg_jax.core.constants import GRAVITY_MPS2
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.math3d import fdot, fnorm, matmul, quat_to_rot, vee
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.flights.parametric import Reference
from rfodg_jax.physics import aerodynamics
from rfodg_jax.physics.aerodynamics import AeroParams
from rfodg_jax.physics.vehicle import QuadrotorParams


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    position_freq_radps: float = 3.0
    position_damping: float = 1.0
    attitude_freq_radps: float = 18.0
    attitude_damping: float = 0.9
    yaw_freq_radps: float = 6.0
    yaw_damping: float = 1.0
    drag_feedforward: bool = True  # add the nominal vehicle's drag at the reference velocity to the thrust

    @classmethod
    def from_cfg(cls, c) -> ControllerConfig:
        gains = [f.name for f in dataclasses.fields(cls) if f.type in (float, "float")]
        out = cls(
            **{n: positive_float(c[n], f"controller.{n}") for n in gains if n in c},
            drag_feedforward=boolean(c.get("drag_feedforward", True), "controller.drag_feedforward"),
        )
        for n in gains:
            v = getattr(out, n)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"controller.{n} must be a positive number, got {v}")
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
    aero: AeroParams | None = None  # the nominal vehicle's drag for the feed-forward (None: none)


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
        aero=vehicle.aero_params() if cfg.drag_feedforward else None,
    )


def desired_attitude(cp: ControllerParams, ref: Reference, force_w):
    """Desired body→world rotation and body angular velocity for a desired force (world, N)."""
    f_norm = jnp.maximum(fnorm(force_w), 1e-6)
    b3 = force_w / f_norm
    xc = jnp.array([jnp.cos(ref.yaw_rad), jnp.sin(ref.yaw_rad), 0.0])
    b2 = jnp.cross(b3, xc)
    b2 = b2 / jnp.maximum(fnorm(b2), 1e-6)
    b1 = jnp.cross(b2, b3)
    Rd = jnp.stack([b1, b2, b3], axis=1)
    h = (cp.mass_kg / f_norm) * (ref.j_mps3 - fdot(b3, ref.j_mps3) * b3)
    Wd = jnp.array([-fdot(h, b2), fdot(h, b1), ref.yaw_rate_radps * b3[2]])
    return Rd, Wd


def feedforward_force(cp: ControllerParams, ref: Reference, quat_wxyz=None):
    """Force (world, N) that flies the reference exactly with zero tracking error: m (a + g), and,
    with the drag feed-forward, minus the nominal vehicle's drag at the reference velocity in still
    air at attitude ``quat_wxyz`` (rotor speeds of the hover-share of that thrust). It stands in for
    PX4's velocity-loop integrator in steady flight: without it this integrator-free controller
    lags its plan by drag / k_x (0.2 m at 6 m/s)."""
    f = cp.mass_kg * (ref.a_mps2 + jnp.array([0.0, 0.0, GRAVITY_MPS2]))
    if cp.aero is None or quat_wxyz is None:
        return f
    rotor_thrust = jnp.full(4, 0.25, jnp.float32) * fnorm(f)
    drag_w, _ = aerodynamics.wrench_w(cp.aero, quat_wxyz, ref.v_mps, jnp.zeros(3), rotor_thrust, jnp.zeros(3))
    return f - drag_w


def allocate(cp: ControllerParams, thrust_n, moment_b):
    """Rotor thrusts (4,) in [0, max_thrust_n] for a collective thrust f (N) and body moment M (3,)
    (N·m), desaturated by priority as PX4's sequential-desaturation mixer does: roll/pitch first,
    then collective thrust, and yaw gets the headroom left.

    While ``alloc_inv @ [f, M]`` lies within the rotor limits it is returned unchanged (bit for bit).
    Otherwise the rotor thrusts are u = c·F + r·w + s·y, with ``c`` (rotor thrusts per newton of
    collective; > 0, 1/4 each for the X layout), ``w`` (the commanded roll/pitch moment) and ``y``
    (the commanded yaw moment) from the columns of ``alloc_inv``, so that F, r and s each move one
    axis of A @ u and no other. In order of priority:

    1. Roll/pitch, r: kept whole (r = 1) whenever some collective holds them with no yaw. Otherwise
       Mx and My are scaled down together (their ratio, the tilt direction, is kept) by the largest
       r < 1 that fits at all; one rotor pair then sits at 0 and max, which fixes the collective
       (2·max for the X layout) up to what yaw can trade against it.
    2. Collective, F: the commanded f, moved up or down to the nearest value at which that
       roll/pitch fits together with some part s ∈ [0, 1] of the yaw command.
    3. Yaw, s: the largest s ∈ [0, 1] that keeps every rotor in [0, max] at that F, so the yaw
       moment keeps its sign and is cut to the most the rotors allow with thrust and roll/pitch
       fixed (none at all where no headroom is left).
    4. A final clip to [0, max] for rounding.

    That is the lexicographic optimum (roll/pitch magnitude, then |thrust error|, then yaw) over yaw
    moments between 0 and the command, and continuous in the command. Branch-free, static shapes.
    """
    P, umax = cp.alloc_inv, cp.max_thrust_n
    f = jnp.asarray(thrust_n, P.dtype)
    m = jnp.asarray(moment_b, P.dtype)
    direct = matmul(P, jnp.concatenate([f[None], m]))
    c, w, y = P[:, 0], P[:, 1] * m[0] + P[:, 2] * m[1], P[:, 3] * m[2]
    inf = jnp.asarray(jnp.inf, P.dtype)
    safe_div = lambda num, den: jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), inf)
    # In units of collective (divided by c), rotor i is in [0, umax] iff lo_i(s) ≤ F ≤ lo_i(s) + h_i,
    # lo_i(s) = −(r·v_i + s·z_i), with v = w/c, z = y/c, h = umax/c.
    v, z, h = w / c, y / c, umax / c
    # 1. With s = 0 a common F exists iff r·(v_j − v_i) ≤ h_j for all i, j.
    r = jnp.minimum(1.0, jnp.min(safe_div(h, v - jnp.min(v))))
    lo0 = -r * v
    hi0 = lo0 + h
    # 2. F's range over s ∈ [0, sb], the values of s at which some F fits (lo_i(s) ≤ hi_j(s) ∀ i, j):
    # max of the concave min_j hi_j(s) and min of the convex max_i lo_i(s), found among the ends and
    # the lines' crossings.
    dz = z[None, :] - z[:, None]  # [i, j] = z_j − z_i
    sb = jnp.clip(jnp.min(safe_div(hi0[None, :] - lo0[:, None], dz)), 0.0, 1.0)
    cross_hi = (hi0[:, None] - hi0[None, :]) / jnp.where(dz != 0, -dz, 1.0)
    cross_lo = (lo0[:, None] - lo0[None, :]) / jnp.where(dz != 0, -dz, 1.0)
    cand = jnp.clip(jnp.concatenate([jnp.stack([0.0, sb]), cross_hi.ravel(), cross_lo.ravel()]), 0.0, sb)
    lo_c = lo0[None, :] - cand[:, None] * z[None, :]
    f_min = jnp.min(jnp.max(lo_c, axis=1))
    f_max = jnp.max(jnp.min(lo_c + h[None, :], axis=1))
    F = jnp.minimum(jnp.maximum(f, f_min), f_max)
    # 3. Largest s ∈ [0, 1] with 0 ≤ u_i + s·y_i ≤ umax (an upper bound on s from every rotor).
    u = c * F + r * w
    s = jnp.clip(jnp.min(safe_div(jnp.where(y > 0, umax - u, u), jnp.abs(y))), 0.0, 1.0)
    u = u + s * y
    # 4. The unsaturated command exactly as the inverse gives it; clip the rounding.
    fits = jnp.all((direct >= 0.0) & (direct <= umax))
    return jnp.clip(jnp.where(fits, direct, u), 0.0, umax)


def control(cp: ControllerParams, ref: Reference, pos_w, quat_wxyz, vel_w, omega_b):
    """Rotor thrust commands (4,) in newtons within [0, max_thrust_n], mixed by `allocate`."""
    R = quat_to_rot(quat_wxyz)
    ff = feedforward_force(cp, ref, quat_wxyz)
    force = -cp.kx * (pos_w - ref.p_m) - cp.kv * (vel_w - ref.v_mps) + ff
    Rd, Wd = desired_attitude(cp, ref, force)
    thrust = jnp.maximum(fdot(force, R[:, 2]), 0.0)
    eR = 0.5 * vee(matmul(Rd.T, R) - matmul(R.T, Rd))
    eW = omega_b - matmul(matmul(R.T, Rd), Wd)
    J = cp.inertia_kgm2
    moment = -cp.kR * eR - cp.kW * eW + jnp.cross(omega_b, J * omega_b)
    return allocate(cp, thrust, moment)
