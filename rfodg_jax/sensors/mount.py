"""Sensor mounts: a translation (m) and roll-pitch-yaw (rad) from base_link, as ROS TF gives them."""

from __future__ import annotations

import dataclasses

import numpy as np

from rfodg_jax.core.config import finite_vector
from rfodg_jax.core.math3d import rpy_to_matrix


@dataclasses.dataclass(frozen=True)
class Mount:
    parent: str
    child: str
    translation_m: tuple
    rpy_rad: tuple

    @classmethod
    def from_cfg(cls, c, child: str, where: str, parent: str = "base_link") -> Mount:
        t = finite_vector(c.get("translation_m", (0.0, 0.0, 0.0)), f"{where}.mount.translation_m", 3, what="x y z")
        r = finite_vector(c.get("rpy_rad", (0.0, 0.0, 0.0)), f"{where}.mount.rpy_rad", 3, what="roll pitch yaw")
        return cls(parent, child, t, r)

    @property
    def rotation(self) -> np.ndarray:
        """Rotation parent → child frame (columns: child axes in the parent frame)."""
        return rpy_to_matrix(self.rpy_rad)

    @property
    def matrix(self) -> np.ndarray:
        """4×4 homogeneous T_parent_child."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation_m
        return T

    def tf(self) -> dict:
        return {
            "parent": self.parent,
            "child": self.child,
            "translation": list(self.translation_m),
            "rotation_rpy": list(self.rpy_rad),
        }
