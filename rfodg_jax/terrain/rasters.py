"""Opening a GeoTIFF (or any raster GDAL reads) that is to be placed in the world frame: one clear
error naming the file for what cannot be (missing, not a raster, no CRS, a rotated geotransform).
Shared by the elevation rasters (:mod:`.region`) and the orthophotos (:mod:`.imagery`)."""

from __future__ import annotations

from pathlib import Path

import rasterio

from rfodg_jax.core.errors import TerrainError


def open_raster(path, what: str):
    """The open rasterio dataset at ``path``; ``what`` ("DEM", "DSM", "orthophoto") names it in errors."""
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
