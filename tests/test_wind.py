"""Wind: the drag really pushes the MJX body, the Dryden filters have the model's statistics and
spectra, tracking degrades with intensity but stays bounded, and the job records it all."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH, TINY, cfg, run_flights

from rfodg_jax.flights.placement import PlacementConfig, flight_keys, place_flights
from rfodg_jax.physics import rollout
from rfodg_jax.physics import wind as W
from rfodg_jax.sensors import barometer
from rfodg_jax.sensors.truth import Truth

STEADY = W.WindConfig(
    enabled=True,
    speed_mps=(5.0, 5.0),
    direction_deg=(270.0, 270.0),
    gusts_per_min=0.0,
    drag_linear_n_per_mps=0.5,
    drag_quadratic_n_per_mps2=0.0,
)


def test_free_body_in_steady_wind_reaches_wind_speed_with_the_drag_time_constant(sim):
    """Gravity and thrust off: only the drag acts, m dv/dt = −c (v − W), so v = W (1 − e^(−t c/m))."""
    model = sim["model"]
    model = model.replace(
        opt=model.opt.replace(gravity=jnp.zeros(3)), actuator_gear=jnp.zeros_like(model.actuator_gear)
    )
    cfg_ = PlacementConfig(radius_m=(60.0, 60.0), clearance_m=(80.0, 80.0), margin_m=300.0)
    trajs, _ = place_flights(3, np.arange(1), sim["hf"], cfg_)
    trajs = jax.tree_util.tree_map(jnp.asarray, trajs)
    sc = rollout.StepConfig(sensors=sim["sensors"], collision_radius_m=sim["vehicle"].collision_radius_m, wind=STEADY)
    st = rollout.init_flights(model, sim["cp"], sc, trajs, flight_keys(0, [0]))
    d = st.data
    st = dataclasses.replace(st, data=d.replace(qvel=jnp.zeros_like(d.qvel)))
    step = jax.vmap(
        lambda tr, s, i: rollout.flight_step(model, sim["hf"], sim["cp"], sc, tr, s, i)[0], in_axes=(0, 0, None)
    )

    @jax.jit
    def fly(st):
        return jax.lax.scan(lambda s, i: (step(trajs, s, i), s.data.qvel[0, 0:3]), st, jnp.arange(1200))

    _, v = fly(st)
    t = np.arange(1200) * 0.005
    tau = sim["vehicle"].mass_kg / STEADY.drag_linear_n_per_mps
    expect = 5.0 * (1 - np.exp(-t / tau))  # from the west (270°): blowing toward +x (east)
    np.testing.assert_allclose(np.asarray(v[:, 0]), expect, atol=0.02)
    assert np.abs(np.asarray(v[:, 1:])).max() < 1e-3


def _series(wcfg, V, h, dt, n_steps, n_series=128, seed=0):
    sigma, L = W.dryden_scales(wcfg, jnp.float32(h))

    def run(key):
        def body(turb, k):
            out = W.turbulence_out(turb, sigma, L, V)
            return W.turbulence_step(turb, jax.random.normal(k, (5,)), dt, V, L), out

        return jax.lax.scan(body, jnp.zeros(5), jax.random.split(key, n_steps))[1]

    x = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(seed), n_series))
    return np.asarray(x)[:, n_steps // 10 :], np.asarray(sigma), np.asarray(L)  # drop the start-up


def test_dryden_variances_correlation_lengths_and_spectra():
    wcfg = W.WindConfig(enabled=True, turbulence="moderate")
    V, h, dt = 10.0, 50.0, 0.02
    x, sigma, L = _series(wcfg, V, h, dt, 60000)
    T = L / V
    var = x.reshape(-1, 3).var(0)
    np.testing.assert_allclose(var, sigma**2, rtol=0.10)

    def acf(s, lag):
        return float((s[:, :-lag] * s[:, lag:]).mean() / (s * s).mean()) if lag else 1.0

    # u: e-folding at T_u; v, w: R(τ) = σ²(1 − τ/2T) e^(−τ/T), zero at τ = 2T.
    for comp, model in (
        (0, lambda tau: np.exp(-tau / T[0])),
        (1, lambda tau: (1 - tau / (2 * T[1])) * np.exp(-tau / T[1])),
        (2, lambda tau: (1 - tau / (2 * T[2])) * np.exp(-tau / T[2])),
    ):
        s = x[..., comp]
        lags = np.unique(np.round(np.array([0.25, 0.5, 1.0, 1.5]) * T[comp] / dt).astype(int))
        for lag in lags:
            assert abs(acf(s, lag) - model(lag * dt)) < 0.05, (comp, lag * dt, acf(s, lag), model(lag * dt))
        if comp == 0:
            r = np.array([acf(s, k) for k in range(0, int(2 * T[0] / dt), max(1, int(0.02 * T[0] / dt)))])
            tau_e = np.argmax(r < np.exp(-1)) * max(1, int(0.02 * T[0] / dt)) * dt
            assert abs(tau_e - T[0]) < 0.1 * T[0]
        else:
            step_ = max(1, int(0.02 * T[comp] / dt))
            r = np.array([acf(s, k) for k in range(0, int(4 * T[comp] / dt), step_)])
            tau_0 = np.argmax(r < 0) * step_ * dt
            assert abs(tau_0 - 2 * T[comp]) < 0.1 * 2 * T[comp]
    # Spectra: Welch estimates against the model's shape around the corner frequency 1/(2πT), on
    # a faster sweep (V = 40 m/s) so that the corner lies well above the estimate's resolution.
    from scipy.signal import welch

    x, _, L = _series(wcfg, 40.0, h, dt, 60000, n_series=64, seed=1)
    T = L / 40.0
    for comp in range(3):
        f, p = welch(x[..., comp], fs=1 / dt, nperseg=16384, axis=-1)
        p = p.mean(0)
        w = 2 * np.pi * f
        shape = 1 / (1 + (T[0] * w) ** 2) if comp == 0 else (1 + 3 * (T[comp] * w) ** 2) / (1 + (T[comp] * w) ** 2) ** 2
        corner = 1 / (2 * np.pi * T[comp])
        i0 = np.argmin(np.abs(f - corner))
        for fc in np.array([3.0, 10.0]) * corner:
            i = np.argmin(np.abs(f - fc))
            band = slice(max(i - 2, 1), i + 3)  # a few bins, to average the estimate's scatter
            got = p[band].mean() / p[i0 - 1 : i0 + 2].mean()
            want = shape[band].mean() / shape[i0 - 1 : i0 + 2].mean()
            assert abs(got / want - 1) < 0.25, (comp, fc, got, want)


def test_barometer_sees_dynamic_pressure_where_configured():
    from conftest import sensor_config

    c = barometer.BaroConfig.from_cfg(
        sensor_config(**{"baro.noise": False, "baro.dynamic_pressure_coefficient": -0.4}).baro
    )
    t = Truth(
        jnp.array([0.0, 0.0, 900.0]),
        jnp.eye(3),
        jnp.array([3.0, 0.0, 0.0]),
        jnp.zeros(3),
        jnp.zeros(3),
        jnp.zeros(3),
        jnp.array([-5.0, 0.0, 0.0]),
    )
    _, m = barometer.sample(c, barometer.init(c, None), jax.random.PRNGKey(0), t)
    p0 = float(barometer.true_pressure_pa(c, 900.0))
    rho = p0 / (287.053 * (288.15 - 0.0065 * 900.0))
    assert float(m[0]) - p0 == pytest.approx(-0.4 * 0.5 * rho * 8.0**2, rel=1e-3)
    still = dataclasses.replace(t, air_w=None)
    assert float(barometer.sample(c, barometer.init(c, None), jax.random.PRNGKey(0), still)[1][0]) == pytest.approx(p0)


@pytest.mark.slow
def test_tracking_degrades_with_intensity_but_stays_bounded(sim):
    """The same flights in the same mean wind and gusts, with turbulence none / light / moderate:
    the deviation from the calm-air flight (position and attitude) grows with the intensity, and
    at moderate turbulence the flights stay within the documented bound of their references."""
    cfg_ = PlacementConfig(radius_m=(60.0, 100.0), clearance_m=(40.0, 60.0), margin_m=150.0)
    trajs, _ = place_flights(5, np.arange(BATCH), sim["hf"], cfg_)
    calm, _ = run_flights(sim, trajs, 20.0)
    stats = {}
    for level in ("none", "light", "moderate"):
        wc = W.WindConfig(enabled=True, speed_mps=(5.0, 5.0), turbulence=level, gusts_per_min=2.0, profile="log")
        rows, states = run_flights(sim, trajs, 20.0, wind_cfg=wc)
        err = np.linalg.norm(rows["pos_m"] - rows["ref_pos_m"], axis=-1)
        dpos = np.linalg.norm(rows["pos_m"] - calm["pos_m"], axis=-1)
        datt = np.degrees(np.abs(rows["rpy_rad"][..., :2] - calm["rpy_rad"][..., :2]))
        stats[level] = {
            "rms_m": float(np.sqrt((err**2).mean())),
            "max_m": float(err.max()),
            "dev_rms_m": float(np.sqrt((dpos**2).mean())),
            "att_dev_rms_deg": float(np.sqrt((datt**2).mean())),
            "crashed": bool(states.crashed.any()),
        }
        assert np.abs(rows["wind_mps"]).max() > 1.0
    print("wind tracking (20 s, 8 flights, 5 m/s mean wind, 2 gusts/min):", stats)
    for key in ("dev_rms_m", "att_dev_rms_deg"):
        assert stats["none"][key] < stats["light"][key] < stats["moderate"][key], (key, stats)
    # The documented bound (docs/physics.md, Wind): at moderate turbulence flights stay within 3 m of the reference.
    assert stats["moderate"]["max_m"] < 3.0 and not stats["moderate"]["crashed"], stats


def test_windy_job_records_wind_per_flight_and_in_rows(tmp_path, default_region):
    import pyarrow.parquet as pq

    out = tmp_path / "windy"
    from rfodg_jax.job.generate import generate

    generate(cfg(*TINY, "environment=windy", "render.enabled=false", f"output.dir={out}"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["environment"]["wind"]["enabled"] and m["environment"]["wind"]["turbulence"] == "light"
    w0, w1 = m["flights"][0]["wind"], m["flights"][1]["wind"]
    assert 2.0 <= w0["speed_mps"] <= 8.0 and w0["speed_mps"] != w1["speed_mps"]
    t = pq.read_table(out / m["shards"][0]["path"])
    speed = np.hypot(t.column("wind_x").to_numpy(), t.column("wind_y").to_numpy())
    assert speed.max() > 1.0 and np.isfinite(speed).all()
    # Still air by default: the same columns, zero.
    calm = tmp_path / "calm"
    generate(cfg(*TINY, "render.enabled=false", f"output.dir={calm}"))
    mc = json.loads((calm / "manifest.json").read_text())
    tc = pq.read_table(calm / mc["shards"][0]["path"])
    assert not mc["environment"]["wind"]["enabled"] and "wind" not in mc["flights"][0]
    assert np.all(tc.column("wind_x").to_numpy() == 0.0)
