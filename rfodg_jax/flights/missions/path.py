"""Waypoints → a smooth, dynamically feasible reference (host side, SciPy).

The waypoint list is split into legs at every stop (the start, holds, the end): each leg is a
quintic interpolating spline in time through its waypoints, at rest (zero velocity and
acceleration) at both ends, so position, velocity, acceleration and jerk are continuous and the
flatness-based controller gets smooth feed-forward. Time is first allotted from each segment's
length and commanded speed (extra for accelerating out of and braking into a stop), then each leg is
slowed uniformly until its peak speed and acceleration are within the limits. Holds are constant
pieces. Yaw follows the direction of travel (nose forward, as PX4 flies missions), turns toward the
next leg during a stop, and is smoothed so its rate stays bounded.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.interpolate import CubicSpline, PPoly, make_interp_spline

YAW_DT_S = 0.1


def _leg(points, speeds, max_speed, max_accel):
    """PPoly of one rest-to-rest leg through ``points`` (n, 3); speeds (n-1,) per segment."""
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    d = np.maximum(d, 1e-3)
    seg_t = d / speeds
    seg_t[0] *= 1.5
    seg_t[-1] *= 1.5 if len(seg_t) > 1 else 1.25  # rest to rest in one piece: min-jerk peaks at 1.875 d/T
    bc = ([(1, 0.0), (2, 0.0)], [(1, 0.0), (2, 0.0)])
    v_lim = min(max_speed, 1.15 * float(np.max(speeds)))
    for _ in range(12):
        t = np.r_[0.0, np.cumsum(seg_t)]
        axes = [PPoly.from_spline(make_interp_spline(t, points[:, j], k=5, bc_type=bc)) for j in range(3)]
        pp = PPoly(np.stack([a.c for a in axes], -1), axes[0].x)  # same knots on every axis
        ts = np.linspace(0, t[-1], max(200, int(t[-1] * 20)))
        vmax = np.linalg.norm(pp.derivative(1)(ts), axis=1).max()
        amax = np.linalg.norm(pp.derivative(2)(ts), axis=1).max()
        f = max(vmax / v_lim, np.sqrt(amax / max_accel))
        if f <= 1.01:
            break
        seg_t = seg_t * max(f, 1.02)
    return pp, t[-1], float(vmax), float(amax)


def build_path(points_w, holds_s, speeds_mps, max_speed_mps=12.0, max_accel_mps2=4.0, stop_s=2.0) -> dict:
    """points_w (n, 3) world m; holds_s (n,) at each point; speeds_mps (n,) toward each point (first unused).

    Returns a dict of NumPy arrays for :func:`rfodg_jax.flights.waypoint_path.stack_paths` plus the path's
    peak speed / acceleration."""
    P = np.asarray(points_w, np.float64)
    holds = np.asarray(holds_s, np.float64)
    spd = np.asarray(speeds_mps, np.float64)
    n = len(P)
    # Consecutive duplicates (e.g. a loiter at the previous waypoint) merge, adding their holds.
    keep = [0]
    for i in range(1, n):
        if np.linalg.norm(P[i] - P[keep[-1]]) < 0.05:
            holds[keep[-1]] += holds[i]
        else:
            keep.append(i)
    P, holds, spd = P[keep], holds[keep], spd[keep]
    if len(P) < 2:
        raise ValueError("the mission's waypoints all lie at one point")
    stops = [0] + [i for i in range(1, len(P) - 1) if holds[i] > 0] + [len(P) - 1]
    breaks, coefs = [0.0], []
    t0, vmax, amax = 0.0, 0.0, 0.0

    def add(pp, dur):
        nonlocal t0
        for i in range(len(pp.x) - 1):
            if pp.x[i + 1] <= pp.x[i]:
                continue  # PPoly.from_spline keeps the B-spline's repeated end knots as empty pieces
            coefs.append(pp.c[:, i, :].copy())
            breaks.append(t0 + pp.x[i + 1])
        t0 += dur

    def hold(p, dur):
        nonlocal t0
        c = np.zeros((6, 3))
        c[-1] = p
        coefs.append(c)
        t0 += dur
        breaks.append(t0)

    if holds[0] > 0:
        hold(P[0], holds[0])
    for a, b in itertools.pairwise(stops):
        pp, dur, v, acc = _leg(P[a : b + 1], spd[a + 1 : b + 1], max_speed_mps, max_accel_mps2)
        vmax, amax = max(vmax, v), max(amax, acc)
        add(pp, dur)
        if b != stops[-1]:
            hold(P[b], max(holds[b], stop_s))  # at least stop_s: time to turn toward the next leg
    if holds[-1] > 0:
        hold(P[-1], holds[-1])
    breaks = np.asarray(breaks)
    coef = np.stack(coefs)
    path = {
        "breaks_s": breaks,
        "coef_m": coef,
        "duration_s": float(breaks[-1]),
        "peak_speed_mps": vmax,
        "peak_accel_mps2": amax,
        "points_w": P,
        "holds_s": holds,
    }
    path.update(_yaw(breaks, coef))
    return path


def evaluate(breaks, coef, t, der: int = 0):
    pp = PPoly(np.moveaxis(coef, 0, 1), breaks)
    return (pp.derivative(der) if der else pp)(np.clip(t, breaks[0], breaks[-1]))


def _yaw(breaks, coef) -> dict:
    """Nose along the horizontal velocity; across stops it turns from the arrival heading to the
    departure heading; smoothed (0.5 s) and fitted with a cubic spline."""
    t = np.arange(0.0, breaks[-1] + YAW_DT_S / 2, YAW_DT_S)
    v = evaluate(breaks, coef, t, 1)
    sp = np.hypot(v[:, 0], v[:, 1])
    moving = sp > 0.3
    if not moving.any():
        y = np.zeros_like(t)
    else:
        head = np.unwrap(np.arctan2(v[moving, 1], v[moving, 0]))
        y = np.interp(t, t[moving], head)  # holds the nearest heading at the ends
        # Across a stop the raw headings before and after can differ by up to π: take the short way.
        y = np.unwrap(y)
    k = np.exp(-0.5 * (np.arange(-15, 16) * YAW_DT_S / 0.5) ** 2)
    k /= k.sum()
    ys = np.convolve(np.pad(y, 15, mode="edge"), k, mode="valid")
    cs = CubicSpline(t, ys, bc_type="clamped")
    return {"yaw_breaks_s": cs.x, "yaw_coef": np.moveaxis(cs.c, 0, 1), "yaw_start_rad": float(ys[0])}
