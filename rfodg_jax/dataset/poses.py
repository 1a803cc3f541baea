"""Poses of a dataset's rows read back on the host: body→world rotations from the ground-truth
quaternion columns, and sensor mounts from the manifest's ``T_base_sensor``. Shared by the
evaluation and the exporters."""

from __future__ import annotations

import numpy as np

from rfodg_jax.core.math3d import quat_to_matrix


def rotations(a: dict, rows=None) -> np.ndarray:
    """(n, 3, 3) float64 body→world rotation of each row (of ``rows``, default all) from the
    quaternion columns qw, qx, qy, qz (renormalised: they are stored as float32)."""
    sel = slice(None) if rows is None else rows
    return quat_to_matrix(np.stack([a["qw"][sel], a["qx"][sel], a["qy"][sel], a["qz"][sel]], -1))


def mount(manifest: dict, sensor: str) -> tuple[np.ndarray, np.ndarray]:
    """(R_base_sensor (3, 3), t_base_sensor (3,) m) of a sensor, from the manifest."""
    T = np.asarray(manifest["sensors"][sensor]["T_base_sensor"], np.float64).reshape(4, 4)
    return T[:3, :3], T[:3, 3]


def sensor_poses(a: dict, manifest: dict, sensor: str, rows=None) -> tuple[np.ndarray, np.ndarray]:
    """(origin_w (n, 3) m, R_world_sensor (n, 3, 3)) of a sensor's frame on each row (of ``rows``,
    default all) at the true pose: the mount applied to base_link's position and attitude."""
    sel = slice(None) if rows is None else rows
    R = rotations(a, rows)
    R_s, t_s = mount(manifest, sensor)
    p = np.stack([a["tx"][sel], a["ty"][sel], a["tz"][sel]], 1).astype(np.float64)
    return p + R @ t_s, R @ R_s
