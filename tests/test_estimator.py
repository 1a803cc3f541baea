"""The onboard EKF in the loop: consistent (NEES in its χ² band), errors on the order of the GPS
error, a controller that tracks its plan, and drift and recovery through a GPS outage as its
covariance says. Statistics over a batch of flights, against the truth the simulator knows."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH, run_flights, sensor_suite
from conftest import branches as count_branches
from scipy.stats import chi2

from rfodg_jax.core.heightfield import make_heightfield
from rfodg_jax.estimation import ekf, onboard
from rfodg_jax.estimation.ekf import EstimatorConfig
from rfodg_jax.flights.placement import PlacementConfig, place_flights
from rfodg_jax.physics import engines
from rfodg_jax.sensors import suite

SECONDS = 40.0


def _fly(sim, seconds=SECONDS, sensors=None, seed=5):
    cfg = PlacementConfig(radius_m=(40.0, 120.0), clearance_m=(40.0, 60.0), margin_m=60.0)
    trajs, _ = place_flights(seed, np.arange(BATCH), sim["hf"], cfg)
    model = engines.get("rigid_body").build(sim["vehicle"], sim["hf"], 0.005, False)
    return run_flights(
        sim, trajs, seconds, model=model, engine="rigid_body", feedback="estimate", sensors=sensors, seed=seed
    )[0]


def _err(rows):
    return rows["est_pos_m"] - rows["pos_m"], rows["est_pos_std_m"]


@pytest.fixture(scope="module")
def est_flown(sim):
    return _fly(sim)


def test_estimator_is_consistent(est_flown):
    """Position NEES per time step, averaged over the flights, lies in its 95 % χ² band
    (3 degrees of freedom per flight) at ≥ 90 % of the time steps, and on average."""
    e, s = _err(est_flown)
    nees = ((e / s) ** 2).sum(-1)[200:]  # (T, B), after the first second
    lo, hi = chi2.ppf([0.025, 0.975], 3 * BATCH) / BATCH
    mean_t = nees.mean(1)
    assert lo < mean_t.mean() < hi
    assert ((mean_t > lo) & (mean_t < hi)).mean() >= 0.9


def test_estimate_error_is_on_the_order_of_the_gps_error(sim, est_flown):
    e, _ = _err(est_flown)
    gps = sim["sensors"].gps
    h_rms = np.sqrt((e[..., :2] ** 2).sum(-1).mean())
    gps_h_rms = gps.horizontal_sigma_m * np.sqrt(2)  # the receiver's horizontal RMS error
    assert 0.3 * gps_h_rms < h_rms < 1.5 * gps_h_rms
    # the height: barometer-aided, well below the GPS's vertical σ
    assert np.sqrt((e[..., 2] ** 2).mean()) < 0.5 * gps.vertical_sigma_m


def test_tracking_is_realistic(sim, est_flown):
    """No more millimetre tracking: the controller follows its plan to decimetres (est vs plan),
    and the true path wanders from the plan by the estimation error (truth vs plan)."""
    r = est_flown
    ctrl = np.sqrt(((r["est_pos_m"] - r["ref_pos_m"]) ** 2).sum(-1).mean(0))  # per flight
    true = np.sqrt(((r["pos_m"] - r["ref_pos_m"]) ** 2).sum(-1).mean(0))
    est = np.sqrt(((r["est_pos_m"] - r["pos_m"]) ** 2).sum(-1).mean(0))
    assert np.all((ctrl > 0.05) & (ctrl < 1.5)), ctrl
    assert np.all(true > 0.1), true  # not the 2.7 mm of truth feedback
    assert np.all(true < np.sqrt(est**2 + ctrl**2) + 0.5), (true, est, ctrl)


@pytest.mark.slow  # a compile of its own
def test_gps_outage_drifts_and_recovers_as_the_covariance_says(sim):
    sensors = sensor_suite(**{"gps.dropout.rate_per_s": 0.04, "gps.dropout.duration_s": [8.0, 8.0]})
    rows = _fly(sim, seconds=40.0, sensors=sensors, seed=7)
    e, s = _err(rows)
    out = ~np.isfinite(rows["gps_meas"][..., 0])  # (T, B) rows inside an outage
    out[:400] = False  # the GPS has no first fix yet in the first 0.2 s; look at outages in flight
    flights = [b for b in range(BATCH) if out[:, b].sum() >= 7 * 200]
    assert flights, "no flight had an 8 s outage: pick another seed"
    for b in flights:
        idx = np.flatnonzero(out[:, b])
        start, end = idx[0], idx[0] + np.flatnonzero(np.diff(idx) > 1)[0] if np.any(np.diff(idx) > 1) else idx[-1]
        sh = np.hypot(s[:, b, 0], s[:, b, 1])
        # Without fixes the horizontal σ grows a lot (not strictly monotonically: the barometer's
        # updates and a negative position-velocity covariance in turns can lower it for a while).
        assert sh[end] > 1.5 * sh[start], (sh[start], sh[end])
        assert sh[start:end].argmax() > 0.5 * (end - start)  # its peak is in the outage's second half
        after = min(end + 5 * 200, len(sh) - 1)
        assert sh[after] < sh[end]  # and shrinks again with fixes
    # errors stay inside the filter's own bounds through the outages: |e| ≤ 3σ on 99 % of the rows
    ratio = np.abs(e) / s
    assert (ratio[out] <= 3.0).mean() > 0.99


def test_estimator_config_from_sensors():
    """The filter's noise model is the sensors' nominal one."""
    suite = sensor_suite(**{"imu.accel_noise_sigma_mps2": 0.02, "gps.horizontal_sigma_m": 1.0})
    c = EstimatorConfig.from_cfg({}, suite)
    assert c.accel_sigma_mps2 == 0.02 and c.init_pos_h_sigma_m == 1.0
    gm, w = np.array(c.gps_gm_sigma_m), np.array(c.gps_white_sigma_m)
    np.testing.assert_allclose(gm**2 + w**2, [1.0, 1.0, suite.gps.vertical_sigma_m**2], rtol=1e-6)


@pytest.mark.parametrize("imu_rate_hz, branches", [(200.0, 3), (100.0, 4)])
def test_the_prediction_at_the_physics_rate_takes_no_branch(imu_rate_hz, branches):
    """On a GPU a branch waits for its predicate on the host: with an IMU sample in every physics
    step the prediction runs inline, and only the GNSS and baro updates and the covariance at half
    the IMU rate branch (and the prediction itself when the IMU is slower than the physics)."""
    sensors = sensor_suite(**{"imu.rate_hz": imu_rate_hz})
    cfg = EstimatorConfig.from_cfg({"covariance_rate_hz": imu_rate_hz / 2}, sensors)
    assert cfg.covariance_every == 2
    hf = make_heightfield(np.zeros((8, 8), np.float32), 0.0, 0.0, 10.0, 10.0)
    key = jax.random.PRNGKey(0)
    z3, q = jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0])
    est = jax.eval_shape(lambda: ekf.init(cfg, key, z3, z3, q, z3))
    channels = jax.eval_shape(lambda: suite.init(sensors, key).channels)
    fn = lambda e, ch, i: onboard.step(cfg, sensors, 200.0, hf, e, ch, i)
    assert count_branches(fn, est, channels, jnp.int32(0)) == branches
