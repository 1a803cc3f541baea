"""What both baselines take from a flight's rows: the last GPS fix before the cut, and the onboard
attitude and velocity (the estimate's, or the truth's where the dataset has no onboard estimate)."""

from __future__ import annotations

import numpy as np

from rfodg_jax.core.math3d import quat_to_matrix


def last_fix_xy(a: dict, frame, t_cut_s: float) -> np.ndarray | None:
    """World (x, y) of the last GPS fix before ``t_cut_s`` (the latitude / longitude columns), or None."""
    fix = np.flatnonzero((a["timestamp"] < t_cut_s) & np.isfinite(a["latitude"]))
    if len(fix) == 0:
        return None
    x, y = frame.from_wgs84(a["longitude"][fix[-1]], a["latitude"][fix[-1]])
    return np.array([float(x), float(y)])


def attitude(a: dict, rows) -> np.ndarray:
    """(n, 3, 3) float64 body→world rotations of ``rows``: the onboard estimate (est_q*), else the truth."""
    q = np.stack([a[c][rows] for c in ("est_qw", "est_qx", "est_qy", "est_qz")], 1)
    if not np.isfinite(q).all():  # no onboard estimate in the dataset (estimator.enabled=false)
        q = np.stack([a[c][rows] for c in ("qw", "qx", "qy", "qz")], 1)
    return quat_to_matrix(q)


def velocity_xy(a: dict, rows) -> np.ndarray:
    """(n, 2) horizontal velocity of ``rows``, m/s: the onboard estimate's, else the truth's."""
    v = np.stack([a["est_vel_x"][rows], a["est_vel_y"][rows]], 1).astype(np.float64)
    if not np.isfinite(v).all():
        v = np.stack([a["vel_x"][rows], a["vel_y"][rows]], 1).astype(np.float64)
    return v
