"""Loading terrain: GeoTIFF DEM and orthophoto (any CRS, via rasterio) → the world frame.

The source DEM decides the world frame (a local transverse Mercator centred on its footprint, see
:mod:`rfodg_jax.terrain.world_frame`) and a north-up world grid: the largest axis-aligned rectangle of square
pixels that lies inside the DEM's footprint, so no world pixel needs data from outside the source.
Nodata holes are filled in the source grid (rasterio.fill, inverse-distance) before resampling
(rasterio.warp, bilinear), and counted. The orthophoto is resampled onto a grid that nests exactly
inside the DEM grid (an integer number of ortho pixels per DEM pixel); absent one, a shaded-relief
texture is derived from the DEM (:mod:`rfodg_jax.terrain.relief`).

Everything here is host-side I/O and NumPy; :meth:`Region.heightfield` hands the JAX side its grid.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from pathlib import Path

import numpy as np
import rasterio
from rasterio.enums import MaskFlags, Resampling
from rasterio.fill import fillnodata
from rasterio.transform import Affine
from rasterio.warp import reproject

from rfodg_jax.core.errors import TerrainError
from rfodg_jax.core.heightfield import Heightfield, make_heightfield
from rfodg_jax.dataset.atomic import atomic_path
from rfodg_jax.terrain.world_frame import WorldFrame, world_frame_for


@dataclasses.dataclass(frozen=True)
class WorldGrid:
    """A north-up raster grid in the world frame: pixel (row, col) centre at
    x = x_left_m + (col + ½)·res_m, y = y_top_m − (row + ½)·res_m."""

    frame: WorldFrame
    x_left_m: float
    y_top_m: float
    res_m: float
    nx: int
    ny: int

    @property
    def transform(self) -> Affine:
        return Affine(self.res_m, 0.0, self.x_left_m, 0.0, -self.res_m, self.y_top_m)

    @property
    def bounds_m(self):
        """(xmin, ymin, xmax, ymax) of the pixel edges."""
        return (self.x_left_m, self.y_top_m - self.ny * self.res_m, self.x_left_m + self.nx * self.res_m, self.y_top_m)

    def refined(self, factor: int) -> WorldGrid:
        """The grid with each pixel split into factor × factor pixels (same outer edges)."""
        return dataclasses.replace(self, res_m=self.res_m / factor, nx=self.nx * factor, ny=self.ny * factor)


@dataclasses.dataclass
class Region:
    """The terrain actually used, in the world frame (host arrays, north-up like the GeoTIFFs)."""

    grid: WorldGrid  # DEM grid
    dem_m: np.ndarray  # (ny, nx) float32, metres AMSL
    ortho_grid: WorldGrid
    ortho_rgb: np.ndarray  # (H, W, 3) uint8
    source_dem: str
    source_ortho: str | None  # None: shaded relief derived from the DEM
    nodata_filled: int  # source DEM pixels that were holes and got interpolated
    ortho_file: str | None = None  # an existing GeoTIFF already on ortho_grid (copied, not rewritten)
    ortho_coverage: float = 1.0  # fraction of ortho pixels that the source orthophoto covered

    @property
    def frame(self) -> WorldFrame:
        return self.grid.frame

    def heightfield(self) -> Heightfield:
        g = self.grid
        return make_heightfield(
            np.flipud(self.dem_m),
            x0_m=g.x_left_m + 0.5 * g.res_m,
            y0_m=g.y_top_m - (g.ny - 0.5) * g.res_m,
            dx_m=g.res_m,
            dy_m=g.res_m,
        )

    def bounds_wgs84(self):
        """(lon_min, lat_min, lon_max, lat_max) of the world grid's outer edges."""
        x0, y0, x1, y1 = self.grid.bounds_m
        xs = np.concatenate([np.linspace(x0, x1, 21), np.full(21, x1), np.linspace(x0, x1, 21), np.full(21, x0)])
        ys = np.concatenate([np.full(21, y0), np.linspace(y0, y1, 21), np.full(21, y1), np.linspace(y0, y1, 21)])
        lon, lat = self.frame.to_wgs84(xs, ys)
        return [float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())]


# ----------------------------------------------------------------------------------------------
# Opening and checking rasters


