"""Shaded relief: a texture derived from the DEM when no orthophoto is given.

Hillshade follows the usual GIS definition (Horn's slope, sun azimuth clockwise from north,
elevation above the horizon), tinted with a desert hypsometric palette.
"""

from __future__ import annotations

import cv2
import numpy as np


def hillshade(dem_m: np.ndarray, res_m: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> np.ndarray:
    """Lambertian hillshade in [0, 1] of a north-up DEM with square pixels of ``res_m`` metres."""
    z = dem_m.astype(np.float32)
    # Sobel with /8 is Horn's method: gradient along image x (east) and image y (south).
    dzdx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE) / (8.0 * res_m)
    dzdy_south = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE) / (8.0 * res_m)
    # Surface normal in (east, north, up): (-dz/dx, -dz/dy_north, 1) with dz/dy_north = -dz/dy_south.
    nx, ny, nz = -dzdx, dzdy_south, np.ones_like(z)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    sx, sy, sz = np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)
    return np.clip((nx * sx + ny * sy + nz * sz) / norm, 0.0, 1.0)


_PALETTE = np.array(  # elevation fraction → RGB: sandy valleys, ochre slopes, dark rock ridges
    [[0.00, 214, 196, 160], [0.35, 196, 168, 126], [0.70, 150, 122, 96], [1.00, 112, 98, 88]], np.float32
)


def hypsometric_tint(dem_m: np.ndarray) -> np.ndarray:
    lo, hi = np.nanpercentile(dem_m, [1, 99])
    f = np.clip((dem_m - lo) / max(hi - lo, 1e-6), 0, 1)
    return np.stack([np.interp(f, _PALETTE[:, 0], _PALETTE[:, c]) for c in (1, 2, 3)], axis=-1).astype(np.float32)


def shaded_relief(dem_m: np.ndarray, res_m: float, out_shape=None) -> np.ndarray:
    """Uint8 RGB (H, W, 3) shaded relief of a north-up DEM, resized to ``out_shape`` (H, W)."""
    shade = hillshade(dem_m, res_m)[..., None]
    rgb = hypsometric_tint(dem_m) * (0.35 + 0.65 * shade)
    if out_shape is not None and tuple(out_shape) != dem_m.shape:
        rgb = cv2.resize(rgb, (out_shape[1], out_shape[0]), interpolation=cv2.INTER_LINEAR)
    return np.clip(rgb, 0, 255).astype(np.uint8)
