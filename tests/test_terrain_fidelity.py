"""Terrain fidelity to the source: the world grid's heights (bilinear, as terrain_elevation and every
terrain query take them) against the *source* DEM sampled independently (rasterio reads it, the
points are reprojected with PROJ, SciPy interpolates: rfodg_jax.evaluation.raster, no code shared
with the terrain path), at random true positions. Target (issue 18): ≤ 0.3 m RMSE on the real Taif
SRTM DEM and on a projected (UTM) DEM with realistic roughness."""

import numpy as np
import pytest
from conftest import rough_terrain, write_tif
from rasterio.transform import from_origin

from rfodg_jax.core.heightfield import height_at
from rfodg_jax.evaluation.raster import sample_bilinear
from rfodg_jax.terrain.region import load_region, world_grid_for
from rfodg_jax.terrain.world_frame import LOCAL_TM, SOURCE_PROJECTION, WorldFrame

# UTM zone 37N near the Taif escarpment (lon ≈ 40.2°, 1.2° east of the central meridian 39°)
UTM37 = "EPSG:32637"
E0, N0 = 624_000.0, 2_355_000.0


def _rmse_vs_source(region, src_path, n=20000, seed=0):
    g = region.grid
    x0, y0, x1, y1 = g.bounds_m
    rng = np.random.default_rng(seed)
    pad = 2 * g.res_m
    x = rng.uniform(x0 + pad, x1 - pad, n)
    y = rng.uniform(y0 + pad, y1 - pad, n)
    lon, lat = region.frame.to_wgs84(x, y)
    ref = sample_bilinear(src_path, lon, lat, crs="EPSG:4326")
    ours = np.asarray(height_at(region.heightfield(), np.float32(x), np.float32(y)), np.float64)
    e = ours - ref
    assert np.isfinite(e).all()
    return float(np.sqrt(np.mean(e**2))), float(np.abs(e).max())


def test_taif_srtm_heights_follow_the_source_within_0_3_m(taif_dem):
    region = load_region(taif_dem)
    assert region.frame.kind == LOCAL_TM  # a geographic DEM: resampled, oversampled 4×
    assert region.resampling["oversample"] == 4 and region.grid.res_m == pytest.approx(7.2)
    rmse, worst = _rmse_vs_source(region, taif_dem)
    print(f"Taif SRTM: RMSE {rmse:.3f} m, max {worst:.2f} m at {region.grid.res_m} m")
    assert rmse <= 0.3
    # without oversampling the double interpolation loses the escarpment's relief (≈ 1 m RMSE):
    # the measurement above can fail
    coarse = load_region(taif_dem, oversample=1)
    assert _rmse_vs_source(coarse, taif_dem)[0] > 0.6


def test_a_utm_dem_keeps_its_own_grid_and_heights(tmp_path):
    res = 30.0
    z = rough_terrain(160, 200, res, seed=3)
    path = write_tif(tmp_path / "utm.tif", z, crs=UTM37, transform=from_origin(E0, N0, res, res))
    region = load_region(path)
    g, f = region.grid, region.frame
    assert f.kind == SOURCE_PROJECTION and (g.nx, g.ny, g.res_m) == (200, 160, res)
    assert region.resampling["method"].startswith("none")
    np.testing.assert_array_equal(region.dem_m, z)  # not resampled at all
    # the world origin is the source pixel corner nearest the centre, by PROJ's own inverse
    from pyproj import Transformer

    e_c, n_c = E0 + 100 * res, N0 - 80 * res
    lon, lat = Transformer.from_crs(UTM37, "EPSG:4326", always_xy=True).transform(e_c, n_c)
    assert f.false_origin_m == (e_c, n_c)
    assert (f.origin_lon, f.origin_lat) == pytest.approx((lon, lat), abs=1e-8)
    # world points are the UTM grid shifted: independent round trip through the source CRS
    x = np.array([-1234.5, 0.0, 2000.25])
    y = np.array([700.0, 0.0, -1500.75])
    wl, wt = f.to_wgs84(x, y)
    ul, ut = Transformer.from_crs(UTM37, "EPSG:4326", always_xy=True).transform(x + e_c, y + n_c)
    np.testing.assert_allclose(wl, ul, atol=1e-9)
    np.testing.assert_allclose(wt, ut, atol=1e-9)
    # the manifest's record: UTM's scale and convergence 1.2° off its central meridian
    d = f.to_dict()
    assert d["kind"] == SOURCE_PROJECTION and d["source_crs"] == UTM37
    assert 0.9997 < d["scale_factor_at_origin"] < 0.9999 and 0.3 < d["grid_convergence_deg_at_origin"] < 0.5
    assert WorldFrame.from_dict(d).crs == f.crs
    rmse, worst = _rmse_vs_source(region, path)
    print(f"UTM 30 m: RMSE {rmse:.4f} m, max {worst:.3f} m")
    assert rmse <= 0.3 and worst < 0.01  # float32 of the same bilinear surface


def test_a_coarse_projected_dem_at_another_resolution_is_resampled_in_its_own_frame(tmp_path):
    res = 90.0  # the 90 m UTM case, asked onto a 30 m grid: resampled, no reprojection
    z = rough_terrain(80, 100, res, relief_m=600.0, seed=5)
    path = write_tif(tmp_path / "utm90.tif", z, crs=UTM37, transform=from_origin(E0, N0, res, res))
    region = load_region(path, resolution_m=30.0)
    assert region.frame.kind == SOURCE_PROJECTION and region.grid.res_m == 30.0
    rmse, worst = _rmse_vs_source(region, path)
    print(f"UTM 90 m on a 30 m grid: RMSE {rmse:.3f} m, max {worst:.2f} m")
    assert rmse <= 0.3


def test_a_geographic_dem_with_realistic_roughness_follows_the_source(tmp_path):
    z = rough_terrain(150, 220, 30.0, relief_m=400.0, seed=7)  # mean slope 22°, as Taif's 23°
    path = write_tif(tmp_path / "geo.tif", z, transform=from_origin(40.0, 21.3, 1 / 3600, 1 / 3600))
    region = load_region(path)
    rmse, _ = _rmse_vs_source(region, path)
    assert region.frame.kind == LOCAL_TM and rmse <= 0.3


def test_oversampling_stops_at_the_node_budget(tmp_path, monkeypatch, caplog):
    from rfodg_jax.terrain import region as region_mod

    monkeypatch.setattr(region_mod, "MAX_OVERSAMPLED_NODES", 20_000)
    z = rough_terrain(60, 80, 30.0)
    path = write_tif(tmp_path / "geo.tif", z, transform=from_origin(40.0, 21.3, 1 / 3600, 1 / 3600))
    from rfodg_jax.terrain.region import read_dem_source

    zz, crs, tr = read_dem_source(path)
    g = world_grid_for(crs, tr, zz.shape[1], zz.shape[0], oversample=4)
    assert g.nx * g.ny <= 20_000 and g.res_m > 10  # lowered to 2× (≈ 14 m), not 4× (≈ 7 m)
    assert "terrain.oversample lowered from 4 to" in caplog.text