def _open(path, what: str):
    p = Path(path)
    if not p.exists():
        raise TerrainError(f"{what} file not found: {p}")
    if not p.is_file():
        raise TerrainError(f"{what} path is not a file: {p}")
    try:
        ds = rasterio.open(p, NUM_THREADS="ALL_CPUS")  # GTiff decodes blocks on all cores
    except rasterio.errors.RasterioIOError as e:
        raise TerrainError(f"{what} file {p} is not a raster rasterio can read: {e}") from None
    if ds.crs is None:
        ds.close()
        raise TerrainError(
            f"{what} file {p} has no coordinate reference system; georeference it first "
            "(e.g. gdal_edit.py -a_srs EPSG:4326) so it can be placed in the world frame"
        )
    if ds.transform.b != 0 or ds.transform.d != 0:
        ds.close()
        raise TerrainError(
            f"{what} file {p} has a rotated geotransform, which is not supported; warp it north-up first"
        )
    return ds


def read_dem_source(path):
    """Read a single-band elevation GeoTIFF: (heights float32 with NaN holes, crs, transform)."""
    with _open(path, "DEM") as ds:
        if ds.count != 1:
            raise TerrainError(
                f"DEM file {path} has {ds.count} bands; an elevation model must have exactly one "
                "(extract the elevation band, e.g. gdal_translate -b 1)"
            )
        band = ds.read(1, masked=True)
        z = np.ma.filled(band.astype(np.float32), np.nan)
        z[~np.isfinite(z)] = np.nan
        if np.isnan(z).all():
            raise TerrainError(f"DEM file {path} holds no valid elevation: every pixel is nodata ({ds.nodata})")
        return z, ds.crs, ds.transform


def fill_holes(z: np.ndarray):
    """Fill NaN holes by inverse-distance interpolation from the valid edges (GDAL FillNodata).

    Returns (filled array, number of pixels filled)."""
    holes = np.isnan(z)
    n = int(holes.sum())
    if n == 0:
        return z, 0
    filled = fillnodata(
        np.where(holes, 0, z).astype(np.float32),
        mask=(~holes).astype(np.uint8),
        max_search_distance=float(max(z.shape)),
        smoothing_iterations=0,
    )
    return filled.astype(np.float32), n


# ----------------------------------------------------------------------------------------------
# The world grid


def world_grid_for(crs, transform: Affine, width: int, height: int, resolution_m: float | None = None) -> WorldGrid:
    """The world frame and the largest north-up grid inside the source footprint.

    The footprint is taken through the source's edge pixel centres, so every world pixel centre
    has four source neighbours for bilinear resampling. ``resolution_m`` None picks the finer of
    the source's two pixel sizes in metres at its centre, rounded to 0.1 m.
    """
    from rasterio.warp import transform as warp_transform

    left, top = transform @ (0, 0)
    right, bottom = transform @ (width, height)
    frame = world_frame_for(crs, (min(left, right), min(top, bottom), max(left, right), max(top, bottom)))
    dst = frame.crs

    def to_world(cols, rows):
        xs, ys = transform @ (np.asarray(cols, float) + 0.5, np.asarray(rows, float) + 0.5)
        wx, wy = warp_transform(crs, dst, np.atleast_1d(xs).tolist(), np.atleast_1d(ys).tolist())
        return np.asarray(wx), np.asarray(wy)

    n = 64
    cols = np.linspace(0, width - 1, n)
    rows = np.linspace(0, height - 1, n)
    lx, _ = to_world(np.zeros(n), rows)
    rx, _ = to_world(np.full(n, width - 1), rows)
    _, ty = to_world(cols, np.zeros(n))
    _, by = to_world(cols, np.full(n, height - 1))
    xmin, xmax = float(lx.max()), float(rx.min())
    ymin, ymax = float(by.max()), float(ty.min())
    if xmax <= xmin or ymax <= ymin:
        raise TerrainError("DEM footprint is degenerate in the world frame (is the geotransform right?)")

    if resolution_m is None:
        cx, cy = (width - 1) / 2, (height - 1) / 2
        x0, y0 = to_world([cx], [cy])
        x1, y1 = to_world([cx + 1], [cy])
        x2, y2 = to_world([cx], [cy + 1])
        px = math.hypot(x1[0] - x0[0], y1[0] - y0[0])
        py = math.hypot(x2[0] - x0[0], y2[0] - y0[0])
        resolution_m = round(min(px, py), 1)
    res = float(resolution_m)
    if not res > 0:
        raise TerrainError(f"terrain.resolution_m must be > 0, got {resolution_m}")
    # Grid nodes (pixel centres) must lie in [xmin, xmax]: nx nodes span (nx - 1)·res.
    nx = int(math.floor((xmax - xmin) / res + 1e-9)) + 1
    ny = int(math.floor((ymax - ymin) / res + 1e-9)) + 1
    if nx < 2 or ny < 2:
        raise TerrainError(f"DEM covers {xmax - xmin:.0f} × {ymax - ymin:.0f} m, too small for a {res} m grid")
    xc, yc = (xmin + xmax) / 2, (ymin + ymax) / 2
    return WorldGrid(frame, x_left_m=xc - nx * res / 2, y_top_m=yc + ny * res / 2, res_m=res, nx=nx, ny=ny)


