import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import rasterio
from conftest import hills, write_tif
from rasterio.transform import from_origin

from rfodg_jax.core.errors import TerrainError
from rfodg_jax.core.heightfield import height_at
from rfodg_jax.terrain import default_region
from rfodg_jax.terrain import region as terrain


def test_taif_heights_match_rasterio_sampling(taif_dem):
    """h(x, y) of the world-frame grid against rasterio's own sampling of the source DEM at its
    pixel centres (where the sampled value is exact). Resampling a 1" grid (28.8 × 30.9 m) onto a
    28.8 m transverse-Mercator grid costs, on this steep escarpment (683-2334 m), about 0.6 m
    median, 1.8 m RMSE, 7 m at the 99th percentile (README, "Terrain")."""
    region = terrain.load_region(taif_dem)
    hf = region.heightfield()
    rng = np.random.default_rng(0)
    with rasterio.open(taif_dem) as ds:
        rows, cols = rng.integers(2, ds.height - 2, 4000), rng.integers(2, ds.width - 2, 4000)
        lon, lat = ds.xy(rows, cols)
        truth = np.array([v[0] for v in ds.sample(zip(lon, lat))], np.float64)
    x, y = region.frame.from_wgs84(lon, lat)
    x0, y0, x1, y1 = hf.bounds_m()
    ok = (x > x0 + 30) & (x < x1 - 30) & (y > y0 + 30) & (y < y1 - 30)
    assert ok.sum() > 3000
    h = np.asarray(height_at(hf, jnp.asarray(x[ok], jnp.float32), jnp.asarray(y[ok], jnp.float32)))
    err = np.abs(h - truth[ok])
    assert np.median(err) < 1.5
    assert np.sqrt(np.mean(err**2)) < 3.0
    assert np.percentile(err, 99) < 12.0
    assert region.frame.crs.is_projected and region.grid.res_m == pytest.approx(28.8 / 4)  # oversampled 4×
    assert abs(region.frame.origin_lon - 40.2247) < 1e-3 and abs(region.frame.origin_lat - 21.2861) < 1e-3


def test_projected_float_dem_with_holes_is_filled_and_counted(tmp_path):
    z = hills(60, 80, seed=1)
    z[20:24, 30:35] = np.nan  # a void
    z[40, 10] = -9999.0  # a nodata pixel
    dem = write_tif(
        tmp_path / "utm.tif", z, crs="EPSG:32637", transform=from_origin(500000, 2350000, 20, 20), nodata=-9999.0
    )
    region = terrain.load_region(dem)
    assert region.nodata_filled == 4 * 5 + 1
    assert np.isfinite(region.dem_m).all()
    assert region.grid.res_m == pytest.approx(20.0)
    # Filled values lie within the range of their surroundings.
    assert region.dem_m.min() >= np.nanmin(np.where(z == -9999, np.nan, z)) - 1
    assert region.source_ortho is None and region.ortho_rgb.dtype == np.uint8  # shaded relief


def test_int_dem_in_other_units_of_pixel(tmp_path):
    z = (hills(40, 50) * 1).astype(np.int16)
    dem = write_tif(tmp_path / "int.tif", z, nodata=-32768)
    region = terrain.load_region(dem, resolution_m=15.0)
    assert region.grid.res_m == 15.0
    assert abs(float(region.dem_m.mean()) - float(z.mean())) < 5


