"""Aerodynamics always on: the steady drag balance, and still air = wind 0, not "no drag"."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH, run_flights
from scipy.optimize import fsolve

from rfodg_jax.physics import engines
from rfodg_jax.physics.wind import WindConfig

G = 9.81


def _big_circle(sim, speed_mps=6.0, radius_m=600.0):
    """BATCH level circles of radius 600 m at 6 m/s over the sim region (centripetal 0.06 m/s²)."""
    from rfodg_jax.flights.parametric import CIRCLE, Parametric

    g = sim["region"].grid
    x0, y0, x1, y1 = g.bounds_m
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2, float(np.max(sim["hf"].z_m)) + 200.0], np.float32)
    rep = lambda a: jnp.asarray(np.repeat(np.asarray(a, np.float32)[None], BATCH, 0))
    return Parametric(
        kind=jnp.full(BATCH, CIRCLE, jnp.int32),
        center_m=rep(c),
        normal=rep([0, 0, 1]),
        v1=rep([1, 0, 0]),
        v2=rep([0, 1, 0]),
        radius_m=jnp.full(BATCH, radius_m, jnp.float32),
        omega_radps=jnp.full(BATCH, speed_mps / radius_m, jnp.float32),
    )


def _closed_form(vp, V):
    """(tilt rad, body-x specific force m/s²) of level flight at airspeed V along body x, solved
    from the drag model's equations written out here: thrust T along body z, body drag
    −(c_lin + c_quad·|v|)·v_b, rotor drag −k_d·ω·(in-plane air velocity) per rotor at ω = √(T/4k_η)."""
    m = vp.mass_kg
    cl, cq = np.array(vp.body_drag_linear_n_per_mps), np.array(vp.body_drag_quadratic_n_per_mps2)

    def forces_b(alpha, T):
        vb = np.array([V * np.cos(alpha), 0.0, V * np.sin(alpha)])  # air along −x·world seen in the tilted body
        body = -(cl + cq * V) * vb
        w = np.sqrt(T / 4 / vp.thrust_coeff_n_per_radps2)
        rotor = -4 * vp.rotor_drag_coeff * w * np.array([vb[0], vb[1], 0.0])
        return body + rotor + np.array([0.0, 0.0, T])

    def residual(x):
        alpha, T = x
        R = np.array([[np.cos(alpha), 0, np.sin(alpha)], [0, 1, 0], [-np.sin(alpha), 0, np.cos(alpha)]])
        f = R @ forces_b(alpha, T) + np.array([0, 0, -m * G])
        return [f[0], f[2]]

    alpha, T = fsolve(residual, [0.1, m * G])
    fb = forces_b(alpha, T)
    return alpha, (fb[0]) / m


# the MJX variant compiles its own rollout (slow set); rigid_body flies the same drag model here
@pytest.mark.parametrize("engine", ["rigid_body", pytest.param("mjx", marks=pytest.mark.slow)])
def test_steady_flight_drag_balance(sim, engine):
    vp = sim["vehicle"]
    model = None if engine == "mjx" else engines.get("rigid_body").build(vp, sim["hf"], 0.005, False)
    rows, _ = run_flights(sim, _big_circle(sim), 12.0, model=model, engine=engine)
    late = slice(8 * 200, None)  # after the start transient
    f_x = rows["gt_specific_force_mps2"][late, :, 0]
    roll, pitch = rows["rpy_rad"][late, :, 0], rows["rpy_rad"][late, :, 1]
    tilt = np.arccos(np.cos(roll) * np.cos(pitch))
    speed = np.linalg.norm(rows["vel_mps"][late, :, :2], axis=-1)
    alpha, fx_expected = _closed_form(vp, float(speed.mean()))
    # a real multirotor at 6 m/s: ~ -1.8 m/s² along body x and ~10° of lean (docs/physics.md)
    assert -2.2 < fx_expected < -1.3 and np.radians(7) < alpha < np.radians(13)
    assert abs(speed.mean() - 6.0) < 0.05
    np.testing.assert_allclose(f_x.mean(), fx_expected, rtol=0.03)
    np.testing.assert_allclose(tilt.mean(), alpha, rtol=0.03)  # the 0.06 m/s² of the turn adds 0.3° at most


@pytest.mark.slow  # two MJX compiles of its own
def test_still_air_is_zero_wind_not_no_drag(sim):
    """environment=calm and environment=windy with no wind, turbulence or gusts fly the same rows."""
    trajs = _big_circle(sim)
    calm, _ = run_flights(sim, trajs, 3.0, engine="mjx")
    windy0 = dataclasses.replace(WindConfig(), enabled=True, speed_mps=(0.0, 0.0), turbulence="none", gusts_per_min=0.0)
    zero, _ = run_flights(sim, trajs, 3.0, engine="mjx", wind_cfg=windy0)
    for k in ("pos_m", "vel_mps", "quat_wxyz", "imu_meas", "gt_specific_force_mps2"):
        np.testing.assert_array_equal(calm[k], zero[k], err_msg=k)
    assert np.abs(calm["gt_specific_force_mps2"][-200:, :, 0]).mean() > 1.0  # drag is there in still air
