"""Appearance variation for robust training sets: sun shading, season-like colour shift, haze,
exposure/gamma and sensor noise. Each is off by default; when on, its parameters are drawn per
flight from the configured ranges (reproducible from (seed, flight_id)) and recorded in the
manifest, and the sensor noise is drawn afresh per frame.

The order follows the light: ground albedo (the orthophoto, colour-shifted by the season), lit by
the sun over the DEM's relief, attenuated by haze along the line of sight, then exposed, gamma
encoded and quantised with noise by the camera.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import boolean, finite_float, finite_vector
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.pytree import pytree_dataclass

# Each component's drawn parameters, named with the unit they are configured and recorded in
# (to_internal converts them).
_PARAMS = {
    "sun": ("azimuth_deg", "elevation_deg"),
    "season": ("hue_shift_deg", "saturation"),
    "haze": ("visibility_km",),
    "exposure": ("ev", "gamma"),
    "noise": ("sigma",),
}
_CHECKS = {
    "elevation_deg": (1.0, 90.0),
    "saturation": (0.0, 4.0),
    "visibility_km": (0.01, 1e6),
    "gamma": (0.1, 10.0),
    "sigma": (0.0, 1.0),
    "azimuth_deg": (-720.0, 720.0),
    "hue_shift_deg": (-180.0, 180.0),
    "ev": (-8.0, 8.0),
}


@dataclasses.dataclass(frozen=True)
class AppearanceConfig:
    """Which variations are on (static: each changes the compiled renderer) and their ranges."""

    sun: bool = False
    season: bool = False
    haze: bool = False
    exposure: bool = False
    noise: bool = False
    ranges: tuple = ()  # ((name, (lo, hi)), ...) of the enabled components' parameters
    sun_ambient: float = 0.35  # share of sky light: flat ground keeps its brightness, shade keeps this much
    haze_rgb: tuple = (0.78, 0.80, 0.84)

    @classmethod
    def from_cfg(cls, c) -> AppearanceConfig:
        on, ranges = {}, []
        for comp, params in _PARAMS.items():
            cc = c.get(comp) if c is not None else None
            key = f"render.appearance.{comp}"
            on[comp] = boolean(cc.get("enabled", False), f"{key}.enabled") if cc is not None else False
            for name in params:
                # a component that is off is checked too, where it sets a range (its defaults are valid)
                if cc is None or (not on[comp] and cc.get(name) is None):
                    continue
                lo, hi = _range(cc.get(name), f"{key}.{name}", *_CHECKS[name])
                if on[comp]:
                    ranges.append((name, (lo, hi)))
        sun = (c.get("sun") if c is not None else None) or {}
        amb = finite_float(sun.get("ambient", 0.35), "render.appearance.sun.ambient", 0.0, 1.0)
        haze = (c.get("haze") if c is not None else None) or {}
        haze_rgb = finite_vector(haze.get("rgb", cls.haze_rgb), "render.appearance.haze.rgb", 3, 0.0, 1.0, what="r g b")
        return cls(**on, ranges=tuple(ranges), sun_ambient=amb, haze_rgb=haze_rgb)

    @property
    def any(self) -> bool:
        return self.sun or self.season or self.haze or self.exposure or self.noise

    def manifest(self) -> dict:
        out = {}
        for comp, params in _PARAMS.items():
            out[comp] = {"enabled": getattr(self, comp)}
            if getattr(self, comp):
                out[comp].update({n: list(r) for n, r in self.ranges if n in params})
        out["sun"]["ambient"] = self.sun_ambient
        out["haze"]["rgb"] = list(self.haze_rgb)
        return out


def _range(r, key: str, a: float, b: float) -> tuple:
    """A drawn range [lo, hi] with a ≤ lo ≤ hi ≤ b."""
    if isinstance(r, (str, bytes)) or not hasattr(r, "__len__") or len(r) != 2:
        raise ConfigError(f"{key} must be a range [lo, hi], got {r!r}")
    lo, hi = (finite_float(v, key) for v in r)
    if not (a <= lo <= hi <= b):
        raise ConfigError(f"{key} must satisfy {a} ≤ lo ≤ hi ≤ {b}, got [{lo}, {hi}]")
    return lo, hi


@pytree_dataclass
class Appearance:
    """One flight's drawn values, in internal units (neutral where a component is off)."""

    sun_azimuth_rad: jnp.ndarray  # clockwise from north
    sun_elevation_rad: jnp.ndarray
    hue_shift_rad: jnp.ndarray
    saturation: jnp.ndarray
    haze_per_m: jnp.ndarray  # extinction coefficient; visibility V gives 3.912 / V (Koschmieder)
    ev: jnp.ndarray
    gamma: jnp.ndarray
    noise_sigma: jnp.ndarray  # σ of Gaussian noise on [0, 1] pixel values