def ortho_factor(dem_res_m: float, ortho_res_m: float) -> int:
    """Ortho pixels per DEM pixel along each axis, so the ortho grid nests in the DEM grid."""
    if not ortho_res_m > 0:
        raise TerrainError(f"terrain.ortho_resolution_m must be > 0, got {ortho_res_m}")
    return max(1, int(round(dem_res_m / ortho_res_m)))


def resample_dem(z_src, crs, transform, grid: WorldGrid) -> np.ndarray:
    """Bilinear resampling of a hole-free source DEM onto the world grid (north-up float32)."""
    out = np.full((grid.ny, grid.nx), np.nan, np.float32)
    reproject(
        z_src,
        out,
        src_transform=transform,
        src_crs=crs,
        src_nodata=np.nan,
        dst_transform=grid.transform,
        dst_crs=grid.frame.crs,
        dst_nodata=np.nan,
        resampling=Resampling.bilinear,
    )
    if np.isnan(out).any():
        # Only possible at the very rim for strongly curved footprints; fill like source holes.
        out, _ = fill_holes(out)
    return out


def _same_grid(ds, grid: WorldGrid) -> bool:
    return (
        ds.width == grid.nx
        and ds.height == grid.ny
        and ds.crs == grid.frame.crs
        and ds.transform.almost_equals(grid.transform, precision=1e-6)
    )


def _valid_mask(ds) -> np.ndarray:
    """The dataset's valid-pixel mask; all True without reading it when GDAL says every pixel is
    valid (no nodata, alpha or mask band: reading a 57-megapixel mask costs seconds)."""
    if all(MaskFlags.all_valid in flags for flags in ds.mask_flag_enums):
        return np.ones((ds.height, ds.width), bool)
    return ds.dataset_mask() > 0


def read_ortho(path, grid: WorldGrid):
    """Resample an RGB(A) orthophoto GeoTIFF onto ``grid``.

    Returns (rgb uint8 (H, W, 3), coverage fraction, valid mask (H, W) bool, already_on_grid)."""
    with _open(path, "orthophoto") as ds:
        if ds.count < 3:
            raise TerrainError(
                f"orthophoto file {path} has {ds.count} band(s); an RGB orthophoto needs 3 (or 4 with alpha)"
            )
        if ds.dtypes[0] not in ("uint8", "uint16"):
            raise TerrainError(f"orthophoto file {path} has sample type {ds.dtypes[0]}; expected uint8 or uint16 RGB")
        scale = 1.0 / 257.0 if ds.dtypes[0] == "uint16" else 1.0
        if _same_grid(ds, grid):
            rgb = ds.read([1, 2, 3])
            valid = _valid_mask(ds)
            on_grid = True
        else:
            rgb = np.zeros((3, grid.ny, grid.nx), np.float32)
            src_mask = ds.dataset_mask().astype(np.float32)
            for b in range(3):
                reproject(
                    rasterio.band(ds, b + 1),
                    rgb[b],
                    dst_transform=grid.transform,
                    dst_crs=grid.frame.crs,
                    resampling=Resampling.bilinear,
                    num_threads=os.cpu_count() or 1,
                )
            valid_f = np.zeros((grid.ny, grid.nx), np.float32)
            reproject(
                src_mask,
                valid_f,
                src_transform=ds.transform,
                src_crs=ds.crs,
                dst_transform=grid.transform,
                dst_crs=grid.frame.crs,
                resampling=Resampling.nearest,
                dst_nodata=0,
            )
            valid = valid_f > 0
            on_grid = False
    rgb = np.moveaxis(rgb, 0, -1)
    if rgb.dtype != np.uint8 or scale != 1.0:
        rgb = np.clip(rgb * scale, 0, 255).astype(np.uint8)
    coverage = float(valid.mean())
    if coverage == 0.0:
        raise TerrainError(f"orthophoto file {path} does not overlap the DEM's region at all")
    return np.ascontiguousarray(rgb), coverage, valid, on_grid


