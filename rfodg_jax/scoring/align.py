"""Closed-form trajectory alignment (Umeyama 1991) and the rotation helpers of the scorer (NumPy,
float64, any dimension 2 or 3).

Conventions as in rfodg_jax/core/math3d.py: quaternions (w, x, y, z) rotate body → world, rotation
matrices are body→world. An alignment (R, t, s) maps the *estimate* onto the *truth*:
``p_true ≈ s · R @ p_est + t`` (world frame, metres), as evo and the TUM benchmark tools align.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rfodg_jax.core.math3d import quat_to_matrix


@dataclasses.dataclass(frozen=True)
class Alignment:
    """``p_true ≈ scale · R @ p_est + t_m``; ``R`` (d, d), ``t_m`` (d,) world metres."""

    R: np.ndarray
    t_m: np.ndarray
    scale: float

    def apply(self, p_m: np.ndarray) -> np.ndarray:
        """(n, d) estimate positions mapped onto the truth's frame."""
        return self.scale * p_m @ self.R.T + self.t_m

    def to_dict(self) -> dict:
        """rotation angle (deg) and axis (3-D) or signed angle about z (2-D), translation, scale."""
        d = {
            "rotation_deg": rotation_angle_deg(self.R),
            "translation_m": [float(v) for v in self.t_m],
            "translation_norm_m": float(np.linalg.norm(self.t_m)),
            "scale": float(self.scale),
            "estimate_scale": float(1.0 / self.scale) if self.scale > 0 else None,
        }
        if self.R.shape == (3, 3):
            d["rotation_axis"] = [float(v) for v in rotation_axis(self.R)]
        d["yaw_deg"] = float(np.degrees(np.arctan2(self.R[1, 0], self.R[0, 0])))
        return d


def umeyama(est_m: np.ndarray, true_m: np.ndarray, with_scale: bool) -> Alignment | None:
    """The least-squares similarity (``with_scale``) or rigid transform taking ``est_m`` (n, d) onto
    ``true_m`` (n, d): minimises Σ |true − (s R est + t)|² over rotations R (det +1), t and s > 0
    (Umeyama 1991, Eqs. 40-42). None when the points cannot fix it (fewer than d, or all equal)."""
    est_m, true_m = np.asarray(est_m, np.float64), np.asarray(true_m, np.float64)
    n, d = est_m.shape
    if n < d:
        return None
    mu_e, mu_t = est_m.mean(0), true_m.mean(0)
    xe, xt = est_m - mu_e, true_m - mu_t
    var_e = float(np.mean(np.sum(xe * xe, axis=1)))
    if var_e <= 1e-18:
        return None
    sigma = xt.T @ xe / n  # cross-covariance, truth × estimate
    U, D, Vt = np.linalg.svd(sigma)
    S = np.eye(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1.0
    R = U @ S @ Vt
    s = float(np.sum(D * np.diag(S)) / var_e) if with_scale else 1.0
    return Alignment(R=R, t_m=mu_t - s * R @ mu_e, scale=s)


def translation_only(est_m: np.ndarray, true_m: np.ndarray) -> Alignment:
    """The translation taking the first estimate onto the first true position (odometry's start)."""
    d = est_m.shape[1]
    return Alignment(R=np.eye(d), t_m=np.asarray(true_m[0] - est_m[0], np.float64), scale=1.0)


def rotation_angle_deg(R: np.ndarray) -> float | np.ndarray:
    """The angle (deg, in [0, 180]) of rotation matrices R (..., d, d), d = 2 or 3; robust near 0
    (atan2 of the sine and cosine rather than arccos of the trace)."""
    R = np.asarray(R, np.float64)
    if R.shape[-1] == 2:
        a = np.abs(np.degrees(np.arctan2(R[..., 1, 0], R[..., 0, 0])))
    else:
        cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
        w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
        a = np.degrees(np.arctan2(np.linalg.norm(w, axis=-1) / 2.0, cos))
    return float(a) if np.ndim(a) == 0 else a


def rotation_axis(R: np.ndarray) -> np.ndarray:
    """The unit axis of a 3-D rotation (z for the identity)."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(w)
    if n < 1e-12:
        if np.trace(R) > 0:  # the identity
            return np.array([0.0, 0.0, 1.0])
        v = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0, None))  # a half turn: R = 2 a aᵀ − I
        i = int(np.argmax(v))
        a = (R[i] + np.eye(3)[i]) / (2.0 * v[i])
        return a / np.linalg.norm(a)
    return w / n


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """(n, 3, 3) body→world rotations of (n, 4) quaternions (w, x, y, z), renormalised (float64)."""
    return quat_to_matrix(q_wxyz)