_NEUTRAL = {
    "azimuth_deg": 0.0,
    "elevation_deg": 90.0,
    "hue_shift_deg": 0.0,
    "saturation": 1.0,
    "visibility_km": math.inf,
    "ev": 0.0,
    "gamma": 1.0,
    "sigma": 0.0,
}


def draw(cfg: AppearanceConfig, key) -> dict:
    """The recorded values {name: scalar} of one flight (enabled components only). For one flight."""
    out = {}
    for i, (name, (lo, hi)) in enumerate(cfg.ranges):
        out[name] = jax.random.uniform(jax.random.fold_in(key, i), (), jnp.float32, lo, hi)
    return out


def to_internal(values: dict) -> Appearance:
    v = {k: values.get(k, jnp.float32(n)) for k, n in _NEUTRAL.items()}
    return Appearance(
        sun_azimuth_rad=jnp.deg2rad(v["azimuth_deg"]),
        sun_elevation_rad=jnp.deg2rad(v["elevation_deg"]),
        hue_shift_rad=jnp.deg2rad(v["hue_shift_deg"]),
        saturation=jnp.asarray(v["saturation"], jnp.float32),
        haze_per_m=3.912 / (jnp.asarray(v["visibility_km"], jnp.float32) * 1000.0),
        ev=jnp.asarray(v["ev"], jnp.float32),
        gamma=jnp.asarray(v["gamma"], jnp.float32),
        noise_sigma=jnp.asarray(v["sigma"], jnp.float32),
    )


# YIQ: the season shift rotates the chroma plane about the luminance axis and scales it.
_RGB2YIQ = jnp.array([[0.299, 0.587, 0.114], [0.595716, -0.274453, -0.321263], [0.211456, -0.522591, 0.311135]])
_YIQ2RGB = jnp.linalg.inv(_RGB2YIQ)


def season_shift(a: Appearance, rgb):
    c, s = jnp.cos(a.hue_shift_rad), jnp.sin(a.hue_shift_rad)
    rot = (
        jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) * jnp.array([1.0, a.saturation, a.saturation])[:, None]
    )
    return rgb @ (_YIQ2RGB @ rot @ _RGB2YIQ).T


def sun_shade(cfg: AppearanceConfig, a: Appearance, normal_w):
    """Lambert factor of a surface with unit normal ``normal_w`` (world), 1 on flat ground."""
    ce = jnp.cos(a.sun_elevation_rad)
    s = jnp.stack([jnp.sin(a.sun_azimuth_rad) * ce, jnp.cos(a.sun_azimuth_rad) * ce, jnp.sin(a.sun_elevation_rad)])
    lit = jnp.maximum(normal_w @ s, 0.0) / jnp.sin(a.sun_elevation_rad)
    return cfg.sun_ambient + (1.0 - cfg.sun_ambient) * lit


def haze(cfg: AppearanceConfig, a: Appearance, rgb, range_m):
    tr = jnp.exp(-a.haze_per_m * range_m)[..., None]
    return rgb * tr + jnp.asarray(cfg.haze_rgb) * (1.0 - tr)


def expose(a: Appearance, rgb):
    return jnp.clip(rgb * 2.0**a.ev, 0.0, 1.0) ** (1.0 / a.gamma)


def sensor_noise(a: Appearance, rgb, key):
    return rgb + a.noise_sigma * jax.random.normal(key, rgb.shape)
