"""Barometer: static pressure from the true altitude through the ISA, and pressure altitude.

The air at the site is an ISA troposphere with its own sea-level pressure p_site and temperature
T₀ + ΔT (lapse rate L), so
    p(h) = p_site · (1 − L h / (T₀ + ΔT))^(g M / (R L))
The sensor reads p + drift + σ_p n, with σ_p = |dp/dh| σ_h so the noise is σ_h metres at any
altitude, and a drift that is a random walk in pascals. ``AMSL`` is the pressure altitude a real
altimeter computes from it with the *standard* atmosphere (p₀ = 101325 Pa, T₀ = 288.15 K): with
ΔT = 0, p_site = p₀ and no noise it inverts ISA exactly; a warm day (ΔT > 0) or another QNH gives
the altimeter errors real flights show.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import boolean, finite_float, nonneg_float, positive_float
from rfodg_jax.core.constants import (
    ISA_G0_MPS2,
    ISA_LAPSE_K_PER_M,
    ISA_M_AIR_KG_PER_MOL,
    ISA_P0_PA,
    ISA_R_AIR_J_PER_KG_K,
    ISA_R_GAS_J_PER_MOL_K,
    ISA_T0_K,
)
from rfodg_jax.core.math3d import fdot
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.sensors.dropout import DropoutConfig
from rfodg_jax.sensors.truth import Truth

P0_PA, T0_K, LAPSE_K_PER_M = ISA_P0_PA, ISA_T0_K, ISA_LAPSE_K_PER_M
EXPONENT = ISA_G0_MPS2 * ISA_M_AIR_KG_PER_MOL / (ISA_R_GAS_J_PER_MOL_K * ISA_LAPSE_K_PER_M)  # ≈ 5.25588


def isa_pressure_pa(h_m, p_sea_pa=P0_PA, t_sea_k=T0_K):
    return p_sea_pa * (1.0 - LAPSE_K_PER_M * h_m / t_sea_k) ** EXPONENT


def pressure_altitude_m(p_pa):
    """Altitude of pressure p in the standard atmosphere (inverse of isa_pressure_pa)."""
    return (T0_K / LAPSE_K_PER_M) * (1.0 - (p_pa / P0_PA) ** (1.0 / EXPONENT))


@dataclasses.dataclass(frozen=True)
class BaroConfig:
    rate_hz: float
    noise: bool
    altitude_noise_sigma_m: float
    drift_pa_per_sqrt_s: float
    temperature_offset_k: float  # site air temperature minus ISA
    sea_level_pressure_pa: float  # the site's actual QNH
    dropout: DropoutConfig
    # The static port's error in the air-relative flow: Δp = C · ½ ρ |v − wind|² (0: an ideal port;
    # small multirotors measure C of a few tenths, negative behind the port)
    dynamic_pressure_coefficient: float = 0.0

    @classmethod
    def from_cfg(cls, c) -> BaroConfig:
        s = nonneg_float(c.altitude_noise_sigma_m, "sensors.baro.altitude_noise_sigma_m")
        d = nonneg_float(c.drift_pa_per_sqrt_s, "sensors.baro.drift_pa_per_sqrt_s")
        key = "sensors.baro.temperature_offset_k"
        dt = finite_float(c.get("temperature_offset_k", 0.0), key, -80.0, 80.0, lo_open=True, hi_open=True)
        key = "sensors.baro.sea_level_pressure_pa"
        p = finite_float(c.get("sea_level_pressure_pa", 101325.0), key, 80000.0, 110000.0, lo_open=True, hi_open=True)
        key = "sensors.baro.dynamic_pressure_coefficient"
        cp = finite_float(c.get("dynamic_pressure_coefficient", 0.0), key, -2.0, 2.0)
        return cls(
            positive_float(c.rate_hz, "sensors.baro.rate_hz"),
            boolean(c.get("noise", True), "sensors.baro.noise"),
            s,
            d,
            dt,
            p,
            DropoutConfig.from_cfg(c.get("dropout"), "sensors.baro"),
            cp,
        )

    def manifest(self) -> dict:
        return {
            "rate_hz": self.rate_hz,
            "noise": self.noise,
            "altitude_noise_sigma_m": self.altitude_noise_sigma_m,
            "drift_pa_per_sqrt_s": self.drift_pa_per_sqrt_s,
            "temperature_offset_k": self.temperature_offset_k,
            "sea_level_pressure_pa": self.sea_level_pressure_pa,
            "dynamic_pressure_coefficient": self.dynamic_pressure_coefficient,
            "altitude_model": "ISA pressure altitude (p0 = 101325 Pa, T0 = 288.15 K, L = 0.0065 K/m)",
            "dropout": dataclasses.asdict(self.dropout),
        }


@pytree_dataclass
class BaroState:
    drift_pa: jnp.ndarray


def init(cfg: BaroConfig, key) -> BaroState:
    return BaroState(jnp.float32(0.0))


def true_pressure_pa(cfg: BaroConfig, h_m):
    return isa_pressure_pa(h_m, cfg.sea_level_pressure_pa, T0_K + cfg.temperature_offset_k)


def sample(cfg: BaroConfig, st: BaroState, key, truth: Truth):
    """(state', measurement (2,) = pressure Pa, pressure altitude m)."""
    h = truth.p_w[2]
    p = true_pressure_pa(cfg, h)
    if cfg.dynamic_pressure_coefficient != 0.0 and truth.air_w is not None:
        rel = truth.v_w - truth.air_w
        rho = p / (ISA_R_AIR_J_PER_KG_K * (T0_K + cfg.temperature_offset_k - LAPSE_K_PER_M * h))
        p = p + cfg.dynamic_pressure_coefficient * 0.5 * rho * fdot(rel, rel)
    if cfg.noise:
        k1, k2 = jax.random.split(key)
        drift = st.drift_pa + cfg.drift_pa_per_sqrt_s * math.sqrt(1.0 / cfg.rate_hz) * jax.random.normal(k1)
        dpdh = jax.grad(lambda z: true_pressure_pa(cfg, z))(h)
        p = p + drift + jnp.abs(dpdh) * cfg.altitude_noise_sigma_m * jax.random.normal(k2)
        st = BaroState(drift)
    return st, jnp.stack([p, pressure_altitude_m(p)])