# ----------------------------------------------------------------------------------------------
# Putting it together


def load_region(
    dem_path, ortho_path=None, resolution_m=None, ortho_resolution_m=1.0, relief_resolution_m=None
) -> Region:
    """Load a DEM (and optionally an orthophoto) into the world frame."""
    from rfodg_jax.terrain.relief import shaded_relief

    z_src, crs, transform = read_dem_source(dem_path)
    z_src, n_filled = fill_holes(z_src)
    grid = world_grid_for(crs, transform, z_src.shape[1], z_src.shape[0], resolution_m)
    dem = resample_dem(z_src, crs, transform, grid)

    if ortho_path is not None:
        ogrid = grid.refined(ortho_factor(grid.res_m, ortho_resolution_m))
        rgb, coverage, valid, on_grid = read_ortho(ortho_path, ogrid)
        if coverage < 1.0:
            # Pixels the photo does not cover get the relief texture rather than black.
            relief = shaded_relief(dem, grid.res_m, out_shape=(ogrid.ny, ogrid.nx))
            rgb = np.where(valid[..., None], rgb, relief)
        return Region(
            grid,
            dem,
            ogrid,
            rgb,
            str(dem_path),
            str(ortho_path),
            n_filled,
            ortho_file=str(ortho_path) if on_grid and coverage == 1.0 else None,
            ortho_coverage=coverage,
        )

    res = grid.res_m if relief_resolution_m is None else relief_resolution_m
    ogrid = grid.refined(ortho_factor(grid.res_m, res))
    rgb = shaded_relief(dem, grid.res_m, out_shape=(ogrid.ny, ogrid.nx))
    return Region(grid, dem, ogrid, rgb, str(dem_path), None, n_filled)


# ----------------------------------------------------------------------------------------------
# Writing


def write_geotiff(path, data: np.ndarray, grid: WorldGrid, nodata=None):
    """Write a north-up (H, W) or (H, W, bands) array on ``grid`` as a tiled, compressed GeoTIFF.

    Written to a temporary name and renamed, so the file is complete or absent."""
    path = Path(path)
    arr = data[None] if data.ndim == 2 else np.moveaxis(data, -1, 0)
    profile = dict(
        driver="GTiff",
        width=grid.nx,
        height=grid.ny,
        count=arr.shape[0],
        dtype=arr.dtype.name,
        crs=grid.frame.crs,
        transform=grid.transform,
        nodata=nodata,
        tiled=True,
        blockxsize=256,
        blockysize=256,
        compress="deflate",
        predictor=2,
        num_threads="all_cpus",
        bigtiff="if_safer",
    )
    if arr.shape[0] == 3:
        profile["photometric"] = "RGB"
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as ds:
        ds.write(arr)


REGION_FILES = {"dem": "region/dem.tif", "ortho": "region/ortho.tif"}  # relative to the dataset


def write_region(region: Region, region_dir) -> dict:
    """Write region/dem.tif and region/ortho.tif; returns their paths relative to the dataset."""
    region_dir = Path(region_dir)
    region_dir.mkdir(parents=True, exist_ok=True)
    write_geotiff(region_dir / "dem.tif", region.dem_m, region.grid)
    if region.ortho_file is not None:
        with atomic_path(region_dir / "ortho.tif") as tmp:
            shutil.copyfile(region.ortho_file, tmp)
    else:
        write_geotiff(region_dir / "ortho.tif", region.ortho_rgb, region.ortho_grid)
    return dict(REGION_FILES)
