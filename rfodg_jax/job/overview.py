"""region/overview.png: the region at low resolution with every flight's path drawn on it."""

from __future__ import annotations

import cv2
import numpy as np

from rfodg_jax.dataset.atomic import atomic_path
from rfodg_jax.terrain.region import WorldGrid

_COLOURS = {"circle": (255, 170, 0), "lemniscate": (0, 200, 255), "mission": (255, 80, 200)}  # RGB


def draw_overview(
    path,
    ortho_rgb: np.ndarray,
    ortho_grid: WorldGrid,
    paths_xy: list,
    kinds: list,
    crashed: list,
    max_width_px: int = 1600,
) -> None:
    """Write a PNG of the orthophoto (downsampled) with paths (world x, y arrays) drawn;
    crashed flights in red with a cross where they ended."""
    h, w = ortho_rgb.shape[:2]
    scale = min(1.0, max_width_px / w)
    W, H = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    img = cv2.resize(ortho_rgb, (W, H), interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    px_per_m = W / (ortho_grid.nx * ortho_grid.res_m)
    x0, _, _, y1 = ortho_grid.bounds_m
    for xy, kind, bad in zip(paths_xy, kinds, crashed):
        u = (np.asarray(xy[0]) - x0) * px_per_m
        v = (y1 - np.asarray(xy[1])) * px_per_m
        pts = np.round(np.stack([u, v], -1) * 16).astype(np.int32)  # 4 fractional bits
        rgb = (230, 30, 30) if bad else _COLOURS.get(kind, (255, 255, 255))
        cv2.polylines(img, [pts], False, rgb[::-1], 1, cv2.LINE_AA, shift=4)
        cv2.circle(img, tuple(int(c) for c in pts[0]), 3 * 16, (255, 255, 255), 1, cv2.LINE_AA, shift=4)
        if bad:
            cv2.drawMarker(img, (int(u[-1]), int(v[-1])), (30, 30, 230), cv2.MARKER_TILTED_CROSS, 10, 2)
    with atomic_path(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"could not write {tmp}")
