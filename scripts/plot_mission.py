#!/usr/bin/env python
"""Figures of mission flights from a dataset (docs/flights.md):

    python scripts/plot_mission.py DATASET --legs 0 --terrain 1 -o docs/

``--legs N``: flight N's straight legs (waypoint to waypoint), the planned reference with its corner
blends and the flown track over the region's orthophoto (mission_legs.png, with a zoom on one
corner). ``--terrain N``: flight N's commanded height above the terrain (the terrain-following
route) and the flown one along the distance flown, with the terrain under it (mission_terrain.png).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import rasterio

from rfodg_jax.dataset.reader import Dataset
from rfodg_jax.evaluation.reference import reference_positions


def legs_figure(ds: Dataset, fid: int, out: Path) -> Path:
    f = next(r for r in ds.manifest["flights"] if r["flight_id"] == fid)
    a = ds.flight_arrays(fid, ["timestamp", "tx", "ty", "tz"])
    W = np.asarray(f["waypoints_world"])
    ref = reference_positions(ds.manifest, f, np.arange(0.0, f["duration"], 0.05))
    with rasterio.open(ds.root / ds.manifest["region"]["ortho"]) as src:
        pad = 300.0
        x0, x1 = W[:, 0].min() - pad, W[:, 0].max() + pad
        y0, y1 = W[:, 1].min() - pad, W[:, 1].max() + pad
        win = rasterio.windows.from_bounds(x0, y0, x1, y1, src.transform)
        img = np.moveaxis(src.read(window=win, boundless=True), 0, -1)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1.4, 1]})
    k = 1 + int(np.argmax(f["blend_m"][1:-1])) if len(W) > 2 else 0  # a corner to zoom on
    for ax, zoom in zip(axes, (None, k)):
        ax.imshow(img, extent=(x0, x1, y0, y1), origin="upper")
        ax.plot(W[:, 0], W[:, 1], "--", color="white", lw=1.2, label="straight legs (waypoint to waypoint)")
        ax.plot(ref[:, 0], ref[:, 1], color="orange", lw=2.2, label="planned reference (corner blends)")
        ax.plot(a["tx"], a["ty"], color="red", lw=0.9, label="flown track")
        ax.plot(W[:, 0], W[:, 1], "o", color="white", mec="black", ms=6)
        r = f["acceptance_radius_m"]
        for w in W:
            ax.add_patch(plt.Circle(w[:2], r, fill=False, color="cyan", lw=0.8))
        if zoom is not None:
            c = W[zoom]
            ax.set_xlim(c[0] - 4 * r, c[0] + 4 * r)
            ax.set_ylim(c[1] - 4 * r, c[1] + 4 * r)
            ax.set_title(f"waypoint {zoom + 1}: blend inside the {r:g} m acceptance radius (cyan)")
        else:
            ax.set_title(f"flight {fid}: {Path(f['mission_file']).name}")
            ax.legend(loc="lower left", fontsize=8)
        ax.set_xlabel("world x (east), m")
        ax.set_ylabel("world y (north), m")
        ax.set_aspect("equal")
    fig.tight_layout()
    path = out / "mission_legs.png"
    fig.savefig(path, dpi=110)
    return path


def terrain_figure(ds: Dataset, fid: int, out: Path) -> Path:
    f = next(r for r in ds.manifest["flights"] if r["flight_id"] == fid)
    a = ds.flight_arrays(fid, ["timestamp", "tx", "ty", "tz", "terrain_elevation"])
    d = np.r_[0.0, np.cumsum(np.hypot(np.diff(a["tx"]), np.diff(a["ty"])))]
    R = np.asarray(f["route_world"])
    dr = np.r_[0.0, np.cumsum(np.hypot(np.diff(R[:, 0]), np.diff(R[:, 1])))]
    cmd = np.asarray([np.nan if v is None else v for v in f["route_agl_m"]])
    route_h = np.interp(dr, d, a["terrain_elevation"])  # the terrain under the route, from the rows
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    ax1.fill_between(d, a["terrain_elevation"].min() - 20, a["terrain_elevation"], color="0.75", label="terrain (DEM)")
    ax1.plot(dr, route_h + cmd, color="orange", lw=1.5, label="terrain + commanded height")
    ax1.plot(d, a["tz"], color="red", lw=1.0, label="flown")
    ax1.set_ylabel("m AMSL")
    ax1.legend(fontsize=8)
    ax1.set_title(f"flight {fid}: {Path(f['mission_file']).name}, terrain-relative legs")
    ax2.plot(dr, cmd, color="orange", lw=1.5, label="commanded height above terrain")
    ax2.plot(d, a["tz"] - a["terrain_elevation"], color="red", lw=1.0, label="flown height above terrain")
    ax2.set_xlabel("distance flown, m")
    ax2.set_ylabel("m above terrain")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    path = out / "mission_terrain.png"
    fig.savefig(path, dpi=110)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--legs", type=int, help="flight whose legs, blends and track to draw")
    ap.add_argument("--terrain", type=int, help="flight whose terrain-following profile to draw")
    ap.add_argument("-o", "--out", default=".", help="output folder")
    args = ap.parse_args(argv)
    ds, out = Dataset(args.dataset), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.legs is not None:
        print(legs_figure(ds, args.legs, out))
    if args.terrain is not None:
        print(terrain_figure(ds, args.terrain, out))


if __name__ == "__main__":
    main()
