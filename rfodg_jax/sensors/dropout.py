"""Sensor dropouts: outages of random onset and length, written as NaN with the stamp of the last
good sample kept, so GNSS-denied (or any sensor-denied) segments can be generated on purpose.

At each sample outside an outage, a new one starts with probability ``rate_per_s / rate_hz``
(a Poisson process of outage onsets); its length is drawn uniformly from ``duration_s``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from rfodg_jax.core.config import nonneg_float, read_range


@dataclasses.dataclass(frozen=True)
class DropoutConfig:
    rate_per_s: float = 0.0  # expected outage onsets per second of flight; 0 = never
    duration_s: tuple = (1.0, 5.0)

    @classmethod
    def from_cfg(cls, c, where: str) -> DropoutConfig:
        if c is None:
            return cls()
        rate = nonneg_float(c.get("rate_per_s", 0.0), f"{where}.dropout.rate_per_s")
        dur = read_range(c, "duration_s", cls.duration_s, f"{where}.dropout", low=0.0)  # 0 < low ≤ high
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
