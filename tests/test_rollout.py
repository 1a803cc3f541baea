import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH, run_flights

from rfodg_jax.core.math3d import quat_to_rot
from rfodg_jax.flights.placement import PlacementConfig, place_flights
from rfodg_jax.physics import vehicle as quadrotor


@pytest.fixture(scope="module")
def flown(sim):
    """BATCH random flights at the default speed ranges, 20 s each."""
    cfg = PlacementConfig(radius_m=(40.0, 120.0), clearance_m=(30.0, 50.0), margin_m=60.0)
    trajs, _ = place_flights(14, np.arange(BATCH), sim["hf"], cfg)  # a seed whose flights include crash candidates
    rows, states = run_flights(sim, trajs, 20.0)
    return trajs, rows, states


def test_the_manifest_records_the_hardware_each_flight_flies_with(sim):
    """The manifest's per-flight hardware (``draw_hardware``, drawn before anything flies) is the
    hardware ``init_flights`` gives each flight's state, bit for bit, with variability on as in the
    default vehicle; each value lies within its spread around nominal and differs between flights."""
    import jax
    from conftest import sensor_suite

    from rfodg_jax.flights.placement import flight_keys
    from rfodg_jax.physics import rollout
    from rfodg_jax.physics.engines import rigid_body
    from rfodg_jax.physics.variability import VariabilityConfig

    var = VariabilityConfig.from_cfg(
        {"enabled": True, "mass_pct": 3.0, "thrust_coeff_pct": 3.0, "camera_mount_deg": 0.5, "gps_lever_arm_m": 0.02}
    )
    sc = rollout.StepConfig(
        sensors=sensor_suite(),
        collision_radius_m=sim["vehicle"].collision_radius_m,
        engine="rigid_body",
        estimator=None,
        feedback="truth",
        variability=var,
    )
    tr = jax.tree_util.tree_map(jnp.asarray, place_flights(5, np.arange(BATCH), sim["hf"], PlacementConfig())[0])
    keys = flight_keys(7, np.arange(BATCH))
    model = rigid_body.build_model(sim["vehicle"], 0.005)
    flown = jax.tree_util.tree_map(np.asarray, rollout.init_flights(model, sim["cp"], sc, tr, keys).hardware)
    recorded = jax.tree_util.tree_map(np.asarray, rollout.draw_hardware(var, keys))
    assert jax.tree_util.tree_structure(recorded) == jax.tree_util.tree_structure(flown)
    jax.tree_util.tree_map(np.testing.assert_array_equal, recorded, flown)  # every field, bit for bit
    assert np.all(np.abs(flown.mass_scale - 1.0) <= 0.03) and len(np.unique(flown.mass_scale)) == BATCH
    assert np.all(np.abs(flown.thrust_scale - 1.0) <= 0.03) and flown.thrust_scale.shape == (BATCH, 4)
    assert np.all(np.abs(flown.camera_misalignment_rad) <= np.deg2rad(0.5)) and np.any(flown.camera_misalignment_rad)
    assert np.all(np.abs(flown.gps_lever_offset_m) <= 0.02)
    np.testing.assert_array_equal(flown.gyro_scale, 1.0)  # a spread of 0: the nominal value


def test_flown_path_tracks_reference(flown):
    trajs, rows, _ = flown
    err = np.linalg.norm(rows["pos_m"] - rows["ref_pos_m"], axis=-1)
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert rms.max() < 0.5, rms
    assert not rows["crashed"].any()
    # The flights really move along their paths (not a trivially hovering vehicle).
    travelled = np.linalg.norm(np.diff(rows["pos_m"], axis=0), axis=-1).sum(axis=0)
    planned = np.linalg.norm(np.diff(rows["ref_pos_m"], axis=0), axis=-1).sum(axis=0)
    np.testing.assert_allclose(travelled, planned, rtol=0.01)
    assert np.all(planned >= 0.99 * 20.0 * trajs.radius_m * trajs.omega_radps)  # at least r·ω all the way


def test_flights_start_on_reference_with_matching_velocity(flown):
    _, rows, _ = flown
    np.testing.assert_allclose(rows["pos_m"][0], rows["ref_pos_m"][0], atol=1e-3)
    v_fd = (rows["pos_m"][1] - rows["pos_m"][0]) * 200.0
    np.testing.assert_allclose(rows["vel_mps"][0], v_fd, atol=0.05)


def test_state_is_consistent(flown):
    _, rows, _ = flown
    q = rows["quat_wxyz"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-4)
    # Velocity column is the derivative of position (world frame).
    v_fd = (rows["pos_m"][2:] - rows["pos_m"][:-2]) * 100.0
    np.testing.assert_allclose(rows["vel_mps"][1:-1], v_fd, atol=0.05)
    # Roll/pitch/yaw are the Z-Y-X Euler angles of the quaternion.
    R = np.asarray(quat_to_rot(jnp.asarray(q[100, 0])))
    roll, pitch, yaw = rows["rpy_rad"][100, 0]
    cz, sz, cy, sy, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    np.testing.assert_allclose(Rz @ Ry @ Rx, R, atol=1e-5)
    # Yaw follows the direction of travel (nose-forward flight).
    v = rows["vel_mps"][200:, :, :2]
    heading = np.arctan2(v[..., 1], v[..., 0])
    d = np.angle(np.exp(1j * (rows["rpy_rad"][200:, :, 2] - heading)))
    assert np.abs(d).max() < 0.1


