"""The evaluation's figures (matplotlib's object API with the Agg canvas: no pyplot state, PNG out)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rfodg_jax.dataset.atomic import atomic_path
from rfodg_jax.evaluation.image_to_map import match_figure_image


def _save(fig: Figure, path: Path) -> str:
    FigureCanvasAgg(fig)
    with atomic_path(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    return path.name


def overview(path, ortho_tif, tracks: dict, title: str) -> str:
    """All flight paths (true tracks) over the region's orthophoto / shaded relief, world metres."""
    with rasterio.open(ortho_tif) as ds:
        f = max(1, int(np.ceil(max(ds.width, ds.height) / 2000)))  # decimate big orthophotos for the plot
        img = ds.read(out_shape=(ds.count, ds.height // f, ds.width // f))
        b = ds.bounds
    rgb = np.moveaxis(img[:3], 0, -1)
    fig = Figure(figsize=(10, 10 * (b.top - b.bottom) / (b.right - b.left) + 1.0))
    ax = fig.add_subplot()
    ax.imshow(rgb, extent=(b.left, b.right, b.bottom, b.top), origin="upper")
    for x, y, crashed in tracks.values():
        ax.plot(x, y, lw=0.9, color="red" if crashed else None, alpha=0.9)
        ax.plot(x[:1], y[:1], "o", ms=2.5, color="white")
    ax.set_xlabel("world x (east), m")
    ax.set_ylabel("world y (north), m")
    ax.set_title(title)
    return _save(fig, Path(path))


def elevation_profile(path, fid: int, prof: dict, m: dict) -> str:
    """DEM vs the dataset's terrain profiles along the cumulative distance (the paper's Figs. 7-12)."""
    fig = Figure(figsize=(9, 3.6))
    ax = fig.add_subplot()
    d = prof["distance_km"]
    ax.plot(d, prof["dem_under_m"], color="k", lw=1.6, label="source DEM under the vehicle")
    ax.plot(d, prof["dem_at_hit_m"], color="grey", lw=1.0, ls=":", label="source DEM at the LiDAR's terrain point")
    ax.plot(
        d,
        prof["measured_m"],
        color="tab:orange",
        lw=0.9,
        label=f"AMSL − LiDAR (attitude-corrected), RMSE {_f(m['measured']['rmse_m'])} m",
    )
    ax.plot(
        d, prof["truth_m"], color="tab:blue", lw=0.9, ls="--", label=f"gt_amsl − AGL, RMSE {_f(m['truth']['rmse_m'])} m"
    )
    ax.set_xlabel("distance along the flight, km")
    ax.set_ylabel("elevation, m AMSL")
    ax.set_title(f"flight {fid}: elevation profile")
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    return _save(fig, Path(path))


def paths_3d(path, paths: dict) -> str:
    """Each flight's true track (solid) and planned reference (dashed) in 3-D, one panel per flight
    (flights lie kilometres apart, so a shared box would shrink each to a dot)."""
    n = len(paths)
    fig = Figure(figsize=(5.2 * n, 5.0))
    for k, (fid, (track, ref)) in enumerate(sorted(paths.items())):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        ax.plot(track[:, 0], track[:, 1], track[:, 2], lw=1.2, label="flown")
        ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], lw=0.8, ls="--", color="k", label="planned")
        ax.set_xlabel("x (east), m", fontsize=8)
        ax.set_ylabel("y (north), m", fontsize=8)
        ax.set_zlabel("z, m AMSL", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_title(f"flight {fid}", fontsize=10)
        if k == 0:
            ax.legend(fontsize=8)
    return _save(fig, Path(path))


def rmse_bars(path, flights: list, paper_range) -> str:
    """Per-flight elevation RMSE (like the paper's Fig. 13), with the paper's range shaded."""
    ids = [f["flight_id"] for f in flights]
    meas = [f["elevation"]["measured"]["rmse_m"] or 0.0 for f in flights]
    truth = [f["elevation"]["truth"]["rmse_m"] or 0.0 for f in flights]
    fig = Figure(figsize=(max(6, min(24, 0.35 * len(ids) + 2)), 3.8))
    ax = fig.add_subplot()
    x = np.arange(len(ids))
    ax.bar(x - 0.2, meas, 0.4, label="AMSL − LiDAR")
    ax.bar(x + 0.2, truth, 0.4, label="gt_amsl − AGL")
    ax.axhspan(paper_range[0], paper_range[1], color="grey", alpha=0.2, label="paper's range (Table 5)")
    step = max(1, len(ids) // 40)
    ax.set_xticks(x[::step], [str(i) for i in ids[::step]], fontsize=7, rotation=90 if len(ids) > 20 else 0)
    ax.set_xlabel("flight")
    ax.set_ylabel("elevation RMSE vs DEM, m")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, Path(path))


def sift_figure(path, fid: int, reg: dict, draw) -> str:
    """Inlier SIFT correspondences between a frame and its map crop (like the paper's Figs. 14-15)."""
    img = match_figure_image(draw)
    fig = Figure(figsize=(11, 11 * img.shape[0] / img.shape[1] + 0.6))
    ax = fig.add_subplot()
    ax.imshow(img)
    ax.set_axis_off()
    e = reg["error_xy_m"]
    ax.set_title(
        f"flight {fid}, {reg['image_name'].split('/')[-1]}: {reg['inliers']} inliers of {reg['matches']} "
        f"matches (precision {reg['precision']:.2f}), geolocation error ({e[0]:+.2f}, {e[1]:+.2f}) m",
        fontsize=9,
    )
    return _save(fig, Path(path))


def _f(v):
    return "–" if v is None else f"{v:.2f}"


def write_all(out: Path, ds, metrics: dict, tracks, profiles, paths, draws) -> dict:
    figs = {
        "overview": overview(
            out / "overview.png",
            ds.region_path("ortho"),
            tracks,
            f"{ds.root.name}: {len(tracks)} flights"
            + (" (shaded relief)" if ds.manifest["region"].get("ortho_is_shaded_relief") else ""),
        )
    }
    by_id = {f["flight_id"]: f for f in metrics["flights"]}
    prof_dir = _mk(out / "profiles") if profiles else None
    figs["profiles"] = [
        "profiles/" + elevation_profile(prof_dir / f"flight_{fid:06d}.png", fid, p, by_id[fid]["elevation"])
        for fid, p in sorted(profiles.items())
    ]
    if paths:
        figs["paths_3d"] = paths_3d(out / "paths_3d.png", paths)
    figs["rmse_bars"] = rmse_bars(out / "elevation_rmse.png", metrics["flights"], metrics["paper"]["elevation_rmse_m"])
    figs["sift"] = [
        f"sift/{sift_figure(_mk(out / 'sift') / f'flight_{fid:06d}_{k}.png', fid, reg, d)}"
        for k, (fid, reg, d) in enumerate(draws)
    ]
    return figs


def _mk(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p
