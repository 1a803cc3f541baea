"""The score's figures (matplotlib's object API on the Agg canvas, PNG): per flight the error over
time and the error over the map (the dataset's world-frame orthophoto, true path, estimates coloured
by horizontal error), and the overall recall-vs-threshold curve. World frame: x east, y north, m."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from rasterio.windows import Window, from_bounds

from rfodg_jax.dataset.atomic import atomic_path

MAP_PX = 900  # the orthophoto crop is read at most this many pixels across


def _save(fig: Figure, path: Path) -> str:
    FigureCanvasAgg(fig)
    with atomic_path(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight")
    return path.name


def errors_over_time(path, fid: int, t_s, h_m, v_m) -> str:
    """Horizontal and (signed) vertical error of one flight's estimates against the row time."""
    fig = Figure(figsize=(9, 3.4))
    ax = fig.add_subplot()
    ax.plot(t_s, h_m, ".-", ms=3, lw=0.8, label="horizontal |(x̂, ŷ) − (x, y)|")
    if v_m is not None:
        ax.plot(t_s, v_m, ".-", ms=3, lw=0.8, label="vertical ẑ − z (signed)")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time since the flight's start, s")
    ax.set_ylabel("error, m")
    ax.set_title(f"flight {fid}: position error")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, Path(path))


def read_ortho_crop(ortho_tif, bounds_m, max_px: int = MAP_PX):
    """(rgb (h, w, 3) uint8, extent (left, right, bottom, top) m) of the orthophoto inside
    ``bounds_m`` (left, bottom, right, top, world metres), read decimated (``out_shape``); None when
    there is no orthophoto or the bounds miss it."""
    if not Path(ortho_tif).is_file():
        return None
    with rasterio.open(ortho_tif) as ds:
        win = from_bounds(*bounds_m, transform=ds.transform).round_offsets().round_lengths()
        win = win.intersection(Window(0, 0, ds.width, ds.height)) if _overlaps(win, ds) else None
        if win is None or win.width < 1 or win.height < 1:
            return None
        f = max(1.0, max(win.width, win.height) / max_px)
        shape = (max(1, int(win.height / f)), max(1, int(win.width / f)))
        bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
        img = ds.read(bands, window=win, out_shape=(3, *shape))
        left, bottom, right, top = rasterio.windows.bounds(win, ds.transform)
    if img.dtype != np.uint8:
        lo, hi = np.nanpercentile(img, [1, 99])
        img = np.clip((img - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    return np.moveaxis(img, 0, -1), (left, right, bottom, top)


def _overlaps(win: Window, ds) -> bool:
    return (
        win.col_off < ds.width
        and win.row_off < ds.height
        and win.col_off + win.width > 0
        and win.row_off + win.height > 0
    )


def error_map(path, fid: int, ortho_tif, true_m, est_m, h_m) -> str:
    """One flight over the orthophoto: the true path (all rows) and the estimates coloured by
    their horizontal error."""
    pts = np.concatenate([true_m[:, :2], est_m[:, :2]])
    lo, hi = pts.min(0), pts.max(0)
    pad = max(20.0, 0.15 * float(np.max(hi - lo)))
    bounds = (lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)
    fig = Figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot()
    crop = read_ortho_crop(ortho_tif, bounds)
    if crop is not None:
        ax.imshow(crop[0], extent=crop[1], origin="upper", interpolation="bilinear")
    ax.plot(true_m[:, 0], true_m[:, 1], color="white", lw=2.2)
    ax.plot(true_m[:, 0], true_m[:, 1], color="black", lw=1.0, label="true path")
    sc = ax.scatter(est_m[:, 0], est_m[:, 1], c=h_m, s=10, cmap="turbo", vmin=0, zorder=3, label="estimates")
    fig.colorbar(sc, ax=ax, label="horizontal error, m", shrink=0.8)
    ax.set_xlim(bounds[0], bounds[2])
    ax.set_ylim(bounds[1], bounds[3])
    ax.set_aspect("equal")
    ax.set_xlabel("world x (east), m")
    ax.set_ylabel("world y (north), m")
    ax.set_title(f"flight {fid}: estimates over the map")
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, Path(path))


def recall_curve(path, h_m, n_reference: int, thresholds_m, reference: str) -> str:
    """Recall (over the scored estimates and over all reference frames/rows) against the
    horizontal-error threshold."""
    h = np.sort(np.asarray(h_m, np.float64))
    top = max(2.0 * max(thresholds_m), float(np.percentile(h, 99)) if h.size else 0.0)
    x = np.linspace(0.0, top, 400)
    hits = np.searchsorted(h, x, side="right")
    fig = Figure(figsize=(6.5, 4.2))
    ax = fig.add_subplot()
    if h.size:
        ax.plot(x, hits / h.size, label="recall (of the scored estimates)")
    if n_reference:
        ax.plot(x, hits / n_reference, ls="--", label=f"recall of all {reference}")
    for t in thresholds_m:
        ax.axvline(t, color="grey", lw=0.6, ls=":")
    ax.set_xlim(0, top)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("horizontal error threshold, m")
    ax.set_ylabel("fraction ≤ threshold")
    ax.set_title("recall vs threshold, all flights")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, Path(path))


def draw_all(out: Path, ds, plot: list, h_all_m, m: dict, cfg) -> list[str]:
    """Every figure of a score; returns their file names (in ``out``)."""
    has = (ds.manifest.get("region") or {}).get("ortho")
    ortho = ds.region_path("ortho") if has else ds.root / "region" / "ortho.tif"  # contained either way
    names = []
    for fid, truth, r in plot:
        names.append(errors_over_time(out / f"errors_flight_{fid:06d}.png", fid, r["t_s"], r["h_m"], r["v_m"]))
        names.append(error_map(out / f"map_flight_{fid:06d}.png", fid, ortho, truth["pos_m"], r["est_m"], r["h_m"]))
    c = m["coverage"]
    names.append(
        recall_curve(out / "recall.png", h_all_m, c["reference_total"], cfg.recall_thresholds_m, c["reference"])
    )
    return names
