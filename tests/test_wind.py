"""Wind: the Dryden filters have the model's statistics and spectra, gusts are a Poisson process
over the whole flight however long (applied on the device exactly as the manifest records them),
tracking degrades with intensity but stays bounded, and the job records it all. (Drag is no
longer the wind model's: the vehicle's aerodynamics act on v − wind.)"""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH, TINY, cfg, run_flights

from rfodg_jax.core.errors import ConfigError
from rfodg_jax.flights.placement import PlacementConfig, place_flights
from rfodg_jax.physics import wind as W
from rfodg_jax.sensors import barometer
from rfodg_jax.sensors.truth import Truth

# No mean wind and no turbulence: the wind at the vehicle is the gusts alone. 4 gusts/min of
# 2-6 s: a quarter of them overlap another. Every gust test flies these B flights (of different
# seeds), so that the draw, the step and the record compile once.
GUSTS = W.WindConfig(enabled=True, gusts_per_min=4.0, gust_duration_s=(2.0, 6.0))
B, SEG = 256, 600  # flights, steps per _segment call


def _keys(seed=0):
    return jax.random.split(jax.random.PRNGKey(seed), B)


@functools.partial(jax.jit, static_argnames=("wcfg",))
def _draw(wcfg, keys):
    return jax.vmap(lambda k: W.draw(wcfg, k))(keys)


@functools.partial(jax.jit, static_argnames=("wcfg",))
def _segment(wcfg, states, first_step, dt):
    """SEG steps of dt of the flights' wind (still, 50 m above flat ground) from first_step:
    (states, (wind (B, SEG, 3), the gust window after every step))."""
    p, v, ground = jnp.array([0.0, 0.0, 50.0]), jnp.zeros(3), jnp.float32(0.0)

    def one(st):
        def body(st, i):
            st, w = W.step(wcfg, st, i, dt, i.astype(jnp.float32) * dt, p, v, ground)
            return st, (w, st.gusts)

        return jax.lax.scan(body, st, first_step + jnp.arange(SEG, dtype=jnp.int32))

    return jax.vmap(one)(states)


def _fly(states, seconds, dt, start_s=0.0, flights=None):
    """Fly the GUSTS wind from start_s for `seconds` (a multiple of SEG · dt): (states, wind
    along time (B, n, 3), and the windows along time of the `flights` listed)."""
    n, k0 = round(seconds / dt / SEG), round(start_s / dt)
    assert n * SEG * dt == pytest.approx(seconds) and k0 * dt == pytest.approx(start_s)
    winds, windows = [], []
    for k in range(n):
        states, (w, g) = _segment(GUSTS, states, jnp.int32(k0 + k * SEG), jnp.float32(dt))
        winds.append(np.asarray(w))
        if flights is not None:
            windows.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[flights], g))
    cat = lambda *x: np.concatenate(x, axis=1)
    return states, np.concatenate(winds, axis=1), (jax.tree_util.tree_map(cat, *windows) if windows else None)


def _one(tree, j):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[j], tree)


def _count_before(g, t_s):
    """Onsets before t_s the device has reached: every gust drawn, less those still to come."""
    return np.asarray(g.next_n) - (np.asarray(g.gust_t0_s) >= t_s).sum(-1)