def test_ortho_in_another_crs_lands_on_the_right_pixels(tmp_path):
    """A white square painted at a known lon/lat in an EPSG:4326 orthophoto appears at that
    place of the world-frame ortho."""
    dem = write_tif(tmp_path / "dem.tif", hills(60, 90), transform=from_origin(40.0, 21.3, 1 / 3600, 1 / 3600))
    W, H = 900, 600  # 0.1" pixels ≈ 3 m
    rgb = np.full((3, H, W), 60, np.uint8)
    rgb[:, 300:320, 450:470] = 255
    ot = from_origin(40.0, 21.3, 0.1 / 3600, 0.1 / 3600)
    ortho = write_tif(tmp_path / "ortho.tif", rgb, transform=ot)
    region = terrain.load_region(dem, ortho, ortho_resolution_m=3.0)
    lon, lat = ot @ (460, 310)  # centre of the square
    x, y = region.frame.from_wgs84([lon], [lat])
    g = region.ortho_grid
    col, row = ~g.transform @ (x[0], y[0])
    assert region.ortho_rgb[int(row), int(col)].min() > 200
    bright = np.argwhere(region.ortho_rgb[..., 0] > 200)
    cy, cx = bright.mean(axis=0) + 0.5
    assert abs(cx - col) < 1.0 and abs(cy - row) < 1.0  # within one pixel
    assert region.ortho_coverage > 0.99


def test_region_files_are_geotiffs_in_the_world_crs(tmp_path):
    dem = write_tif(tmp_path / "dem.tif", hills(30, 40))
    region = terrain.load_region(dem)
    files = terrain.write_region(region, tmp_path / "out" / "region")
    with rasterio.open(tmp_path / "out" / files["dem"]) as ds:
        assert ds.crs == region.frame.crs and ds.count == 1 and ds.dtypes[0] == "float32"
        np.testing.assert_allclose(ds.read(1), region.dem_m)
        assert ds.transform.almost_equals(region.grid.transform)
    with rasterio.open(tmp_path / "out" / files["ortho"]) as ds:
        assert ds.crs == region.frame.crs and ds.count == 3


@pytest.mark.parametrize("case", ["missing", "no_crs", "all_nodata", "bands", "not_raster"])
def test_bad_dem_is_refused_with_the_file_named(tmp_path, case):
    p = tmp_path / f"{case}.tif"
    if case == "no_crs":
        write_tif(p, hills(10, 10), crs=None)
    elif case == "all_nodata":
        write_tif(p, np.full((10, 10), -32768, np.int16), nodata=-32768)
    elif case == "bands":
        write_tif(p, np.stack([hills(10, 10)] * 3))
    elif case == "not_raster":
        p.write_text("this is not a GeoTIFF")
    with pytest.raises(TerrainError) as e:
        terrain.load_region(p)
    msg = str(e.value)
    assert str(p) in msg
    assert {
        "missing": "not found",
        "no_crs": "no coordinate reference system",
        "all_nodata": "nodata",
        "bands": "3 bands",
        "not_raster": "not a raster",
    }[case] in msg


