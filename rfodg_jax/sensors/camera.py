"""Camera trigger and model: which rows carry a frame, and the camera's intrinsics and mount.

Frames are taken on the row grid (every ``every_n_rows`` rows, or at ``rate_hz``, which must divide
the row rate), so each frame's row holds the exact pose it was taken from; the rendering stage
(:mod:`rfodg_jax.render`) draws the frames of those rows. ``image_name`` is a relative path unique in the dataset.
The optical frame is the ROS one (x right, y down, z forward), reached from camera_link by
rpy (−π/2, 0, −π/2).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rfodg_jax.core.errors import ConfigError
from rfodg_jax.sensors.mount import Mount

LINK_TO_OPTICAL_RPY = (-math.pi / 2, 0.0, -math.pi / 2)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    enabled: bool
    every_n_rows: int
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple  # plumb_bob k1 k2 t1 t2 k3
    mount: Mount

    @classmethod
    def from_cfg(cls, c, row_rate_hz: float) -> CameraConfig:
        enabled = bool(c.get("enabled", True))
        n, rate = c.get("every_n_rows"), c.get("rate_hz")
        if (n is None) == (rate is None):
            raise ConfigError("sensors.camera: set exactly one of rate_hz and every_n_rows (the other to null)")
        if rate is not None:
            rate = float(rate)
            if not rate > 0:
                raise ConfigError(f"sensors.camera.rate_hz must be > 0, got {rate}")
            ratio = row_rate_hz / rate
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ConfigError(
                    f"sensors.camera.rate_hz ({rate}) must divide output.row_rate_hz ({row_rate_hz}) "
                    "so every frame sits on a row"
                )
            n = int(round(ratio))
        if not isinstance(n, int) or n < 1:
            raise ConfigError(f"sensors.camera.every_n_rows must be a positive integer, got {n!r}")
        w, h = int(c.width), int(c.height)
        fx, fy, cx, cy = (float(c[k]) for k in ("fx", "fy", "cx", "cy"))
        if w < 1 or h < 1 or not (fx > 0 and fy > 0):
            raise ConfigError(f"sensors.camera: width/height must be ≥ 1 and fx, fy > 0, got {w}×{h}, {fx}, {fy}")
        dist = tuple(float(v) for v in c.get("distortion", (0.0,) * 5))
        if len(dist) != 5:
            raise ConfigError("sensors.camera.distortion must be the 5 plumb_bob coefficients k1 k2 t1 t2 k3")
        return cls(enabled, n, w, h, fx, fy, cx, cy, dist, Mount.from_cfg(c.mount, "camera_link", "sensors.camera"))

    @property
    def optical_mount(self) -> Mount:
        return Mount("camera_link", "camera_optical_frame", (0.0, 0.0, 0.0), LINK_TO_OPTICAL_RPY)

    def T_base_optical(self) -> np.ndarray:
        return self.mount.matrix @ self.optical_mount.matrix

    def camera_info(self) -> dict:
        """ROS sensor_msgs/CameraInfo fields."""
        K = [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
        P = [self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        return {
            "width": self.width,
            "height": self.height,
            "K": K,
            "D": list(self.distortion),
            "distortion_model": "plumb_bob",
            "R": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "P": P,
        }

    def manifest(self, row_rate_hz: float) -> dict:
        return {
            "enabled": self.enabled,
            "rate_hz": row_rate_hz / self.every_n_rows,
            "every_n_rows": self.every_n_rows,
            "frame": "camera_optical_frame (x right, y down, z forward)",
            "camera_info": self.camera_info(),
            "image_name": "data_recordings/flight_NNNNNN/frame_NNNNNN.png (frame number = row // every_n_rows)",
        }


def frame_rows(cfg: CameraConfig, n_rows: int, row0: int = 0) -> np.ndarray:
    """Row indices in [row0, n_rows) of a flight that carry a frame (every ``every_n_rows``-th row
    from row 0)."""
    if not cfg.enabled:
        return np.zeros(0, np.int64)
    return np.arange(-(-row0 // cfg.every_n_rows) * cfg.every_n_rows, n_rows, cfg.every_n_rows)


def image_names(flight_id: int, frames: np.ndarray) -> list:
    return [f"data_recordings/flight_{flight_id:06d}/frame_{int(k):06d}.png" for k in frames]