def _series(wcfg, V, h, dt, n_steps, n_series=128, seed=0):
    sigma, L = W.dryden_scales(wcfg, jnp.float32(h))

    def run(key):
        def body(turb, k):
            out = W.turbulence_out(turb, sigma, L, V)
            return W.turbulence_step(turb, jax.random.normal(k, (5,)), dt, V, L), out

        return jax.lax.scan(body, jnp.zeros(5), jax.random.split(key, n_steps))[1]

    x = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(seed), n_series))
    return np.asarray(x)[:, n_steps // 10 :], np.asarray(sigma), np.asarray(L)  # drop the start-up


@pytest.mark.slow  # CI budget: a compile of its own (runs with pytest -m slow)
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
    calm, _ = run_flights(sim, trajs, 12.0)
    stats = {}
    for level in ("none", "light", "moderate"):
        wc = W.WindConfig(enabled=True, speed_mps=(5.0, 5.0), turbulence=level, gusts_per_min=2.0, profile="log")
        rows, states = run_flights(sim, trajs, 12.0, wind_cfg=wc)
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
    print("wind tracking (12 s, 8 flights, 5 m/s mean wind, 2 gusts/min):", stats)
    for key in ("dev_rms_m", "att_dev_rms_deg"):
        assert stats["none"][key] < stats["light"][key] < stats["moderate"][key], (key, stats)
    # The documented bound (docs/physics.md, Wind): at moderate turbulence flights stay within 3 m of the reference.
    assert stats["moderate"]["max_m"] < 3.0 and not stats["moderate"]["crashed"], stats


# slow set: its own compile (windy step); the wind model is tested without a job above
@pytest.mark.slow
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


def test_gust_onsets_are_poisson_over_an_hour_and_keep_coming_at_the_end():
    """256 flights of 3600 s (the old model stopped after 16 gusts): onset counts have mean ≈
    variance ≈ rate · T, the last 10 minutes hold their share, the gusts really blow there, and
    the device's count is the manifest's."""
    dt, T1, T = 1.0, 3000.0, 3600.0
    st0 = _draw(GUSTS, _keys())
    assert st0.gusts.gust_t0_s.shape == (B, W.gust_slots(GUSTS))
    st1, _, _ = _fly(st0, T1, dt)
    st2, wind, _ = _fly(st1, T - T1, dt, start_s=T1)
    n1, n = _count_before(st1.gusts, T1), _count_before(st2.gusts, T)
    lam = GUSTS.gusts_per_min / 60.0
    assert abs(n.mean() - lam * T) < 4 * np.sqrt(lam * T / B), n.mean()
    assert 0.6 < n.var(ddof=1) / n.mean() < 1.4, (n.mean(), n.var(ddof=1))  # the ratio's sd ≈ 0.09
    assert n.min() > 16
    last = n - n1
    assert abs(last.sum() - lam * (T - T1) * B) < 4 * np.sqrt(lam * (T - T1) * B), last.sum()
    assert (last > 0).all()
    # The fraction of time some gust blows in the last 10 minutes: 1 − exp(−rate · E[T_g]).
    on = (np.linalg.norm(wind, axis=-1) > 0).mean()
    want = 1 - np.exp(-lam * np.mean(GUSTS.gust_duration_s))
    assert abs(on / want - 1) < 0.1, (on, want)
    for j in range(0, B, 8):  # the manifest lists exactly the onsets the device reached
        assert len(W.record(_one(st0.params, j), T)["gusts"]) == n[j]


def test_gust_gaps_are_exponential_and_parameters_in_range():
    from scipy import stats

    params = _draw(GUSTS, _keys(seed=3)).params
    tabs = [W.gust_table(_one(params, j), 1800.0) for j in range(32)]
    t0 = [t["onset_s"].astype(np.float64) for t in tabs]
    gaps = np.concatenate([np.diff(x, prepend=0.0) for x in t0])
    ln, amp, d = (np.concatenate([t[k] for t in tabs]) for k in ("duration_s", "amplitude_mps", "direction"))
    mean_gap = 60.0 / GUSTS.gusts_per_min
    assert gaps.size > 3000 and (gaps >= 0).all()
    assert abs(gaps.mean() - mean_gap) < 4 * mean_gap / np.sqrt(gaps.size), gaps.mean()
    assert abs(gaps.std() - mean_gap) < 0.1 * mean_gap, gaps.std()
    assert stats.kstest(gaps, "expon", args=(0, mean_gap)).pvalue > 1e-3
    # Consecutive gaps are uncorrelated (a renewal process with exponential gaps is Poisson).
    pairs = np.concatenate([np.stack([np.diff(x)[:-1], np.diff(x)[1:]], 1) for x in t0])
    assert abs(np.corrcoef(pairs.T)[0, 1]) < 4 / np.sqrt(len(pairs))
    assert stats.kstest((ln - 2.0) / 4.0, "uniform").pvalue > 1e-3
    assert stats.kstest((amp - 2.0) / 3.0, "uniform").pvalue > 1e-3
    assert ((amp >= 2.0) & (amp <= 5.0)).all() and ((ln >= 2.0) & (ln <= 6.0)).all()
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    el, az = np.arcsin(d[..., 2]), np.arctan2(d[..., 0], d[..., 1]) % (2 * np.pi)
    assert np.abs(el).max() <= 0.35 + 1e-6 and np.abs(el).max() > 0.34
    assert stats.kstest(az / (2 * np.pi), "uniform").pvalue > 1e-3


def _rows(g, j):
    """(…, 6) rows (onset, length, amplitude, direction) of flight j's gust window(s)."""
    x = [np.asarray(a)[j] for a in (g.gust_t0_s, g.gust_len_s, g.gust_amp_mps, g.gust_dir)]
    return np.concatenate([a.reshape(-1, 1) for a in x[:3]] + [x[3].reshape(-1, 3)], axis=1)


def test_record_lists_exactly_the_gusts_the_device_applied():
    """Every gust that ever entered a flight's window is one of the record's, bit for bit, and
    the wind the device stepped is the sum of the recorded 1 − cos pulses, rebuilt here in NumPy
    from the record alone — overlapping gusts included, and past record's first chunk of gusts."""
    dt, T, flights = 0.5, 1200.0, [0, 1, 2, 3]
    st0 = _draw(GUSTS, _keys(seed=7))
    _, wind, win = _fly(st0, T, dt, flights=flights)
    t = np.arange(round(T / dt), dtype=np.int32).astype(np.float32) * np.float32(dt)
    most_at_once, most_gusts = 0, 0
    for i, j in enumerate(flights):
        p = _one(st0.params, j)
        tab, rec = W.gust_table(p, T), W.record(p, T)["gusts"]
        assert [g["onset_s"] for g in rec] == tab["onset_s"].tolist()
        held = np.unique(np.concatenate([_rows(st0.gusts, j), _rows(win, i)]).view(np.uint32), axis=0)
        held = held.view(np.float32)
        held = held[held[:, 0] < T]
        want = np.concatenate(
            [np.stack([tab["onset_s"], tab["duration_s"], tab["amplitude_mps"]], 1), tab["direction"]], 1
        )
        np.testing.assert_array_equal(held[np.argsort(held[:, 0])], want)
        t0, ln, amp = (np.array([g[k] for g in rec]) for k in ("onset_s", "duration_s", "amplitude_mps"))
        d = np.array([g["direction"] for g in rec])
        s = (t[:, None].astype(np.float64) - t0) / ln
        on = (s >= 0) & (s <= 1)
        mag = np.where(on, 0.5 * amp * (1 - np.cos(2 * np.pi * s)), 0.0)
        np.testing.assert_allclose(wind[j], mag @ d, atol=1e-4)
        most_at_once, most_gusts = max(most_at_once, int(on.sum(1).max())), max(most_gusts, len(rec))
    assert most_at_once >= 3 and most_gusts > 64  # overlaps, and past record's first chunk


def test_the_gust_sequence_depends_on_the_key_not_the_duration():
    st0 = _draw(GUSTS, _keys(seed=11))
    p = _one(st0.params, 0)
    short, long = W.gust_table(p, 600.0), W.gust_table(p, 7200.0)
    n = len(short["onset_s"])
    assert 0 < n < len(long["onset_s"])
    for k in short:
        np.testing.assert_array_equal(short[k], long[k][:n])
    assert W.record(p, 600.0)["gusts"] == W.record(p, 7200.0)["gusts"][:n]
    # Drawn again from the same key: the same sequence; from another flight's key: another.
    again = W.gust_table(_one(_draw(GUSTS, _keys(seed=11)).params, 0), 7200.0)
    for k in long:
        np.testing.assert_array_equal(again[k], long[k])
    assert not np.array_equal(W.gust_table(_one(st0.params, 1), 7200.0)["onset_s"][:10], long["onset_s"][:10])
    # The device's first window is the sequence's start; 600 s in, it has reached the short record.
    np.testing.assert_array_equal(np.asarray(st0.gusts.gust_t0_s)[0], long["onset_s"][: W.gust_slots(GUSTS)])
    st, _, _ = _fly(st0, 600.0, 1.0)
    assert _count_before(st.gusts, 600.0)[0] == n


@jax.jit
def _calm_wind(key, t_s):
    calm = W.WindConfig(enabled=True, speed_mps=(3.0, 3.0), gusts_per_min=0.0)
    st = W.draw(calm, key)
    return st.params, jax.vmap(
        lambda t: W.step(calm, st, 0, 0.005, t, jnp.array([0.0, 0.0, 50.0]), jnp.zeros(3), 0.0)[1]
    )(t_s)


def test_gust_window_config_no_gusts_and_no_drag_in_the_wind_model():
    assert W.gust_slots(W.WindConfig(enabled=True, gusts_per_min=0.0)) == 1
    assert W.gust_slots(W.WindConfig(enabled=True, gusts_per_min=1.0)) == 8 < W.gust_slots(GUSTS)
    with pytest.raises(ConfigError, match="overlap"):
        W.WindConfig.from_cfg({"enabled": True, "gusts_per_min": 6000.0, "gust_duration_s": [5.0, 10.0]})
    # The drag keys are the vehicle's now: not read, not in the config or its manifest.
    c = W.WindConfig.from_cfg({"enabled": True, "gusts_per_min": 2.0, "drag_linear_n_per_mps": 0.5})
    assert c.gusts_per_min == 2.0 and not hasattr(c, "drag_linear_n_per_mps") and not hasattr(W, "drag_force_w")
    assert "drag" not in json.dumps(c.manifest())
    # Without gusts: the mean wind alone, an empty record.
    p, w = _calm_wind(jax.random.PRNGKey(0), jnp.array([0.0, 100.0, 3000.0]))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(w), axis=-1), 3.0, rtol=1e-5)
    assert (np.asarray(w)[:, 2] == 0).all()
    assert W.record(jax.tree_util.tree_map(np.asarray, p), 3600.0)["gusts"] == []