def test_heightfield_matches_mujoco_ray_on_grid_lines(sim):
    """The MJX heightfield and the JAX height query describe the same surface: MuJoCo's mj_ray
    hits the hfield at h(x, y) at grid nodes and along grid lines (inside a cell MuJoCo's two
    triangles and the bilinear patch differ by at most a quarter of the cell's twist)."""
    hf, mj = sim["hf"], sim["mj"]
    data = mujoco.MjData(mj)
    mujoco.mj_forward(mj, data)
    z = np.asarray(hf.z_m)
    rng = np.random.default_rng(1)
    ny, nx = z.shape
    errs = []
    for _ in range(300):
        i, j = rng.integers(1, nx - 2), rng.integers(1, ny - 2)
        fu = rng.uniform(0, 1) if rng.uniform() < 0.5 else 0.0  # along a grid row, or at a node
        x = float(hf.x0_m) + (i + fu) * float(hf.dx_m)
        # a hair off the grid row: a ray exactly on a triangle edge can slip through mj_ray's hfield
        # test to the base box (seen with the UTM grid kept, where node rows are exact binary numbers)
        y = float(hf.y0_m) + (j + 1e-5) * float(hf.dy_m)
        geomid = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(mj, data, np.array([x, y, 5000.0]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
        assert dist > 0, "ray missed the terrain"
        errs.append((5000.0 - dist) - float(height_at(hf, jnp.float32(x), jnp.float32(y))))
    assert np.max(np.abs(errs)) < 2e-2  # float32 heights of ~1000 m


def test_default_region_mimics_the_paper_region(default_region):
    dem, ortho = default_region
    with rasterio.open(dem) as ds:
        assert ds.crs.to_epsg() == 4326 and ds.shape == (155, 415) and ds.dtypes[0] == "int16"
        assert ds.transform.c == pytest.approx(40.1671) and ds.transform.f == pytest.approx(21.3076)
        assert ds.transform.a == pytest.approx(0.000277778)
        z = ds.read(1, masked=True)
        assert 0 < z.mask.sum() < 500  # a few SRTM-like voids
        assert 700 <= z.min() <= 800 and 1050 <= z.max() <= 1300
    with rasterio.open(ortho) as ds:
        assert ds.count == 3 and ds.res[0] <= 1.03  # 1 m, rounded to nest 7 pixels in each 7.2 m DEM pixel
    region = terrain.load_region(dem, ortho)
    assert region.ortho_file == str(ortho)  # already on the world grid: used as is
    assert region.nodata_filled == int(z.mask.sum())
    # Texture: strong local contrast at the metre scale, as SIFT needs.
    patch = region.ortho_rgb[2000:2256, 6000:6256].astype(np.float32).mean(-1)
    assert np.std(np.diff(patch, axis=1)) > 8


def test_default_region_is_deterministic():
    np.testing.assert_array_equal(default_region.synthetic_dem(), default_region.synthetic_dem())
    dem = default_region.synthetic_dem()[:20, :30].astype(np.float32)
    a = default_region.synthetic_ortho(dem, 28.8, 8)
    b = default_region.synthetic_ortho(dem, 28.8, 8)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (160, 240, 3)


def test_orthophoto_strips_staged_in_reused_aligned_buffers_are_the_same_image(monkeypatch):
    """The strips' fields reach XLA through per-thread 64-byte-aligned buffers, reused strip after
    strip (so XLA need not copy them into fresh memory): a staged array is aligned, equal to its
    source and, for the next strip, the same buffer; the image over several strips on the worker
    threads is the image made without staging."""
    src = np.random.default_rng(0).random((256, 333), dtype=np.float32)
    a = default_region._staged("test-slot", src)
    assert a.ctypes.data % 64 == 0 and a.dtype == src.dtype
    np.testing.assert_array_equal(a, src)
    b = default_region._staged("test-slot", src[::-1].copy())
    assert b.ctypes.data == a.ctypes.data  # the same buffer, refilled
    np.testing.assert_array_equal(b, src[::-1])
    dem = default_region.synthetic_dem()[:80, :60].astype(np.float32)  # 640 rows at ×8: three strips
    staged = default_region.synthetic_ortho(dem, 28.8, 8)
    monkeypatch.setattr(default_region, "_staged", lambda slot, x: x)
    np.testing.assert_array_equal(staged, default_region.synthetic_ortho(dem, 28.8, 8))
    assert staged.shape == (640, 480, 3) and staged.std() > 5


@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
@pytest.mark.parametrize("factor", [7, 10, 23])
def test_orthophoto_resized_rows_are_the_whole_images_rows(factor, interpolation):
    """The default orthophoto is made strip by strip (bitwise the whole-image fields): a strip of
    an integer-factor cv2.resize made from the source rows around it equals the whole image's."""
    import cv2

    flag = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}[interpolation]
    src = np.random.default_rng(factor).random((23, 37), dtype=np.float32)
    whole = cv2.resize(src, (37 * factor, 23 * factor), interpolation=flag)
    H = whole.shape[0]
    for strip in (5, 64, 100):
        for r0 in range(0, H, strip):
            r1 = min(H, r0 + strip)
            got = default_region.resized_rows(src, factor, r0, r1, flag)
            np.testing.assert_array_equal(got, whole[r0:r1], err_msg=f"rows {r0}:{r1} of ×{factor}")


def test_orthophoto_fields_by_strips_are_the_whole_fields():
    """Value noise, fractal noise (made at full and at reduced resolution), blurred impulses and
    the grain, strip by strip, against the whole-image computations they replace."""
    import math

    import cv2

    shape = (700, 450)
    strips = [(r0, min(shape[0], r0 + 256)) for r0 in range(0, shape[0], 256)]

    def check(rows, whole):
        for r0, r1 in strips:
            np.testing.assert_array_equal(rows(r0, r1), whole[r0:r1])

    check(default_region._noise_rows(104, shape, 7).rows, default_region.value_noise(104, shape, 7))
    for cell, octaves in ((48, 4), (160, 3)):  # s = 1 (full-size octaves) and s = 10 (one upsampling)
        check(default_region._FbmRows(103, shape, cell, octaves).rows, default_region.fbm(103, shape, cell, octaves))
    n_px = shape[0] * shape[1]
    for seed, density, sigma, amp in ((201, 0.01, 0.9, -150.0), (204, 0.002, 3.0, -260.0)):
        count = int(n_px * density)
        idx = (default_region._uniform(seed, count).astype(np.float64) * n_px).astype(np.int64)
        imp = np.zeros(n_px, np.float32)
        imp[idx] = 0.5 + default_region._uniform(seed + 1000, count)
        whole = cv2.GaussianBlur(imp.reshape(shape), (0, 0), sigma)
        whole *= amp * (2 * math.pi * sigma**2) ** 0.5
        check(default_region._BlobRows(seed, density, sigma, amp, shape).rows, whole)
    grain = default_region._bytes(301, n_px).reshape(shape)
    check(lambda r0, r1: default_region._byte_rows(301, shape[1], r0, r1), grain)


def test_orthophoto_tracks_and_buildings_drawn_by_strips_are_the_whole_drawing():
    rng = np.random.default_rng(3)
    H, W = 1500, 2600
    ok = rng.random((H // 40 + 1, W // 40 + 1)).repeat(40, 0).repeat(40, 1)[:H, :W] > 0.5
    ops = default_region._tracks_and_buildings(ok)
    assert sum(op[0] == "track" for op in ops) > 0 and sum(op[0] == "fill" for op in ops) > 50
    base = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    whole = base.copy()
    default_region._draw(whole, ops)
    m = default_region.DRAW_MARGIN
    for r0 in range(0, H, 300):
        r1 = min(H, r0 + 300)
        a, b = max(0, r0 - m), min(H, r1 + m)
        buf = np.zeros((b - a, W, 3), np.uint8)  # the margin rows' pixels do not matter
        buf[r0 - a : r1 - a] = base[r0:r1]
        default_region._draw(buf, ops, a)
        np.testing.assert_array_equal(buf[r0 - a : r1 - a], whole[r0:r1], err_msg=f"rows {r0}:{r1}")


def test_orthophoto_written_by_strips_is_write_geotiffs_file(tmp_path):
    """The default region's orthophoto is written strip by strip as it is made; the file is byte
    for byte the one write_geotiff writes (the job copies it into every dataset as region/ortho.tif)."""
    dem = write_tif(tmp_path / "dem.tif", hills(30, 40))
    grid = terrain.load_region(dem).grid.refined(7)
    rgb = np.random.default_rng(0).integers(0, 256, (grid.ny, grid.nx, 3), dtype=np.uint8)
    rgb[:, : grid.nx // 2] //= 8  # some compressible content
    terrain.write_geotiff(tmp_path / "whole.tif", rgb, grid)
    with default_region.GeoTiffRows(tmp_path / "strips.tif", grid, 3, "uint8") as tif:
        for r0 in range(0, grid.ny, 100):
            tif.put(r0, rgb[r0 : r0 + 100])
    assert (tmp_path / "strips.tif").read_bytes() == (tmp_path / "whole.tif").read_bytes()
