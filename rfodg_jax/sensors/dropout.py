"""Sensor dropouts: outages of random onset and length, written as NaN with the stamp of the last
good sample kept, so GNSS-denied (or any sensor-denied) segments can be generated on purpose.

At each sample outside an outage, a new one starts with probability ``rate_per_s / rate_hz``
(a Poisson process of outage onsets); its length is drawn uniformly from ``duration_s``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rfodg_jax.core.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class DropoutConfig:
    rate_per_s: float = 0.0  # expected outage onsets per second of flight; 0 = never
    duration_s: tuple = (1.0, 5.0)

    @classmethod
    def from_cfg(cls, c, where: str) -> DropoutConfig:
        if c is None:
            return cls()
        rate = float(c.get("rate_per_s", 0.0))
        dur = tuple(float(v) for v in c.get("duration_s", cls.duration_s))
        if not (math.isfinite(rate) and rate >= 0):
            raise ConfigError(f"{where}.dropout.rate_per_s must be ≥ 0, got {rate}")
        if len(dur) != 2 or not (0 < dur[0] <= dur[1]):
            raise ConfigError(f"{where}.dropout.duration_s must be [low, high] with 0 < low ≤ high, got {list(dur)}")
        return cls(rate, dur)


def step(cfg: DropoutConfig, until_k, k, rate_hz: float, key):
    """(dropped, until_k') for sample k given the outage end ``until_k`` (exclusive sample index)."""
    if cfg.rate_per_s == 0.0:
        return jnp.array(False), until_k
    k1, k2 = jax.random.split(key)
    start = (k >= until_k) & (jax.random.uniform(k1) < cfg.rate_per_s / rate_hz)
    length = jnp.ceil(jax.random.uniform(k2, (), jnp.float32, cfg.duration_s[0], cfg.duration_s[1]) * rate_hz)
    until_k = jnp.where(start, k + length.astype(jnp.int32), until_k)
    return k < until_k, until_k
