"""GNSS receiver: antenna position with white noise plus a first-order Gauss–Markov error.

Real receivers' errors wander slowly (atmosphere, multipath, orbit and clock errors) rather than
jumping sample to sample. Per axis (east, north, up), with the configured total σ split so that
``correlated_fraction`` of the variance is correlated:
    e_gm ← φ e_gm + σ_gm √(1 − φ²) n,   φ = exp(−dt / τ),   e_gm(0) ~ N(0, σ_gm²)  (stationary)
    meas = p_antenna + e_gm + σ_w n,    σ_gm² + σ_w² = σ²
The world-frame measurement becomes latitude / longitude (float64, pyproj) on the host.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import boolean, nonneg_float, positive_float, probability
from rfodg_jax.core.math3d import matmul
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.sensors.dropout import DropoutConfig
from rfodg_jax.sensors.mount import Mount
from rfodg_jax.sensors.truth import Truth


@dataclasses.dataclass(frozen=True)
class GpsConfig:
    rate_hz: float
    noise: bool
    horizontal_sigma_m: float  # per horizontal axis
    vertical_sigma_m: float
    correlated_fraction: float  # share of the variance in the Gauss–Markov term
    correlation_time_s: float
    mount: Mount
    dropout: DropoutConfig

    @classmethod
    def from_cfg(cls, c) -> GpsConfig:
        h = nonneg_float(c.horizontal_sigma_m, "sensors.gps.horizontal_sigma_m")
        v = nonneg_float(c.vertical_sigma_m, "sensors.gps.vertical_sigma_m")
        f = probability(c.correlated_fraction, "sensors.gps.correlated_fraction")
        tau = positive_float(c.correlation_time_s, "sensors.gps.correlation_time_s")
        return cls(
            positive_float(c.rate_hz, "sensors.gps.rate_hz"),
            boolean(c.get("noise", True), "sensors.gps.noise"),
            h,
            v,
            f,
            tau,
            Mount.from_cfg(c.mount, "gps_link", "sensors.gps"),
            DropoutConfig.from_cfg(c.get("dropout"), "sensors.gps"),
        )

    def sigmas(self):
        """(σ_gm, σ_white) per axis (east, north, up)."""
        s = jnp.array([self.horizontal_sigma_m, self.horizontal_sigma_m, self.vertical_sigma_m], jnp.float32)
        return s * math.sqrt(self.correlated_fraction), s * math.sqrt(1.0 - self.correlated_fraction)

    def manifest(self) -> dict:
        return {
            "rate_hz": self.rate_hz,
            "noise": self.noise,
            "horizontal_sigma_m": self.horizontal_sigma_m,
            "horizontal_sigma_is": "per axis (east, north)",
            "vertical_sigma_m": self.vertical_sigma_m,
            "correlated_fraction": self.correlated_fraction,
            "correlation_time_s": self.correlation_time_s,
            "model": "white + first-order Gauss-Markov, stationary",
            "datum": "WGS84 lat/lon, altitude AMSL",
            "dropout": dataclasses.asdict(self.dropout),
        }


@pytree_dataclass
class GpsState:
    gm_error_m: jnp.ndarray  # (3,) world east, north, up
    lever_offset_m: jnp.ndarray  # (3,) the antenna's true position minus the nominal one, base_link


def init(cfg: GpsConfig, key, hardware=None) -> GpsState:
    s_gm, _ = cfg.sigmas()
    offset = jnp.zeros(3, jnp.float32) if hardware is None else hardware.gps_lever_offset_m.astype(jnp.float32)
    return GpsState((s_gm if cfg.noise else 0.0 * s_gm) * jax.random.normal(key, (3,)), offset)


def antenna_w(cfg: GpsConfig, truth: Truth, st: GpsState | None = None):
    lever = jnp.asarray(cfg.mount.translation_m, jnp.float32)
    if st is not None:
        lever = lever + st.lever_offset_m
    return truth.p_w + matmul(truth.R_wb, lever)


def sample(cfg: GpsConfig, st: GpsState, key, truth: Truth):
    """(state', measured antenna position (3,), world frame m)."""
    p = antenna_w(cfg, truth, st)
    if not cfg.noise:
        return st, p
    s_gm, s_w = cfg.sigmas()
    phi = math.exp(-1.0 / (cfg.rate_hz * cfg.correlation_time_s))
    k1, k2 = jax.random.split(key)
    e = phi * st.gm_error_m + s_gm * math.sqrt(1 - phi * phi) * jax.random.normal(k1, (3,))
    return GpsState(e, st.lever_offset_m), p + e + s_w * jax.random.normal(k2, (3,))
