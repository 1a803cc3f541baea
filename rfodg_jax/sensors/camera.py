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

from rfodg_jax.core.config import boolean, finite_float, finite_vector, positive_float, positive_int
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
        enabled = boolean(c.get("enabled", True), "sensors.camera.enabled")
        n, rate = c.get("every_n_rows"), c.get("rate_hz")
        if (n is None) == (rate is None):
            raise ConfigError("sensors.camera: set exactly one of rate_hz and every_n_rows (the other to null)")
        if rate is not None:
            rate = positive_float(rate, "sensors.camera.rate_hz")
            ratio = row_rate_hz / rate
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ConfigError(
                    f"sensors.camera.rate_hz ({rate}) must divide output.row_rate_hz ({row_rate_hz}) "
                    "so every frame sits on a row"
                )
            n = int(round(ratio))
        n = positive_int(n, "sensors.camera.every_n_rows")
        w, h = positive_int(c.width, "sensors.camera.width"), positive_int(c.height, "sensors.camera.height")
        fx, fy = positive_float(c.fx, "sensors.camera.fx"), positive_float(c.fy, "sensors.camera.fy")
        # the principal point lies in the image: 0 ≤ cx ≤ width, 0 ≤ cy ≤ height (pixel edges)
        cx, cy = finite_float(c.cx, "sensors.camera.cx", 0, w), finite_float(c.cy, "sensors.camera.cy", 0, h)
        dist = finite_vector(
            c.get("distortion", (0.0,) * 5), "sensors.camera.distortion", 5, what="plumb_bob k1 k2 t1 t2 k3"
        )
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
