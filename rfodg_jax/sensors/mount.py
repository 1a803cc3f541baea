"""Sensor mounts: a translation (m) and roll-pitch-yaw (rad) from base_link, as ROS TF gives them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.math3d import rpy_to_matrix


@dataclasses.dataclass(frozen=True)
class Mount:
    parent: str
    child: str
    translation_m: tuple
    rpy_rad: tuple

    @classmethod
    def from_cfg(cls, c, child: str, where: str, parent: str = "base_link") -> Mount:
        t = tuple(float(v) for v in c.get("translation_m", (0.0, 0.0, 0.0)))
        r = tuple(float(v) for v in c.get("rpy_rad", (0.0, 0.0, 0.0)))
        if len(t) != 3 or len(r) != 3 or not all(math.isfinite(v) for v in t + r):
            raise ConfigError(f"{where}.mount needs translation_m and rpy_rad of three finite numbers each")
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
