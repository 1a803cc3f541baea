"""Reading checked numbers and [low, high] ranges from a config node, with errors that name the key."""

from __future__ import annotations

import math
from pathlib import Path

from rfodg_jax.core.errors import ConfigError

# The Hydra configuration ships inside the package (package data), so an installed wheel finds it.
CONF_PATH = Path(__file__).resolve().parents[1] / "conf"


def read_range(c, name: str, default, where: str, low=None, strict: bool = True) -> tuple:
    """``c[name]`` (or ``default``) as (lo, hi): a number means [x, x]. Both finite, lo ≤ hi, and
    lo > ``low`` (``strict``) or lo ≥ ``low``; ``low=None`` puts no bound."""
    v = c.get(name, default)
    try:
        lo, hi = (float(v), float(v)) if isinstance(v, (int, float)) else (float(v[0]), float(v[1]))
    except (TypeError, IndexError, ValueError):
        raise ConfigError(f"{where}.{name} must be a number or [low, high], got {v!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ConfigError(f"{where}.{name} must be finite, got [{lo}, {hi}]")
    if lo > hi:
        raise ConfigError(f"{where}.{name} low {lo} is above high {hi}")
    if low is not None and ((lo <= low) if strict else (lo < low)):
        raise ConfigError(f"{where}.{name} must be {'>' if strict else '≥'} {low}, got [{lo}, {hi}]")
    return lo, hi


def read_number(c, name: str, default, where: str, positive: bool = True) -> float:
    """``c[name]`` (or ``default``) as a finite float, > 0 (``positive``) or ≥ 0."""
    v = c.get(name, default)
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{name} must be a number, got {v!r}") from None
    if not (math.isfinite(x) and (x > 0 if positive else x >= 0)):
        raise ConfigError(f"{where}.{name} must be {'>' if positive else '≥'} 0, got {v!r}")
    return x


def positive_int(v, name: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ConfigError(f"{name} must be a positive integer, got {v!r}")
    return v


def positive_float(v, name: str, allow_none: bool = False) -> float | None:
    if v is None and allow_none:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {v!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {v!r}")
    return f
