"""The vehicle's aerodynamics, always on: body drag and rotor drag on the air-relative velocity.

Still air is wind = 0, not "no drag": the same forces act in ``environment=calm`` and in
``environment=windy`` with zero wind. For one flight (vmap for many); the rollout applies the
result as MuJoCo's ``xfrc_applied`` (a world-frame force and torque at the centre of mass), so both
engines fly the same dynamics.

With v_b = Rᵀ (v − wind) the air-relative velocity of the centre of mass in base_link (FLU):

* **Body (parasitic) drag**, per body axis, at the centre of mass:
  F_body = −(c_lin + c_quad ‖v_b‖) ⊙ v_b   (N; c_lin N/(m/s), c_quad N/(m/s)², each (3,)).
* **Rotor drag** (induced drag / blade flapping, as RotorPy and PX4's Gazebo motor model write it):
  each rotor i at r_i sees the air velocity u_i = v_b + ω × r_i and feels, in the rotor plane,
  F_i = −k_d ω_i (u_i − (u_i·z) z), with its speed ω_i = √(T_i / k_η) from its thrust T_i.
  The moments Σ r_i × F_i act too (the rotors sit above the centre of mass).

Rotor drag is linear in airspeed with a slope ∝ Σ ω_i ≈ 4√(m g / 4 k_η) near hover: the
"momentum drag" that PX4's EKF2 models with EKF2_MCOEF, and the reason a multirotor's
accelerometer reads a body-x force against its motion in steady flight.
"""

from __future__ import annotations

import jax.numpy as jnp

from rfodg_jax.core.math3d import fnorm, fsum, matmul, quat_to_rot
from rfodg_jax.core.pytree import pytree_dataclass


@pytree_dataclass
class AeroParams:
    """The aerodynamic constants of one vehicle (float32 arrays; per flight under variability)."""

    body_drag_linear_n_per_mps: jnp.ndarray  # (3,) body x, y, z
    body_drag_quadratic_n_per_mps2: jnp.ndarray  # (3,)
    rotor_drag_coeff_n_per_mps_per_radps: jnp.ndarray  # k_d
    thrust_coeff_n_per_radps2: jnp.ndarray  # k_η: T = k_η ω²
    rotor_pos_b_m: jnp.ndarray  # (4, 3) rotor hubs in base_link


def rotor_speed_radps(ap: AeroParams, thrust_n):
    """Rotor speeds (4,) rad/s of rotor thrusts (4,) N: ω = √(T / k_η)."""
    return jnp.sqrt(jnp.maximum(thrust_n, 0.0) / ap.thrust_coeff_n_per_radps2)


def wrench_b(ap: AeroParams, v_rel_b, omega_b, rotor_speed):
    """(force (3,) N, torque (3,) N·m) in base_link about the centre of mass."""
    speed = fnorm(v_rel_b)
    f_body = -(ap.body_drag_linear_n_per_mps + ap.body_drag_quadratic_n_per_mps2 * speed) * v_rel_b
    u = v_rel_b[None, :] + jnp.cross(omega_b[None, :], ap.rotor_pos_b_m)  # (4, 3) air velocity at each hub
    u_plane = u.at[:, 2].set(0.0)  # rotor axes are body z
    f_rot = -ap.rotor_drag_coeff_n_per_mps_per_radps * rotor_speed[:, None] * u_plane
    return f_body + fsum(f_rot, 0), fsum(jnp.cross(ap.rotor_pos_b_m, f_rot), 0)


def wrench_w(ap: AeroParams, quat_wxyz, vel_w, omega_b, rotor_thrust_n, wind_w):
    """(force (3,), torque (3,)) in the world frame at the centre of mass, MuJoCo's ``xfrc_applied``
    layout, for the state (attitude, world velocity, body rates), rotor thrusts and wind (world)."""
    R = quat_to_rot(quat_wxyz)
    f_b, t_b = wrench_b(ap, matmul(R.T, vel_w - wind_w), omega_b, rotor_speed_radps(ap, rotor_thrust_n))
    return matmul(R, f_b), matmul(R, t_b)