def _crash_trajs(flown):
    """Lower two flights so their paths cut into the terrain after a safe start: each is lowered
    by its minimum clearance plus half the extra clearance it had at the start, so it starts at
    least 3 m up and later dips at least 3 m into the ground."""
    trajs, rows, _ = flown
    agl = rows["ref_pos_m"][..., 2] - rows["terrain_m"]
    start, low = agl[0], agl.min(axis=0)
    picks = np.flatnonzero(start - low > 6.0)[:2]
    assert len(picks) == 2, "test flights too level to build a crash case"
    c = np.array(trajs.center_m)
    c[picks, 2] -= low[picks] + 0.5 * (start[picks] - low[picks])
    return dataclasses.replace(trajs, center_m=c), picks


def test_flight_into_terrain_is_flagged_and_frozen(sim, flown):
    trajs, picks = _crash_trajs(flown)
    rows, states = run_flights(sim, trajs, 20.0)
    crashed = rows["crashed"]
    others = np.setdiff1d(np.arange(BATCH), picks)
    assert crashed[-1, picks].all() and not crashed[:, others].any()
    for f in picks:
        k = np.argmax(crashed[:, f])
        assert 0 < k < crashed.shape[0] - 1
        assert crashed[k:, f].all()  # once crashed, always crashed
        np.testing.assert_allclose(rows["pos_m"][k + 1 :, f] - rows["pos_m"][k, f], 0.0, atol=1e-4)  # frozen
        # It touched: the collision sphere's bottom reached the terrain within one step's travel.
        gap = rows["pos_m"][k, f, 2] - sim["vehicle"].collision_radius_m - rows["terrain_m"][k, f]
        assert -0.2 < gap <= 0.0
        assert abs(states.crash_time_s[f] - k / 200.0) <= 1 / 200.0 + 1e-6
    assert np.isnan(states.crash_time_s[others]).all()


@pytest.mark.slow
def test_mjx_terrain_contact_mode(sim, flown):
    """With MJX sphere-heightfield contact, a crashing flight comes to rest on the terrain and
    the others still track their references."""
    _, model = quadrotor.build_model(sim["vehicle"], sim["geo"], 0.005, True)
    trajs, picks = _crash_trajs(flown)
    rows, _ = run_flights(sim, trajs, 20.0, terrain_contact=True, model=model)
    crashed = rows["crashed"]
    others = np.setdiff1d(np.arange(BATCH), picks)
    assert crashed[-1, picks].all() and not crashed[:, others].any()
    err = np.linalg.norm(rows["pos_m"][:, others] - rows["ref_pos_m"][:, others], axis=-1)
    assert np.sqrt(np.mean(err**2, axis=0)).max() < 0.5
    # Lying on the ground, not sunk through it: bottom of the sphere within 0.3 m of the surface.
    gap = rows["pos_m"][-1, picks, 2] - sim["vehicle"].collision_radius_m - rows["terrain_m"][-1, picks]
    assert np.all(np.abs(gap) < 0.3), gap


@pytest.mark.parametrize("substeps, traces", [(1, 1), (2, 2)])
def test_the_row_loop_traces_no_loop_of_no_turns(sim, monkeypatch, substeps, traces):
    """A row is its own physics step plus ``substeps - 1`` more in a loop. With one step a row (the
    default) there is no loop: JAX would trace one of no turns all the same, a whole second flight
    step (seconds of a first run's set-up) that lowering then drops. Traced, not compiled."""
    import jax
    from conftest import sensor_suite

    from rfodg_jax.flights.placement import flight_keys
    from rfodg_jax.physics import rollout
    from rfodg_jax.physics.engines import rigid_body

    calls = []
    real = rollout.flight_step

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(rollout, "flight_step", counted)
    sc = rollout.StepConfig(
        sensors=sensor_suite(physics_rate_hz=200.0 * substeps),
        collision_radius_m=sim["vehicle"].collision_radius_m,
        engine="rigid_body",
        substeps=substeps,
        estimator=None,
        feedback="truth",
        physics_rate_hz=200.0 * substeps,
    )
    tr = jax.tree_util.tree_map(jnp.asarray, place_flights(5, np.arange(BATCH), sim["hf"], PlacementConfig())[0])
    model = rigid_body.build_model(sim["vehicle"], 0.005 / substeps)
    states = rollout.init_flights.trace(model, sim["cp"], sc, tr, flight_keys(0, np.arange(BATCH))).out_info
    rollout.simulate_chunk.trace(model, sim["hf"], sim["cp"], tr, states, jnp.int32(0), sc, n_rows=4)
    assert len(calls) == traces
