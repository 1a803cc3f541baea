"""The world frame and geodesy: local transverse Mercator centred on the region, WGS84 via pyproj.

World frame (docs/terrain.md): x = east, y = north in metres of a transverse-Mercator projection whose
origin is the region centre (scale 1, no false easting/northing), z = height above mean sea level
in metres (the DEM's vertical datum). Conversions run on the host in float64.
"""

from __future__ import annotations

import dataclasses
from functools import cached_property

import numpy as np
from pyproj import CRS, Transformer


@dataclasses.dataclass(frozen=True)
class WorldFrame:
    """Local transverse-Mercator frame with its origin at (origin_lat, origin_lon) on WGS84."""

    origin_lat: float
    origin_lon: float

    @property
    def proj(self) -> str:
        """PROJ string of the world CRS (recorded in the manifest and the region GeoTIFFs)."""
        return (
            f"+proj=tmerc +lat_0={self.origin_lat:.9f} +lon_0={self.origin_lon:.9f} +k=1 "
            "+x_0=0 +y_0=0 +datum=WGS84 +units=m +no_defs +type=crs"
        )

    @cached_property
    def crs(self) -> CRS:
        return CRS.from_proj4(self.proj)

    @cached_property
    def _to_wgs84(self) -> Transformer:
        return Transformer.from_crs(self.crs, CRS.from_epsg(4326), always_xy=True)

    @cached_property
    def _from_wgs84(self) -> Transformer:
        return Transformer.from_crs(CRS.from_epsg(4326), self.crs, always_xy=True)

    def to_wgs84(self, x_m, y_m):
        """World (x east, y north) metres → (lon_deg, lat_deg) float64 arrays."""
        lon, lat = self._to_wgs84.transform(np.asarray(x_m, np.float64), np.asarray(y_m, np.float64))
        return np.asarray(lon), np.asarray(lat)

    def from_wgs84(self, lon_deg, lat_deg):
        """(lon_deg, lat_deg) → world (x east, y north) metres, float64 arrays."""
        x, y = self._from_wgs84.transform(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
        return np.asarray(x), np.asarray(y)

    def to_dict(self) -> dict:
        return {"proj": self.proj, "origin_lat": self.origin_lat, "origin_lon": self.origin_lon}


def world_frame_for(crs, bounds) -> WorldFrame:
    """The world frame centred on a raster footprint given in ``crs`` as (left, bottom, right, top)."""
    from rasterio.warp import transform_bounds

    lon0, lat0, lon1, lat1 = transform_bounds(crs, "EPSG:4326", *bounds, densify_pts=21)
    # Rounded to 1e-7 deg (~1 cm) so the PROJ string is short and stable across platforms.
    return WorldFrame(origin_lat=round((lat0 + lat1) / 2, 7), origin_lon=round((lon0 + lon1) / 2, 7))
