"""Wind acting on every flight: a mean wind with an optional height profile, Dryden turbulence
(MIL-F-8785C low-altitude forms) and discrete 1 − cos gusts. The wind model only says what the air
does; the vehicle's aerodynamics (``physics/aerodynamics.py``) turn the air-relative velocity
v − wind into forces.

Written for one flight (vmap for many), reproducible from the flight's key. Conventions:

* ``direction_deg`` is where the wind blows *from*, clockwise from north (meteorological); the wind
  vector (world, m/s) points the other way.
* Mean wind at height above ground h: ``constant``; ``log``: W · ln(h/z0) / ln(h_ref/z0);
  ``power``: W · (h/h_ref)^α.
* Turbulence in the mean-wind frame (u along the wind, v across it, w up) at height h (ft below):
  L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2, σ_w = 0.1 W20,
  σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4, with W20 the wind at 20 ft of the intensity preset
  (light 15 kt, moderate 30 kt, severe 45 kt). Frozen turbulence is swept past the vehicle at
  V = |air-relative velocity| (at least 1 m/s), so the time constants are T = L / V.
  u: first order, Φ_u ∝ 1/(1 + (T ω)²) — an exact AR(1) step, R_u(τ) = σ_u² e^(−τ/T_u).
  v, w: Φ ∝ (1 + 3 (T ω)²)/(1 + (T ω)²)², realised as √3/(1 + T s) + (1 − √3)/(1 + T s)² on white
  noise, R(τ) = σ² (1 − τ / (2T)) e^(−τ/T).
* Gusts: a Poisson process of onsets at ``gusts_per_min`` over the whole flight, however long:
  gust n (n = 0, 1, …) starts at t0_n = t0_(n−1) + Exp(rate) (t0_(−1) = 0) and blows
  A/2 · (1 − cos(2π (t − t0)/T_g)) for t0 ≤ t ≤ t0 + T_g along a drawn direction (any azimuth,
  ±20° from horizontal); its gap, T_g, A and direction come from five uniforms of its own key
  ``fold_in(gust_key, n)``, so the sequence depends on the flight's key only, not on
  its duration, and :func:`record` rebuilds it exactly.

  On the device a flight holds a window of K gusts (:func:`gust_slots`, static): the ones blowing
  now and the next ones to come. Each step retires one gust that has ended (if any) and draws the
  next gust into its slot, so the window always reaches ahead. Limits: a gust is applied in full
  only if, at its onset, fewer than K earlier gusts are still blowing (K is chosen from the config
  so that this fails with probability < 1e-12 per gust: P(Poisson(rate · max T_g) ≥ K)); and at
  most one gust is retired per physics step, so gusts must be much longer, and their mean gap much
  longer, than a physics step.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import boolean, choice, read_number, read_range
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.math3d import fnorm, fsum
from rfodg_jax.core.pytree import pytree_dataclass

FT = 0.3048
KT = 0.514444
W20_MPS = {"none": 0.0, "light": 15 * KT, "moderate": 30 * KT, "severe": 45 * KT}
PROFILES = ("constant", "log", "power")
GUST_ELEVATION_RAD = 0.35  # ±20° from horizontal
GUST_MISS_P = 1e-12  # per gust: the chance that more than the window's K gusts would overlap
MIN_GUST_SLOTS, MAX_GUST_SLOTS = 4, 1024
_CHUNK = 64  # gusts per call when record rebuilds a flight's sequence
_SQ3 = math.sqrt(3.0)


@dataclasses.dataclass(frozen=True)
class WindConfig:
    enabled: bool = False
    speed_mps: tuple = (0.0, 0.0)  # mean wind at reference_height_m, drawn per flight
    direction_deg: tuple = (0.0, 360.0)  # from, clockwise from north
    profile: str = "constant"
    reference_height_m: float = 10.0
    roughness_m: float = 0.03  # z0 of the log profile (open terrain)
    power_exponent: float = 0.14
    turbulence: str = "none"  # none | light | moderate | severe
    turbulence_scale: tuple = (1.0, 1.0)  # σ multiplier drawn per flight
    gusts_per_min: float = 0.0
    gust_amplitude_mps: tuple = (2.0, 5.0)
    gust_duration_s: tuple = (2.0, 6.0)

    @classmethod
    def from_cfg(cls, c) -> WindConfig:
        if c is None:
            return cls()
        # every value is checked, even with the wind off (which flies still air: the defaults)
        enabled = boolean(c.get("enabled", False), "environment.wind.enabled")

        def rng(name, lo_ok=0.0):
            return read_range(c, name, getattr(cls, name), "environment.wind", lo_ok, strict=False)

        def num(name, positive=False):
            return read_number(c, name, getattr(cls, name), "environment.wind", positive)

        prof = choice(c.get("profile", "constant"), "environment.wind.profile", PROFILES)
        turb = choice(c.get("turbulence", "none"), "environment.wind.turbulence", W20_MPS)
        out = cls(
            True,
            rng("speed_mps"),
            rng("direction_deg", -720.0),
            prof,
            num("reference_height_m", True),
            num("roughness_m", True),
            num("power_exponent"),
            turb,
            rng("turbulence_scale"),
            num("gusts_per_min"),
            rng("gust_amplitude_mps"),
            rng("gust_duration_s", 1e-3),
        )
        gust_slots(out)  # a clear error now for gusts that overlap beyond the window
        return out if enabled else cls()

    def manifest(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(
            {
                "direction_convention": "from, clockwise from north",
                "turbulence_model": "Dryden, MIL-F-8785C low altitude",
                "w20_mps": W20_MPS[self.turbulence],
            }
        )
        return d


def _poisson_tail(m: float, k: int) -> float:
    """P(N ≥ k) for N ~ Poisson(m), summed term by term in log space (no cancellation)."""
    total, i, log_m = 0.0, k, math.log(m)
    while True:
        term = math.exp(-m + i * log_m - math.lgamma(i + 1))
        total += term
        if i > m and term <= total * 1e-17:
            return total
        i += 1


def gust_slots(cfg: WindConfig) -> int:
    """K, the gusts a flight's window holds: the smallest K ≥ 4 with P(Poisson(rate · max T_g) ≥ K)
    < GUST_MISS_P (8 for the defaults at one gust a minute); 1 (an empty slot) without gusts."""
    rate_per_s = cfg.gusts_per_min / 60.0
    if rate_per_s <= 0:
        return 1
    m = rate_per_s * cfg.gust_duration_s[1]
    k = MIN_GUST_SLOTS
    while _poisson_tail(m, k) >= GUST_MISS_P:
        k += 1
        if k > MAX_GUST_SLOTS:
            raise ConfigError(
                f"environment.wind: {cfg.gusts_per_min} gusts/min of up to {cfg.gust_duration_s[1]} s overlap "
                f"more than {MAX_GUST_SLOTS} at a time; lower gusts_per_min or gust_duration_s"
            )
    return k


@pytree_dataclass
class WindParams:
    """One flight's drawn values: the mean wind, the turbulence scale and the key of its gusts
    (with the config they are drawn under, static), from which :func:`record` rebuilds them."""

    speed_mps: jnp.ndarray
    from_rad: jnp.ndarray
    turbulence_scale: jnp.ndarray
    gust_key: jnp.ndarray  # gust n: fold_in(gust_key, n)
    cfg: WindConfig = dataclasses.field(default=WindConfig(), metadata={"static": True})


@pytree_dataclass
class GustWindow:
    """The K gusts a flight holds (blowing now or still to come; an ended one until it is
    replaced), in no particular order, and where the sequence goes on."""

    gust_t0_s: jnp.ndarray  # (K,) onsets
    gust_len_s: jnp.ndarray  # (K,)
    gust_amp_mps: jnp.ndarray  # (K,)
    gust_dir: jnp.ndarray  # (K, 3) unit
    next_n: jnp.ndarray  # int32: the index of the next gust to draw
    last_t0_s: jnp.ndarray  # float32: the onset of gust next_n − 1 (0 before any)


@pytree_dataclass
class WindState:
    params: WindParams
    gusts: GustWindow
    turb: jnp.ndarray  # (5,) filter states: u, v1, v2, w1, w2 (unit-less, scaled at output)
    key: jnp.ndarray


def _scale(u, lohi):
    return jnp.float32(lohi[0]) + jnp.float32(lohi[1] - lohi[0]) * u


def draw_gust(cfg: WindConfig, gust_key, n, t_prev_s):
    """Gust n, following the onset t_prev_s of gust n − 1: (onset, length, amplitude, direction),
    from five uniforms of ``fold_in(gust_key, n)``: the exponential gap −ln(1 − u₀)/rate, the length,
    the amplitude, the azimuth and the elevation. The one function every consumer uses (the device's
    window, :func:`record`), so all agree bit for bit."""
    u = jax.random.uniform(jax.random.fold_in(gust_key, n), (5,), jnp.float32)
    gap = -jnp.log1p(-u[0]) / jnp.float32(cfg.gusts_per_min / 60.0)
    az = _scale(u[3], (0.0, 2 * math.pi))
    el = _scale(u[4], (-GUST_ELEVATION_RAD, GUST_ELEVATION_RAD))
    d = jnp.stack([jnp.cos(el) * jnp.sin(az), jnp.cos(el) * jnp.cos(az), jnp.sin(el)])
    return t_prev_s + gap, _scale(u[1], cfg.gust_duration_s), _scale(u[2], cfg.gust_amplitude_mps), d


def gust_run(cfg: WindConfig, gust_key, first, t_prev_s, count: int):
    """Gusts first … first + count − 1 (after the onset t_prev_s of gust first − 1), as a scan over
    the index: (onsets (count,), lengths, amplitudes, directions (count, 3))."""

    def body(t_prev, n):
        g = draw_gust(cfg, gust_key, n, t_prev)
        return g[0], g

    first = jnp.asarray(first, jnp.int32)
    _, g = jax.lax.scan(body, jnp.asarray(t_prev_s, jnp.float32), first + jnp.arange(count, dtype=jnp.int32))
    return g


@functools.partial(jax.jit, static_argnames=("cfg", "count"))
def _gust_chunk(cfg, gust_key, first, t_prev_s, count):
    return gust_run(cfg, gust_key, first, t_prev_s, count)


def _first_window(cfg: WindConfig, gust_key) -> GustWindow:
    K = gust_slots(cfg)
    if cfg.gusts_per_min <= 0:  # one empty slot, never on
        inf = jnp.full((1,), jnp.inf, jnp.float32)
        return GustWindow(
            inf, jnp.ones(1, jnp.float32), jnp.zeros(1, jnp.float32), jnp.zeros((1, 3)), jnp.int32(0), inf[0]
        )
    t0, ln, amp, d = gust_run(cfg, gust_key, 0, 0.0, K)
    return GustWindow(t0, ln, amp, d, jnp.int32(K), t0[-1])


def draw(cfg: WindConfig, key) -> WindState:
    ks = jax.random.split(key, 8)  # 0-2: mean wind and turbulence scale, 3: the gust key (4-7 unused)
    u = lambda k, lohi: jax.random.uniform(k, (), jnp.float32, lohi[0], lohi[1])
    p = WindParams(
        u(ks[0], cfg.speed_mps),
        jnp.deg2rad(u(ks[1], cfg.direction_deg)),
        u(ks[2], cfg.turbulence_scale),
        ks[3],
        cfg,
    )
    return WindState(
        p,
        _first_window(cfg, ks[3]),
        _stationary(cfg, p, jax.random.fold_in(key, 0x5747)),
        jax.random.fold_in(key, 0x70B),
    )


def _stationary(cfg: WindConfig, p: WindParams, key):
    """Filter states drawn from their stationary distribution (for the time constants at 50 m
    above ground in the mean wind), so a flight starts in developed turbulence, not in calm air.
    For x1' = (n − x1)/T, x2' = (x1 − x2)/T: Var x1 = 1/2T, Cov = Var x2 = 1/4T."""
    if cfg.turbulence == "none":
        return jnp.zeros(5, jnp.float32)
    _, L = dryden_scales(cfg, jnp.float32(50.0))
    T = L / jnp.maximum(p.speed_mps, 1.0)
    z = jax.random.normal(key, (5,))
    x1v, x1w = z[1] / jnp.sqrt(2 * T[1]), z[3] / jnp.sqrt(2 * T[2])
    x2v = 0.5 * x1v + z[2] / jnp.sqrt(8 * T[1])
    x2w = 0.5 * x1w + z[4] / jnp.sqrt(8 * T[2])
    return jnp.stack([z[0], x1v, x2v, x1w, x2w]).astype(jnp.float32)


def _axes(p: WindParams):
    """Unit vectors (world) along the wind (where it blows to), across it, and up."""
    to = p.from_rad + jnp.pi
    along = jnp.stack([jnp.sin(to), jnp.cos(to), 0.0])
    across = jnp.stack([-jnp.cos(to), jnp.sin(to), 0.0])
    return along, across, jnp.array([0.0, 0.0, 1.0])


def mean_wind_w(cfg: WindConfig, p: WindParams, agl_m):
    h = jnp.maximum(agl_m, cfg.roughness_m * 1.5)
    if cfg.profile == "log":
        f = jnp.log(h / cfg.roughness_m) / math.log(cfg.reference_height_m / cfg.roughness_m)
    elif cfg.profile == "power":
        f = (h / cfg.reference_height_m) ** cfg.power_exponent
    else:
        f = 1.0
    return p.speed_mps * f * _axes(p)[0]


def dryden_scales(cfg: WindConfig, agl_m):
    """(σ_u, σ_v, σ_w) m/s and (L_u, L_v, L_w) m at height agl_m (clamped to 10–1000 ft)."""
    h = jnp.clip(agl_m / FT, 10.0, 1000.0)
    base = 0.177 + 0.000823 * h
    sw = 0.1 * W20_MPS[cfg.turbulence]
    su = sw / base**0.4
    lu = h / base**1.2 * FT
    return jnp.stack([su, su, sw]), jnp.stack([lu, lu, h * FT])


def turbulence_step(turb, eta, dt_s, airspeed_mps, L_m):
    """Advance the unit-variance filter states by dt_s with standard normal eta (5,)."""
    T = L_m / jnp.maximum(airspeed_mps, 1.0)  # (3,) time constants
    a_u = jnp.exp(-dt_s / T[0])
    u = a_u * turb[0] + jnp.sqrt(1.0 - a_u**2) * eta[0]

    def second(x1, x2, T, e):  # white noise (unit intensity) through two first-order lags, Euler
        x1n = x1 + dt_s / T * (-x1) + jnp.sqrt(dt_s) / T * e
        x2n = x2 + dt_s / T * (x1 - x2)
        return x1n, x2n

    v1, v2 = second(turb[1], turb[2], T[1], eta[1])
    w1, w2 = second(turb[3], turb[4], T[2], eta[3])
    return jnp.stack([u, v1, v2, w1, w2])


def turbulence_out(turb, sigma, L_m, airspeed_mps):
    """(u, v, w) m/s of the filter states: the v, w outputs scaled to variance σ² (their filter's
    variance is 1/T for unit-intensity input)."""
    T = L_m / jnp.maximum(airspeed_mps, 1.0)
    v = jnp.sqrt(T[1]) * (_SQ3 * turb[1] + (1 - _SQ3) * turb[2])
    w = jnp.sqrt(T[2]) * (_SQ3 * turb[3] + (1 - _SQ3) * turb[4])
    return sigma * jnp.stack([turb[0], v, w])


def gust_w(g, t_s):
    """The gusts' wind (world, m/s) at t_s: the sum of the 1 − cos pulses of g's gusts (any object
    with ``gust_t0_s``, ``gust_len_s``, ``gust_amp_mps`` (K,) and ``gust_dir`` (K, 3))."""
    s = (t_s - g.gust_t0_s) / g.gust_len_s
    on = (s >= 0.0) & (s <= 1.0)
    mag = jnp.where(on, 0.5 * g.gust_amp_mps * (1.0 - jnp.cos(2 * jnp.pi * s)), 0.0)
    return fsum(mag[:, None] * g.gust_dir, 0)


def advance_gusts(cfg: WindConfig, p: WindParams, g: GustWindow, t_s) -> GustWindow:
    """After the wind at t_s: retire one gust that has ended by t_s (the first such slot) and draw
    the next gust of the sequence into its slot. Branch-free (selects), static shapes."""
    if cfg.gusts_per_min <= 0:
        return g
    ended = (t_s - g.gust_t0_s) / g.gust_len_s > 1.0  # the same s as gust_w: off from t_s on
    slot = jnp.argmax(ended)
    put = ended[slot]
    sel = (jnp.arange(g.gust_t0_s.shape[0]) == slot) & put
    t0, ln, amp, d = draw_gust(cfg, p.gust_key, g.next_n, g.last_t0_s)
    return GustWindow(
        jnp.where(sel, t0, g.gust_t0_s),
        jnp.where(sel, ln, g.gust_len_s),
        jnp.where(sel, amp, g.gust_amp_mps),
        jnp.where(sel[:, None], d, g.gust_dir),
        g.next_n + put.astype(jnp.int32),
        jnp.where(put, t0, g.last_t0_s),
    )


def step(cfg: WindConfig, st: WindState, step_index, dt_s, t_s, p_w, v_w, ground_m):
    """(state after the step, wind vector at the vehicle at t_s, world m/s)."""
    agl = p_w[2] - ground_m
    mean = mean_wind_w(cfg, st.params, agl)
    wind = mean + gust_w(st.gusts, t_s)
    turb = st.turb
    if cfg.turbulence != "none":
        sigma, L = dryden_scales(cfg, agl)
        sigma = sigma * st.params.turbulence_scale
        V = fnorm(v_w - mean)
        along, across, up = _axes(st.params)
        uvw = turbulence_out(turb, sigma, L, V)
        wind = wind + uvw[0] * along + uvw[1] * across + uvw[2] * up
        eta = jax.random.normal(jax.random.fold_in(st.key, step_index), (5,))
        turb = turbulence_step(turb, eta, dt_s, V, L)
    return WindState(st.params, advance_gusts(cfg, st.params, st.gusts, t_s), turb, st.key), wind


def gust_table(p: WindParams, until_s: float) -> dict:
    """Every gust of one flight (host arrays of p, unbatched) with onset < until_s, in order:
    ``onset_s``, ``duration_s``, ``amplitude_mps`` (n,) and ``direction`` (n, 3), float32 — the
    values the device draws, bit for bit (the same :func:`draw_gust`, a scan over the index)."""
    import numpy as np

    cfg = p.cfg
    out = {"onset_s": [], "duration_s": [], "amplitude_mps": [], "direction": []}
    if cfg.gusts_per_min > 0:
        until_s = float(until_s)
        if not math.isfinite(until_s):
            raise ValueError(f"gust_table needs a finite end time, got {until_s}")
        first, t_prev = 0, np.float32(0.0)
        while True:
            g = [np.asarray(x) for x in _gust_chunk(cfg, p.gust_key, np.int32(first), t_prev, _CHUNK)]
            for name, x in zip(out, g):
                out[name].append(x)
            if g[0][-1] >= until_s:
                break
            first, t_prev = first + _CHUNK, g[0][-1]
    out = {
        k: np.concatenate(v) if v else np.zeros((0, 3) if k == "direction" else 0, np.float32) for k, v in out.items()
    }
    keep = out["onset_s"] < until_s
    return {k: v[keep] for k, v in out.items()}


def record(p: WindParams, duration_s: float) -> dict:
    """The drawn values of one flight (host floats) for the manifest: every gust with onset
    < duration_s."""
    import numpy as np

    g = gust_table(p, duration_s)
    return {
        "speed_mps": float(p.speed_mps),
        "direction_from_deg": float(np.degrees(p.from_rad)) % 360.0,
        "turbulence_scale": float(p.turbulence_scale),
        "gusts": [
            {"onset_s": float(a), "duration_s": float(b), "amplitude_mps": float(c), "direction": [float(x) for x in d]}
            for a, b, c, d in zip(g["onset_s"], g["duration_s"], g["amplitude_mps"], g["direction"])
        ],
    }
