"""Checked config values — numbers, integers, booleans, choices, vectors and [low, high] ranges —
with one-line errors that name the full key, show the bad value and say what is allowed.

Every ``from_cfg`` reader uses these, so a bad value is a :class:`ConfigError` (the command prints
one line and exits 2) before the job reads or writes anything. Types are strict: a string is never
a number (``'abc'``, ``'1.5'``), a bool is never a number or an integer, and NaN / ±inf are never
accepted where a number is expected.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path

import numpy as np

from rfodg_jax.core.errors import ConfigError

# The Hydra configuration ships inside the package (package data), so an installed wheel finds it.
CONF_PATH = Path(__file__).resolve().parents[1] / "conf"


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _allowed(lo, hi, lo_open: bool, hi_open: bool) -> str:
    """'> 0', '≥ 0', '≤ 9', 'in [0, 1]', 'in (0, 1]', or '' (any finite number)."""
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '≥'} {_fmt(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '≤'} {_fmt(hi)}"
    return ""


def _in(x, lo, hi, lo_open: bool, hi_open: bool) -> bool:
    if lo is not None and not (x > lo if lo_open else x >= lo):
        return False
    return hi is None or (x < hi if hi_open else x <= hi)


def finite_float(v, name: str, lo=None, hi=None, *, lo_open=False, hi_open=False, allow_none=False) -> float | None:
    """``v`` as a finite float within [lo, hi] (``lo_open`` / ``hi_open``: strict bounds; None: no
    bound), or None where ``allow_none``. ``name`` is the full key, e.g. ``sensors.camera.fx``."""
    if v is None and allow_none:
        return None
    want = _allowed(lo, hi, lo_open, hi_open)
    null = " or null" if allow_none else ""
    if not _is_number(v):
        raise ConfigError(f"{name} must be a number{' ' + want if want else ''}{null}, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(f"{name} must be {want + ' and finite' if want else 'a finite number'}{null}, got {x}")
    if not _in(x, lo, hi, lo_open, hi_open):
        raise ConfigError(f"{name} must be {want}{null}, got {v!r}")
    return x


def positive_float(v, name: str, allow_none: bool = False) -> float | None:
    """A finite number > 0 (or None where ``allow_none``)."""
    return finite_float(v, name, 0.0, lo_open=True, allow_none=allow_none)


def nonneg_float(v, name: str, allow_none: bool = False) -> float | None:
    """A finite number ≥ 0 (or None where ``allow_none``)."""
    return finite_float(v, name, 0.0, allow_none=allow_none)


def probability(v, name: str) -> float:
    """A number in [0, 1]."""
    return finite_float(v, name, 0.0, 1.0)


def integer(v, name: str, lo=None, hi=None, allow_none: bool = False) -> int | None:
    """``v`` as an int within [lo, hi] (None: no bound); a bool, a float (even 4.0) or a string is refused."""
    if v is None and allow_none:
        return None
    want = _allowed(lo, hi, False, False)
    null = " or null" if allow_none else ""
    if not _is_int(v):
        raise ConfigError(f"{name} must be an integer{' ' + want if want else ''}{null}, got {v!r}")
    if not _in(v, lo, hi, False, False):
        raise ConfigError(f"{name} must be {want}{null}, got {v!r}")
    return int(v)


def positive_int(v, name: str, allow_none: bool = False) -> int | None:
    if v is None and allow_none:
        return None
    if not _is_int(v) or v < 1:
        raise ConfigError(f"{name} must be a positive integer{' or null' if allow_none else ''}, got {v!r}")
    return int(v)


def nonneg_int(v, name: str) -> int:
    return integer(v, name, 0)


def boolean(v, name: str) -> bool:
    """``v`` as a bool; anything else (``'maybe'``, ``1``, ``'true'``) is refused: ``bool('maybe')`` is True."""
    if not isinstance(v, (bool, np.bool_)):
        raise ConfigError(f"{name} must be true or false, got {v!r}")
    return bool(v)


def choice(v, name: str, allowed) -> str:
    """``v`` as one of the strings ``allowed``."""
    allowed = tuple(allowed)
    if not isinstance(v, str) or v not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got {v!r}")
    return v


def text(v, name: str, allow_none: bool = False) -> str | None:
    """A non-empty string (a path, a label; an ``os.PathLike`` becomes its string), or None where ``allow_none``."""
    if v is None and allow_none:
        return None
    if isinstance(v, os.PathLike):
        v = os.fspath(v)
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(f"{name} must be a non-empty string{' or null' if allow_none else ''}, got {v!r}")
    return v


def _is_seq(v) -> bool:
    return not isinstance(v, (str, bytes)) and hasattr(v, "__len__") and hasattr(v, "__iter__")


def finite_vector(v, name: str, n: int | None = None, lo=None, hi=None, *, lo_open=False, what: str = "") -> tuple:
    """``v`` as a tuple of finite floats (``n`` of them, when given), each within [lo, hi]; ``what``
    names the entries in the message (e.g. "k1 k2 t1 t2 k3")."""
    want = _allowed(lo, hi, lo_open, False)
    shape = f"{n} " if n is not None else ""
    desc = f"a list of {shape}finite numbers{' ' + want if want else ''}{' (' + what + ')' if what else ''}"
    if not _is_seq(v) or (n is not None and len(v) != n):
        raise ConfigError(f"{name} must be {desc}, got {_show(v)}")
    if not all(_is_number(x) and math.isfinite(float(x)) and _in(float(x), lo, hi, lo_open, False) for x in v):
        raise ConfigError(f"{name} must be {desc}, got {_show(v)}")
    return tuple(float(x) for x in v)


def _show(v) -> str:
    return repr(list(v)) if _is_seq(v) else repr(v)


def read_range(c, name: str, default, where: str, low=None, strict: bool = True, high=None) -> tuple:
    """``c[name]`` (or ``default``) as (lo, hi): a number means [x, x]. Both finite, lo ≤ hi, lo > ``low``
    (``strict``) or lo ≥ ``low`` (``low=None``: no bound), and hi ≤ ``high`` (None: no bound)."""
    v = c.get(name, default)
    key = f"{where}.{name}"
    if _is_number(v):
        pair = (v, v)
    elif _is_seq(v) and len(v) == 2 and all(_is_number(x) for x in v):
        pair = tuple(v)
    else:
        raise ConfigError(f"{key} must be a number or [low, high], got {_show(v)}")
    lo, hi = float(pair[0]), float(pair[1])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ConfigError(f"{key} must be finite, got [{lo}, {hi}]")
    if lo > hi:
        raise ConfigError(f"{key} low {lo} is above high {hi}")
    if low is not None and ((lo <= low) if strict else (lo < low)):
        raise ConfigError(f"{key} must be {'>' if strict else '≥'} {low}, got [{lo}, {hi}]")
    if high is not None and hi > high:
        raise ConfigError(f"{key} must be ≤ {high}, got [{lo}, {hi}]")
    return lo, hi


def read_number(c, name: str, default, where: str, positive: bool = True) -> float:
    """``c[name]`` (or ``default``) as a finite float, > 0 (``positive``) or ≥ 0."""
    key = f"{where}.{name}"
    v = c.get(name, default)
    return positive_float(v, key) if positive else nonneg_float(v, key)
