"""The closed-form engine (physics.engine=rigid_body) against MJX: one step, and whole flights."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH, run_flights

from rfodg_jax.flights.placement import PlacementConfig, place_flights
from rfodg_jax.physics._mjx import mjx
from rfodg_jax.physics.engines import rigid_body


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    f32 = lambda x: np.asarray(x, np.float32)
    xfrc = np.zeros((n, 2, 6))
    xfrc[:, 1, :3] = rng.normal(size=(n, 3))  # wind drag is a world force at the CoM
    xfrc[:, 1, 3:] = 0.1 * rng.normal(size=(n, 3))
    return dict(
        qpos=f32(np.c_[rng.normal(size=(n, 3)) * 30.0, q]),
        qvel=f32(rng.normal(size=(n, 6)) * [3, 3, 3, 2, 2, 2]),
        act=f32(rng.uniform(0, 8, (n, 4))),
        ctrl=f32(rng.uniform(-1, 9, (n, 4))),  # ctrl beyond its range too
        xfrc_applied=f32(xfrc),
    )


@pytest.mark.parametrize("motor_lag", [True, False])
def test_one_step_matches_mjx(sim, motor_lag):
    """From random states (tumbling, off-range commands, applied force and torque), one step of the
    closed form and one mjx.step agree to float32 rounding in every quantity the rollout reads."""
    from rfodg_jax.physics import vehicle as quadrotor

    vp = sim["vehicle"] if motor_lag else dataclasses.replace(sim["vehicle"], motor_time_constant_s=0.0)
    _, mjx_model = quadrotor.build_model(vp, sim["geo"], 0.005, False)
    rb = rigid_body.build_model(vp, 0.005)
    assert rb.na == mjx_model.na
    st = _random_states(64)
    if not motor_lag:
        st["act"] = np.zeros((64, 0), np.float32)

    def with_mjx(s):
        d = mjx.step(mjx_model, mjx.make_data(mjx_model).replace(**s))
        return d.qpos, d.qvel, d.act, d.qacc

    def with_rb(s):
        d = rigid_body.step(rb, rigid_body.make_data(rb).replace(**s))
        return d.qpos, d.qvel, d.act, d.qacc

    a = jax.jit(jax.vmap(with_mjx))(st)
    b = jax.jit(jax.vmap(with_rb))(st)
    for name, x, y, tol in zip(("qpos", "qvel", "act", "qacc"), a, b, (1e-4, 2e-4, 1e-5, 1e-2)):
        assert x.shape == y.shape, name
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=tol, rtol=1e-4, err_msg=name)
    # The body really tumbles and the forces are not trivial: the test would see a wrong sign.
    assert float(jnp.abs(a[3][:, 3:]).max()) > 10.0


def test_rigid_body_flies_the_same_flights(sim):
    """Whole closed-loop flights with every sensor: the two engines' rows agree to millimetres,
    and the tracking error is the same."""
    cfg = PlacementConfig(radius_m=(40.0, 120.0), clearance_m=(30.0, 50.0), margin_m=60.0)
    trajs, _ = place_flights(11, np.arange(BATCH), sim["hf"], cfg)
    rows_mjx, _ = run_flights(sim, trajs, 6.0)
    rows_rb, _ = run_flights(sim, trajs, 6.0, model=rigid_body.build_model(sim["vehicle"], 0.005), engine="rigid_body")
    dpos = np.abs(rows_rb["pos_m"] - rows_mjx["pos_m"]).max()
    assert dpos < 5e-3, dpos
    np.testing.assert_allclose(rows_rb["imu_meas"], rows_mjx["imu_meas"], atol=0.05)
    assert np.array_equal(np.isnan(rows_rb["gps_meas"]), np.isnan(rows_mjx["gps_meas"]))
    np.testing.assert_allclose(rows_rb["lidar_meas"], rows_mjx["lidar_meas"], atol=0.02, equal_nan=True)
    err = lambda r: np.sqrt(np.mean(np.sum((r["pos_m"] - r["ref_pos_m"]) ** 2, -1), 0))
    np.testing.assert_allclose(err(rows_rb), err(rows_mjx), atol=2e-4)
    assert (np.linalg.norm(np.diff(rows_rb["pos_m"], axis=0), axis=-1).sum(0) > 15.0).all()  # they fly


def test_rigid_body_refuses_terrain_contact():
    from conftest import cfg as compose

    from rfodg_jax.core.errors import ConfigError
    from rfodg_jax.job.settings import Settings

    with pytest.raises(ConfigError, match="rigid_body has no terrain contact"):
        Settings.from_cfg(compose("physics.engine=rigid_body", "physics.terrain_contact=true"))
    with pytest.raises(ConfigError, match=r"physics\.engine must be one of"):
        Settings.from_cfg(compose("physics.engine=bullet"))
