"""The one simulation clock: where each sensor's samples fall between physics steps.

A sensor at rate r on physics at rate P takes sample k at exactly t_k = k / r. With P / r = n / d
in lowest terms, sample k falls in physics step i_k = ⌊k n / d⌋ at the fraction α_k = (k n mod d) / d
of that step: all in integers, so rates that do not divide the physics rate (30 Hz baro on 200 Hz
physics, say) get stamps exactly on their own grid instead of being rounded to physics steps.
"""

from __future__ import annotations

import dataclasses
from fractions import Fraction

import jax.numpy as jnp

from rfodg_jax.core.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Clock:
    """Static timing of one sensor: P / r = n / d."""

    rate_hz: float
    n: int
    d: int

    @classmethod
    def make(cls, rate_hz: float, physics_rate_hz: float, where: str) -> Clock:
        if not (rate_hz > 0):
            raise ConfigError(f"{where}.rate_hz must be > 0, got {rate_hz}")
        if rate_hz > physics_rate_hz + 1e-9:
            raise ConfigError(
                f"{where}.rate_hz ({rate_hz}) is above physics.rate_hz ({physics_rate_hz}); "
                "raise the physics rate or lower the sensor's"
            )
        ratio = Fraction(physics_rate_hz / rate_hz).limit_denominator(1000)
        if abs(float(ratio) - physics_rate_hz / rate_hz) > 1e-9 * physics_rate_hz / rate_hz:
            raise ConfigError(
                f"{where}.rate_hz ({rate_hz}) is not a rational fraction of physics.rate_hz "
                f"({physics_rate_hz}) with denominator ≤ 1000"
            )
        return cls(float(rate_hz), ratio.numerator, ratio.denominator)

    @property
    def every_step(self) -> bool:
        """Whether the sensor samples at the physics rate: one sample at the start of every step
        (k = i, α = 0), known when the program is traced, so no branch is needed for it."""
        return self.n == 1 and self.d == 1

    def sample_in_step(self, step_index):
        """(has_sample, k, alpha) for the physics step [t_i, t_{i+1}) — at most one sample per step."""
        i = step_index.astype(jnp.int32)
        count = lambda j: (j * self.d + self.n - 1) // self.n
        k = count(i)
        has = count(i + 1) > k
        alpha = ((k * self.n) % self.d).astype(jnp.float32) / self.d
        return has, k, alpha
