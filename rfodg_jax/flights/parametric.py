"""Parametric reference paths: the paper's circle (Eq. 1) and lemniscate (Eq. 2).

    circle:      p(t) = c + r (cos ωt · v1 + sin ωt · v2)
    lemniscate:  p(t) = c + r (cos ωt · v1 + sin 2ωt · v2)

with unit normal n and orthonormal v1, v2 ⟂ n, c ∈ R³ (world frame, metres), r > 0 (m),
ω > 0 (rad/s). The flight starts at t = 0 at c + r·v1. Written for one flight; vmap for many.
Velocity, acceleration and jerk come from forward-mode differentiation of the same p(t), so the
controller's feed-forward can never disagree with the path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.flights import waypoint_path
from rfodg_jax.flights.waypoint_path import WaypointPath

CIRCLE, LEMNISCATE = 0, 1
KIND_NAMES = {CIRCLE: "circle", LEMNISCATE: "lemniscate"}
KIND_IDS = {v: k for k, v in KIND_NAMES.items()}


_TH = np.linspace(0.0, 2 * np.pi, (1 << 16) + 1)


def _unit_arc_length(k: float) -> np.ndarray:
    """Arc length of cos θ·v1 + sin kθ·v2 (unit radius) from 0 to each θ of _TH (trapezoid rule on
    2¹⁶ intervals: exact to ~1e-9 for these smooth integrands)."""
    speed = np.sqrt(np.sin(_TH) ** 2 + (k * np.cos(k * _TH)) ** 2)
    return np.r_[0.0, np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(_TH))]


_ARC = {CIRCLE: _TH.copy(), LEMNISCATE: _unit_arc_length(2.0)}  # a loop is 2π r (circle), ≈ 9.43 r (lemniscate)


def phase_for_length(kind: int, length_per_radius) -> np.ndarray:
    """ωt (rad) at which a flight of this kind has covered ``length_per_radius`` × r of its path
    (host NumPy; whole loops plus the inverted arc length of the last part)."""
    arc = _ARC[int(kind)]
    s = np.asarray(length_per_radius, np.float64)
    loops = np.floor(s / arc[-1])
    return loops * 2 * np.pi + np.interp(s - loops * arc[-1], arc, _TH)


@pytree_dataclass
class Parametric:
    """One parametric flight (or a batch, with a leading axis on every field)."""

    kind: jnp.ndarray  # int32: CIRCLE or LEMNISCATE
    center_m: jnp.ndarray  # (3,) c, world frame
    normal: jnp.ndarray  # (3,) n, unit
    v1: jnp.ndarray  # (3,) unit, ⟂ n
    v2: jnp.ndarray  # (3,) unit, ⟂ n and v1 (v2 = n × v1)
    radius_m: jnp.ndarray  # r
    omega_radps: jnp.ndarray  # ω


@pytree_dataclass
class Reference:
    """The reference state at one instant: world-frame position and derivatives, yaw (rad)."""

    p_m: jnp.ndarray
    v_mps: jnp.ndarray
    a_mps2: jnp.ndarray
    j_mps3: jnp.ndarray
    yaw_rad: jnp.ndarray
    yaw_rate_radps: jnp.ndarray


def basis_from_normal(normal, heading_rad=0.0):
    """Orthonormal (n, v1, v2) from a normal and a heading, deterministically.

    v1 is world east projected onto the plane ⟂ n (world north where n is nearly east), turned by
    ``heading_rad`` about n; v2 = n × v1, so (v1, v2, n) is right-handed and, for a level path,
    v1 = east and v2 = north at heading 0.
    """
    n = normal / jnp.linalg.norm(normal)
    east = jnp.array([1.0, 0.0, 0.0], n.dtype)
    north = jnp.array([0.0, 1.0, 0.0], n.dtype)
    ref = jnp.where(jnp.abs(n[0]) > 0.9, north, east)
    a = ref - jnp.dot(ref, n) * n
    a = a / jnp.linalg.norm(a)
    b = jnp.cross(n, a)
    v1 = jnp.cos(heading_rad) * a + jnp.sin(heading_rad) * b
    v2 = jnp.cross(n, v1)
    return n, v1, v2


def position(traj, t_s):
    """p(t) in the world frame (m) for scalar time t_s (s) since the flight's start: the paper's
    equation for a :class:`Parametric` flight, the piecewise polynomial for a mission
    (:class:`rfodg_jax.flights.waypoint_path.WaypointPath`)."""
    if isinstance(traj, WaypointPath):
        return waypoint_path.position(traj, t_s)
    k = jnp.where(traj.kind == LEMNISCATE, 2.0, 1.0)
    wt = traj.omega_radps * t_s
    return traj.center_m + traj.radius_m * (jnp.cos(wt) * traj.v1 + jnp.sin(k * wt) * traj.v2)


def derivatives(traj, t_s):
    """(p, v, a, j) at t_s, by nested forward-mode differentiation of :func:`position`."""
    one = jnp.ones_like(t_s)
    d1 = lambda t: jax.jvp(lambda s: position(traj, s), (t,), (one,))
    d2 = lambda t: jax.jvp(d1, (t,), (one,))
    ((p, v), (_, a)), (_, (_, j)) = jax.jvp(d2, (t_s,), (one,))
    return p, v, a, j


def reference(traj, t_s) -> Reference:
    """Reference with yaw along the horizontal velocity (nose-forward flight, as a mapping
    survey flies) and its rate from the velocity and acceleration; a mission carries its own yaw
    profile (which also turns during stops, where the velocity has no direction)."""
    p, v, a, j = derivatives(traj, t_s)
    if isinstance(traj, WaypointPath):
        yaw, yaw_rate = jax.jvp(lambda s: waypoint_path.yaw(traj, s), (t_s,), (jnp.ones_like(t_s),))
        return Reference(p, v, a, j, yaw, yaw_rate)
    vh2 = v[0] ** 2 + v[1] ** 2
    yaw = jnp.arctan2(v[1], v[0])
    yaw_rate = jnp.where(vh2 > 1e-6, (v[0] * a[1] - v[1] * a[0]) / jnp.maximum(vh2, 1e-6), 0.0)
    return Reference(p, v, a, j, yaw, yaw_rate)
