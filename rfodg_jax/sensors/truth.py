"""The true state at a sensor's stamp, interpolated inside the physics step that contains it."""

from __future__ import annotations

import jax.numpy as jnp

from rfodg_jax.core.constants import GRAVITY_W_MPS2
from rfodg_jax.core.math3d import fdot, fnorm, matmul, quat_to_rot
from rfodg_jax.core.pytree import pytree_dataclass


@pytree_dataclass
class Truth:
    p_w: jnp.ndarray  # position of base_link, world, m
    R_wb: jnp.ndarray  # body→world rotation
    v_w: jnp.ndarray  # velocity, world, m/s
    omega_b: jnp.ndarray  # angular velocity, body, rad/s
    acc_w: jnp.ndarray  # linear acceleration, world, m/s²
    alpha_b: jnp.ndarray  # angular acceleration, body, rad/s²
    air_w: jnp.ndarray | None = None  # the wind at the vehicle, world, m/s (None: still air)
    rotor_speed_radps: jnp.ndarray | None = None  # (4,) rotor speeds during the step (None: not modelled)


def interpolate(qpos0, qvel0, qpos1, qvel1, qacc, alpha, air_w=None, rotor_speed_radps=None) -> Truth:
    """State at t_i + α·dt between two physics states. Positions, velocities and rates are
    linear in α, the attitude is the normalised linear blend of the quaternions (exact at α = 0
    and 1, error O(dt²ω²) between), and the acceleration is the step's own (Euler holds it
    constant across the step)."""
    q0, q1 = qpos0[3:7], qpos1[3:7]
    q1 = jnp.where(fdot(q0, q1) < 0, -q1, q1)
    q = (1 - alpha) * q0 + alpha * q1
    q = q / fnorm(q)
    lerp = lambda a, b: (1 - alpha) * a + alpha * b
    return Truth(
        lerp(qpos0[0:3], qpos1[0:3]),
        quat_to_rot(q),
        lerp(qvel0[0:3], qvel1[0:3]),
        lerp(qvel0[3:6], qvel1[3:6]),
        qacc[0:3],
        qacc[3:6],
        air_w,
        rotor_speed_radps,
    )


def at_state(qpos, qvel, qacc) -> Truth:
    """The true state at a physics state itself (no interpolation)."""
    return Truth(qpos[0:3], quat_to_rot(qpos[3:7]), qvel[0:3], qvel[3:6], qacc[0:3], qacc[3:6])


def specific_force_b(t: Truth, r_b=(0.0, 0.0, 0.0)):
    """What an ideal accelerometer at body point r_b reads, body frame: Rᵀ(a − g) plus the
    lever-arm terms α × r + ω × (ω × r). Hovering: (0, 0, +9.81)."""
    r = jnp.asarray(r_b, jnp.float32)
    f = matmul(t.R_wb.T, t.acc_w - jnp.asarray(GRAVITY_W_MPS2, jnp.float32))
    return f + jnp.cross(t.alpha_b, r) + jnp.cross(t.omega_b, jnp.cross(t.omega_b, r))
