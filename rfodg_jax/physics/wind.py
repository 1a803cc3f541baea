"""Wind acting on every flight: a mean wind with an optional height profile, Dryden turbulence
(MIL-F-8785C low-altitude forms) and discrete 1 − cos gusts; and the aerodynamic drag the
air-relative velocity puts on the airframe (applied as an MJX force, so the controller really has
to fight it).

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
* Gusts: Poisson onsets (``gusts_per_min``), each A/2 · (1 − cos(2π (t − t0)/T_g)) for t0 ≤ t ≤ t0 + T_g
  along a drawn direction (any azimuth, ±20° from horizontal).
* Drag (world frame): F = −(c_lin + c_quad |v_rel|) v_rel with v_rel = v − wind.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import read_number, read_range
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.pytree import pytree_dataclass

FT = 0.3048
KT = 0.514444
W20_MPS = {"none": 0.0, "light": 15 * KT, "moderate": 30 * KT, "severe": 45 * KT}
PROFILES = ("constant", "log", "power")
N_GUSTS = 16  # gusts drawn per flight (enough for the rate × duration of any sensible setting)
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
    drag_linear_n_per_mps: float = 0.25
    drag_quadratic_n_per_mps2: float = 0.03

    @classmethod
    def from_cfg(cls, c) -> WindConfig:
        if c is None or not bool(c.get("enabled", False)):
            return cls()

        def rng(name, lo_ok=0.0):
            return read_range(c, name, getattr(cls, name), "environment.wind", lo_ok, strict=False)

        def num(name, positive=False):
            return read_number(c, name, getattr(cls, name), "environment.wind", positive)

        prof, turb = str(c.get("profile", "constant")), str(c.get("turbulence", "none"))
        if prof not in PROFILES:
            raise ConfigError(f"environment.wind.profile must be one of {PROFILES}, got {prof!r}")
        if turb not in W20_MPS:
            raise ConfigError(f"environment.wind.turbulence must be one of {tuple(W20_MPS)}, got {turb!r}")
        return cls(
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
            num("drag_linear_n_per_mps"),
            num("drag_quadratic_n_per_mps2"),
        )

    def manifest(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(
            {
                "direction_convention": "from, clockwise from north",
                "turbulence_model": "Dryden, MIL-F-8785C low altitude",
                "w20_mps": W20_MPS[self.turbulence],
                "drag": "F = -(c_lin + c_quad |v_rel|) v_rel, world frame, at the CoM",
            }
        )
        return d


@pytree_dataclass
class WindParams:
    """One flight's drawn values."""

    speed_mps: jnp.ndarray
    from_rad: jnp.ndarray
    turbulence_scale: jnp.ndarray
    gust_t0_s: jnp.ndarray  # (N_GUSTS,)
    gust_len_s: jnp.ndarray
    gust_amp_mps: jnp.ndarray
    gust_dir: jnp.ndarray  # (N_GUSTS, 3) unit


@pytree_dataclass
class WindState:
    params: WindParams
    turb: jnp.ndarray  # (5,) filter states: u, v1, v2, w1, w2 (unit-less, scaled at output)
    key: jnp.ndarray


def draw(cfg: WindConfig, key) -> WindState:
    ks = jax.random.split(key, 8)
    u = lambda k, lohi, shape=(): jax.random.uniform(k, shape, jnp.float32, lohi[0], lohi[1])
    rate_per_s = cfg.gusts_per_min / 60.0
    if rate_per_s > 0:
        gaps = jax.random.exponential(ks[3], (N_GUSTS,), jnp.float32) / rate_per_s
        t0 = jnp.cumsum(gaps)
    else:
        t0 = jnp.full((N_GUSTS,), jnp.inf, jnp.float32)
    az = jax.random.uniform(ks[6], (N_GUSTS,), jnp.float32, 0.0, 2 * jnp.pi)
    el = jax.random.uniform(ks[7], (N_GUSTS,), jnp.float32, -0.35, 0.35)
    gdir = jnp.stack([jnp.cos(el) * jnp.sin(az), jnp.cos(el) * jnp.cos(az), jnp.sin(el)], -1)
    p = WindParams(
        u(ks[0], cfg.speed_mps),
        jnp.deg2rad(u(ks[1], cfg.direction_deg)),
        u(ks[2], cfg.turbulence_scale),
        t0,
        u(ks[4], cfg.gust_duration_s, (N_GUSTS,)),
        u(ks[5], cfg.gust_amplitude_mps, (N_GUSTS,)),
        gdir,
    )
    return WindState(p, _stationary(cfg, p, jax.random.fold_in(key, 0x5747)), jax.random.fold_in(key, 0x70B))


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


def gust_w(p: WindParams, t_s):
    s = (t_s - p.gust_t0_s) / p.gust_len_s
    on = (s >= 0.0) & (s <= 1.0)
    mag = jnp.where(on, 0.5 * p.gust_amp_mps * (1.0 - jnp.cos(2 * jnp.pi * s)), 0.0)
    return (mag[:, None] * p.gust_dir).sum(0)


def step(cfg: WindConfig, st: WindState, step_index, dt_s, t_s, p_w, v_w, ground_m):
    """(state after the step, wind vector at the vehicle at t_s, world m/s)."""
    agl = p_w[2] - ground_m
    mean = mean_wind_w(cfg, st.params, agl)
    wind = mean + gust_w(st.params, t_s)
    turb = st.turb
    if cfg.turbulence != "none":
        sigma, L = dryden_scales(cfg, agl)
        sigma = sigma * st.params.turbulence_scale
        V = jnp.linalg.norm(v_w - mean)
        along, across, up = _axes(st.params)
        uvw = turbulence_out(turb, sigma, L, V)
        wind = wind + uvw[0] * along + uvw[1] * across + uvw[2] * up
        eta = jax.random.normal(jax.random.fold_in(st.key, step_index), (5,))
        turb = turbulence_step(turb, eta, dt_s, V, L)
    return WindState(st.params, turb, st.key), wind


def drag_force_w(cfg: WindConfig, v_w, wind_w):
    rel = v_w - wind_w
    return -(cfg.drag_linear_n_per_mps + cfg.drag_quadratic_n_per_mps2 * jnp.linalg.norm(rel)) * rel


def record(p: WindParams, duration_s: float) -> dict:
    """The drawn values of one flight (host floats) for the manifest."""
    import numpy as np

    t0 = np.asarray(p.gust_t0_s)
    keep = t0 < duration_s
    return {
        "speed_mps": float(p.speed_mps),
        "direction_from_deg": float(np.degrees(p.from_rad)) % 360.0,
        "turbulence_scale": float(p.turbulence_scale),
        "gusts": [
            {"onset_s": float(a), "duration_s": float(b), "amplitude_mps": float(c), "direction": [float(x) for x in d]}
            for a, b, c, d in zip(
                t0[keep], np.asarray(p.gust_len_s)[keep], np.asarray(p.gust_amp_mps)[keep], np.asarray(p.gust_dir)[keep]
            )
        ],
    }
