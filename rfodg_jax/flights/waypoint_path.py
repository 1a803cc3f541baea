"""Waypoint references in JAX: a piecewise-polynomial path (quintic in position, cubic in yaw),
for one flight (vmap for many; a batch pads every flight to the same number of pieces).

Piece i covers [breaks_s[i], breaks_s[i+1]) and holds coefficients highest power first in the local
time t − breaks_s[i], as scipy's PPoly. Time is clamped to [0, duration_s]: after its last piece a
flight holds its final point (derivatives 0). Built on the host by :mod:`rfodg_jax.flights.missions.path`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rfodg_jax.core.pytree import pytree_dataclass


@pytree_dataclass
class WaypointPath:
    breaks_s: jnp.ndarray  # (K+1,) piece start times, s; padding pieces start after duration_s
    coef_m: jnp.ndarray  # (K, 6, 3) position coefficients, world frame
    yaw_breaks_s: jnp.ndarray  # (M+1,)
    yaw_coef: jnp.ndarray  # (M, 4) yaw coefficients, rad (unwrapped)
    duration_s: jnp.ndarray


def _piece(breaks, t):
    k = breaks.shape[0] - 1
    i = jnp.clip(jnp.searchsorted(breaks, t, side="right") - 1, 0, k - 1)
    return i, t - breaks[i]


def _horner(c, dt):
    out = c[0]
    for j in range(1, c.shape[0]):
        out = out * dt + c[j]
    return out


def position(path: WaypointPath, t_s):
    t = jnp.clip(t_s, 0.0, path.duration_s)
    i, dt = _piece(path.breaks_s, t)
    return _horner(path.coef_m[i], dt)


def yaw(path: WaypointPath, t_s):
    t = jnp.clip(t_s, 0.0, path.duration_s)
    i, dt = _piece(path.yaw_breaks_s, t)
    return _horner(path.yaw_coef[i], dt)


def _bucket(n: int) -> int:
    return max(64, 1 << (int(n) - 1).bit_length())


def stack_paths(paths: list) -> WaypointPath:
    """Host paths (dicts of NumPy from missions.path) → one batched WaypointPath (NumPy), padded."""
    # Piece counts rounded up to a power of two: jobs (and tests) whose missions differ a little in
    # length share one compiled rollout instead of compiling one per piece count.
    K = _bucket(max(len(p["breaks_s"]) - 1 for p in paths))
    M = _bucket(max(len(p["yaw_breaks_s"]) - 1 for p in paths))

    def pad(breaks, coef, n):
        extra = n - (len(breaks) - 1)
        if extra == 0:
            return breaks, coef
        end = breaks[-1]
        c_last, h = coef[-1], end - breaks[-2]
        final = sum(c_last[j] * h ** (len(c_last) - 1 - j) for j in range(len(c_last)))  # value at the end
        last = np.zeros((extra,) + coef.shape[1:], coef.dtype)
        last[:, -1] = final  # padding pieces hold the final value
        return np.r_[breaks, end + 1.0 + np.arange(extra)], np.concatenate([coef, last])

    b, c, yb, yc = [], [], [], []
    for p in paths:
        bb, cc = pad(p["breaks_s"], p["coef_m"], K)
        ybb, ycc = pad(p["yaw_breaks_s"], p["yaw_coef"], M)
        b.append(bb), c.append(cc), yb.append(ybb), yc.append(ycc)
    f32 = lambda x: np.asarray(x, np.float32)
    return WaypointPath(f32(b), f32(c), f32(yb), f32(yc), f32([p["duration_s"] for p in paths]))
