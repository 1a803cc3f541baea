"""Regions larger than the device (rfodg_jax/terrain/tiles.py): byte accounting, the tile plan,
flights to tiles, and windowed loads that are bitwise the whole-region load on their windows, read
from synthesized VRT mosaics of many small GeoTIFF tiles and from single GeoTIFFs."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from pyproj import Transformer

from rfodg_jax.core.errors import ConfigError, TerrainError
from rfodg_jax.core.heightfield import make_heightfield
from rfodg_jax.flights.parametric import Parametric, basis_from_normal, position
from rfodg_jax.flights.waypoint_path import stack_paths
from rfodg_jax.render import raymarch
from rfodg_jax.render.texture import make_texture, mip_levels, texture_of
from rfodg_jax.terrain import imagery, tiles
from rfodg_jax.terrain.region import WorldGrid, load_region
from rfodg_jax.terrain.world_frame import WorldFrame

UTM = "EPSG:32637"
ARC = 1 / 3600


def nbytes(tree) -> int:
    return int(sum(x.nbytes for x in jax.tree_util.tree_leaves(tree)))


# ----------------------------------------------------------------------------------------------
# Synthesized regions (real GeoTIFF tiles + a VRT mosaic written by tiles.write_vrt)


@pytest.fixture(scope="module")
def utm_region(tmp_path_factory):
    """A UTM DEM (kept grid, 10 m, 120 × 120 px as 3 × 3 tiles, a nodata hole) and an RGB orthophoto
    (2 m, 600 × 600 px as 4 × 4 tiles), each as a VRT mosaic and as one GeoTIFF."""
    d = tmp_path_factory.mktemp("utm_region")
    e0, n0 = 400000.0, 2360000.0
    dem = tiles.synthesize_mosaic(
        d, "dem", "dem", UTM, e0, n0, 10.0, 120, 120, 40, single=True, holes=[(50, 53, 70, 74)]
    )
    ortho = tiles.synthesize_mosaic(d, "ortho", "rgb", UTM, e0, n0, 2.0, 600, 600, 150, single=True)
    return {"dem": dem, "ortho": ortho, "kw": {"ortho_resolution_m": 2.0}}


@pytest.fixture(scope="module")
def geo_region(tmp_path_factory):
    """A geographic DEM (1", 48 × 48 px as 2 × 2 tiles, a hole: resampled onto a local TM), a DSM in
    another pixel size, and a UTM orthophoto covering part of it (the rest gets shaded relief)."""
    d = tmp_path_factory.mktemp("geo_region")
    mpu = 30.0 / ARC
    dem = tiles.synthesize_mosaic(
        d, "dem", "dem", "EPSG:4326", 40.0, 21.3, ARC, 48, 48, 24, metres_per_unit=mpu, holes=[(20, 22, 30, 31)]
    )
    dsm = tiles.synthesize_mosaic(
        d, "dsm", "dem", "EPSG:4326", 40.0 - 4 * ARC, 21.3 + 4 * ARC, 0.8 * ARC, 70, 70, 70, metres_per_unit=mpu, seed=3
    )
    e, n = Transformer.from_crs("EPSG:4326", UTM, always_xy=True).transform(40.0 + 6 * ARC, 21.3 - 6 * ARC)
    ortho = tiles.synthesize_mosaic(d, "ortho", "rgb", UTM, round(e), round(n), 2.0, 560, 520, 200)
    return {"dem": dem, "dsm": dsm, "ortho": ortho, "kw": {"ortho_resolution_m": 2.0}}


# ----------------------------------------------------------------------------------------------
# (1) Device bytes


@pytest.mark.parametrize("ny, nx, f", [(7, 5, 3), (33, 64, 2), (2, 9, 1), (50, 17, 5)])
def test_device_bytes_are_the_arrays_bytes(ny, nx, f):
    rng = np.random.default_rng(ny * nx)
    hf = make_heightfield(rng.normal(size=(ny, nx)).astype(np.float32), 0.0, 0.0, 2.0, 2.0)
    tex = make_texture(rng.integers(0, 256, (ny * f, nx * f, 3), dtype=np.uint8), 0.0, 0.0, 2.0 / f)
    scene = raymarch.make_scene(hf, tex)
    assert nbytes(hf) == tiles.heightfield_bytes(ny, nx)
    assert nbytes(tex) == tiles.texture_bytes(ny * f, nx * f)
    assert scene.z_lo_pyr.shape[0] == tiles.scene_levels(ny, nx)
    assert nbytes(scene) == nbytes(hf) + nbytes(tex) + tiles.scene_pyramid_bytes(ny, nx)
    want = nbytes(scene) + nbytes(hf) + 4 * ny * nx  # + the DEM heightfield (DSM jobs) + the MJX hfield copy
    assert tiles.window_device_bytes(ny, nx, f, dsm=True) == want
    assert tiles.window_device_bytes(ny, nx, f, render=False, physics_hfield=False) == nbytes(hf) + nbytes(tex)


class _Device:
    def __init__(self, platform, stats):
        self.platform, self._stats = platform, stats

    def memory_stats(self):
        if isinstance(self._stats, Exception):
            raise self._stats
        return self._stats


def test_device_memory_cap():
    assert tiles.device_memory_cap(0.5) == 500_000_000
    assert tiles.device_memory_cap(None, device=_Device("cpu", {"bytes_limit": 10**9})) is None
    assert tiles.device_memory_cap(None, 0.5, device=_Device("gpu", {"bytes_limit": 8 * 10**9})) == 4 * 10**9
    assert tiles.device_memory_cap(None, device=_Device("gpu", None)) is None
    assert tiles.device_memory_cap(None, device=_Device("gpu", RuntimeError("no stats"))) is None
    if jax.default_backend() == "cpu":
        assert tiles.device_memory_cap() is None  # no tiling on a CPU
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match=r"terrain\.device_memory_gb"):
            tiles.device_memory_cap(bad)
    with pytest.raises(ConfigError, match=r"terrain\.device_memory_fraction"):
        tiles.device_memory_cap(None, 1.5)


# ----------------------------------------------------------------------------------------------
# (2) The tile plan


def grid_of(nx=400, ny=320, res=5.0) -> WorldGrid:
    return WorldGrid(WorldFrame(21.3, 40.0), x_left_m=-1000.0, y_top_m=800.0, res_m=res, nx=nx, ny=ny)


def check_plan(plan: tiles.TilePlan):
    g = plan.grid
    count = np.zeros((g.ny, g.nx), int)
    for t in plan.tiles:
        r0, r1, c0, c1 = t.core
        count[r0:r1, c0:c1] += 1
        w0, w1, v0, v1 = t.window
        assert 0 <= w0 <= r0 < r1 <= w1 <= g.ny and 0 <= v0 <= c0 < c1 <= v1 <= g.nx
        assert t.window_shape == plan.window_shape  # one shape: one compiled program for every tile
        cb, wb = plan.core_bounds_m(t), plan.window_bounds_m(t)
        for side, reach in enumerate((cb[0] - wb[0], cb[1] - wb[1], wb[2] - cb[2], wb[3] - cb[3])):
            at_edge = (v0 == 0, w1 == g.ny, v1 == g.nx, w0 == 0)[side]
            assert at_edge or reach >= plan.halo_m - 1e-9
        assert plan.tiles[t.index] is t and t.index == t.row * plan.cols + t.col
    assert (count == 1).all()  # the cores partition the grid
    assert plan.cap_bytes is None or plan.window_bytes <= plan.cap_bytes
    sy, sx = plan.window_shape
    assert plan.window_bytes == tiles.window_device_bytes(sy, sx, plan.ortho_factor)


def test_one_tile_when_the_region_fits():
    g = grid_of()
    for cap in (None, tiles.window_device_bytes(g.ny, g.nx, 4)):
        plan = tiles.plan_tiles(g, 4, cap, halo_m=150.0)
        assert len(plan) == 1 and plan.tiles[0].core == plan.tiles[0].window == (0, g.ny, 0, g.nx)
        check_plan(plan)


def test_several_tiles_under_a_small_cap_the_largest_that_fit():
    g = grid_of()
    whole = tiles.window_device_bytes(g.ny, g.nx, 4)
    cap = whole // 7
    plan = tiles.plan_tiles(g, 4, cap, halo_m=150.0, balance=False)
    check_plan(plan)
    assert len(plan) > 4 and plan.halo_nodes == int(np.ceil(150.0 / 5.0 + 0.5))
    T, H = plan.tile_nodes, plan.halo_nodes
    grown = tiles.window_device_bytes(min(g.ny, T + 1 + 2 * H), min(g.nx, T + 1 + 2 * H), 4)
    assert grown > cap  # the largest core whose window fits
    balanced = tiles.plan_tiles(g, 4, cap, halo_m=150.0)
    check_plan(balanced)
    assert (balanced.rows, balanced.cols) == (plan.rows, plan.cols) and balanced.tile_nodes <= T
    aligned = tiles.plan_tiles(g, 4, cap, halo_m=150.0, align_nodes=8)
    check_plan(aligned)
    assert aligned.tile_nodes % 8 == 0 and aligned.halo_nodes % 8 == 0
    for t in aligned.tiles:
        w0, w1, v0, v1 = t.window
        assert (w0 % 8 == 0 or w1 == g.ny) and (v0 % 8 == 0 or v1 == g.nx)
    assert tiles.plan_tiles(g, 4, cap, halo_m=150.0) == balanced  # deterministic
    strip = grid_of(nx=2000, ny=40)  # a window spans the strip's width: one row of cores over it
    thin = tiles.plan_tiles(strip, 4, tiles.window_device_bytes(strip.ny, strip.nx, 4) // 5, halo_m=150.0)
    check_plan(thin)
    assert thin.rows == 1 and thin.cols > 1 and all(t.core[:2] == (0, 40) for t in thin.tiles)
    with pytest.raises(ConfigError, match=r"terrain.device_memory_gb or lower terrain.tile_halo_m"):
        tiles.plan_tiles(g, 4, tiles.window_device_bytes(40, 40, 4), halo_m=150.0)


def test_aligned_windows_keep_the_regions_mip_texels():
    """align_nodes = 2^k / gcd(2^k, f): a window's mip levels ≤ k are the region's texels there."""
    f, k = 3, 4
    a = 2**k // np.gcd(2**k, f)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (70 * f, 90 * f, 3), dtype=np.uint8)
    whole = mip_levels(rgb)
    r0, c0, h, w = 2 * a, 3 * a, 2 * a + 5, 2 * a + 7  # an aligned start, any size
    part = mip_levels(rgb[r0 * f : (r0 + h) * f, c0 * f : (c0 + w) * f])
    for j in range(k + 1):
        s = 2**j
        hh, ww = (h * f) // s, (w * f) // s  # whole texels: the partial ones at the far edges differ
        a0, b0 = r0 * f // s, c0 * f // s
        np.testing.assert_array_equal(part[j][:hh, :ww], whole[j][a0 : a0 + hh, b0 : b0 + ww])


# ----------------------------------------------------------------------------------------------
# (3) Flights to tiles


def test_every_flight_goes_to_one_tile_whose_window_holds_it():
    g = grid_of()
    plan = tiles.plan_tiles(g, 4, tiles.window_device_bytes(g.ny, g.nx, 4) // 7, halo_m=150.0)
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = g.bounds_m
    c = rng.uniform([x0 - 50, y0 - 50], [x1 + 50, y1 + 50], (500, 2))  # some centres past the edge
    half = rng.uniform(0, 150.0 - 2 * g.res_m, (500, 2))
    b = np.concatenate([c - half, c + half], axis=1)
    groups = tiles.group_flights(plan, b)
    assert len(groups) == len(plan)
    assert np.array_equal(np.sort(np.concatenate(groups)), np.arange(500))  # each flight exactly once
    clipped = tiles._clip_to_region(g, b)
    for t, idx in zip(plan.tiles, groups):
        assert np.all(np.diff(idx) > 0)
        wx0, wy0, wx1, wy1 = plan.window_bounds_m(t)
        cx0, cy0, cx1, cy1 = plan.core_bounds_m(t)
        bc = clipped[idx]
        assert np.all((bc[:, 0] >= wx0) & (bc[:, 1] >= wy0) & (bc[:, 2] <= wx1) & (bc[:, 3] <= wy1))
        cx, cy = (b[idx, 0] + b[idx, 2]) / 2, (b[idx, 1] + b[idx, 3]) / 2
        inner = (cx > x0) & (cx < x1) & (cy > y0) & (cy < y1)
        assert np.all((cx[inner] >= cx0) & (cx[inner] <= cx1) & (cy[inner] >= cy0) & (cy[inner] <= cy1))
    again = tiles.group_flights(plan, b)
    assert all(np.array_equal(a, z) for a, z in zip(groups, again))

    big = b.copy()
    big[17] = [-400.0, -300.0, 400.0, 300.0]  # 800 m across: more than any window holds with a 150 m halo
    with pytest.raises(TerrainError, match=r"flight 1017 \(index 17\) does not fit.*terrain.tile_halo_m") as e:
        tiles.group_flights(plan, big, flight_ids=1000 + np.arange(500))
    need = tiles.required_halo_m(plan, big)
    assert f"A halo of at least {int(np.ceil(need))} m holds them all" in str(e.value)
    # a halo from required_halo_m holds every flight (given a cap that fits it)
    for div in (2, 3):
        roomy = tiles.plan_tiles(g, 4, tiles.window_device_bytes(g.ny, g.nx, 4) // div, halo_m=need)
        assert len(roomy) > 1
        assert sum(len(i) for i in tiles.group_flights(roomy, big)) == 500
    edge = b.copy()
    edge[:, [0, 1]] -= 300.0  # wide margins past the region's west and south edges: cut to the region
    fit = tiles.plan_tiles(g, 4, tiles.window_device_bytes(g.ny, g.nx, 4) // 3, halo_m=tiles.required_halo_m(g, edge))
    assert sum(len(i) for i in tiles.group_flights(fit, edge)) == 500
    # one tile: nothing is checked, everything fits
    one = tiles.plan_tiles(g, 4, None, halo_m=0.0)
    assert np.array_equal(tiles.group_flights(one, big)[0], np.arange(500))


def test_path_bounds_of_parametric_flights_hold_the_path():
    n = 6
    rng = np.random.default_rng(5)
    kinds, vs1, vs2, ns = [], [], [], []
    for i in range(n):
        tilt, az, heading = np.radians(rng.uniform(0, 15)), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        nrm = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], np.float32)
        nn, v1, v2 = (np.asarray(v) for v in basis_from_normal(nrm, heading))
        kinds.append(i % 2)
        ns.append(nn), vs1.append(v1), vs2.append(v2)
    trajs = Parametric(
        kind=np.array(kinds, np.int32),
        center_m=rng.uniform(-500, 500, (n, 3)).astype(np.float32),
        normal=np.array(ns, np.float32),
        v1=np.array(vs1, np.float32),
        v2=np.array(vs2, np.float32),
        radius_m=rng.uniform(40, 150, n).astype(np.float32),
        omega_radps=rng.uniform(0.03, 0.1, n).astype(np.float32),
    )
    durations = np.where(np.arange(n) < 3, 1e6, rng.uniform(5, 40, n))  # whole loops, then parts of one
    b = tiles.path_bounds_m(trajs, durations)
    bm = tiles.path_bounds_m(trajs, durations, margin_m=np.arange(n) * 10.0)
    assert np.allclose(bm - b, np.stack([-np.arange(n) * 10.0] * 2 + [np.arange(n) * 10.0] * 2, axis=1))
    T = np.minimum(durations, 2 * np.pi / trajs.omega_radps.astype(np.float64))
    times = (T[:, None] * np.linspace(0, 1, 20001)[None]).astype(np.float32)
    p = np.asarray(jax.jit(jax.vmap(jax.vmap(position, (None, 0))))(trajs, times))  # the project's p(t), (n, S, 3)
    lo, hi = p[..., :2].min(1), p[..., :2].max(1)
    assert np.all(b[:, :2] <= lo + 1e-3) and np.all(b[:, 2:] >= hi - 1e-3)
    assert np.all(lo - b[:, :2] < 0.02) and np.all(b[:, 2:] - hi < 0.02)  # tight


def test_path_bounds_of_missions_hold_the_path():
    rng = np.random.default_rng(8)
    paths = []
    for k in (3, 7, 1):
        breaks = np.r_[0.0, np.cumsum(rng.uniform(2, 12, k))]
        coef = np.zeros((k, 6, 3))
        coef[:, :, :2] = rng.normal(0, 1, (k, 6, 2)) * np.array([1e-4, 1e-3, 1e-2, 0.1, 3.0, 0])[:, None]
        coef[:, -1, :2] = rng.uniform(-300, 300, (k, 2))
        coef[:, -1, 2] = 900.0
        paths.append({
            "breaks_s": breaks,
            "coef_m": coef,
            "yaw_breaks_s": np.array([0.0, breaks[-1]]),
            "yaw_coef": np.zeros((1, 4)),
            "duration_s": breaks[-1],
        })  # fmt: skip
    batch = stack_paths(paths)
    cut = np.array([1e9, 0.6 * paths[1]["duration_s"], 1e9])
    b = tiles.path_bounds_m(batch, cut)
    for i, p in enumerate(paths):
        pts = []
        end = min(p["duration_s"], cut[i])
        for j in range(len(p["coef_m"])):
            t0, t1 = p["breaks_s"][j], min(p["breaks_s"][j + 1], end)
            if t0 >= end and j > 0:
                break
            t = np.linspace(0, max(t1 - t0, 0), 4001)
            c = np.asarray(batch.coef_m[i, j], np.float64)
            x = sum(c[q][None, :2] * t[:, None] ** (5 - q) for q in range(6))
            pts.append(x)
        pts = np.concatenate(pts)
        lo, hi = pts.min(0), pts.max(0)
        assert np.all(b[i, :2] <= lo + 1e-6) and np.all(b[i, 2:] >= hi - 1e-6)
        assert np.all(lo - b[i, :2] < 1.0) and np.all(b[i, 2:] - hi < 1.0)


def test_ground_reach():
    assert tiles.ground_reach_m(100.0, 45.0, 1e4) == pytest.approx(100.0)
    assert tiles.ground_reach_m(100.0, 0.0, 1e4) == pytest.approx(0.0)
    assert tiles.ground_reach_m(100.0, 60.0, 120.0) == pytest.approx(120.0 * np.sin(np.radians(60)))
    assert tiles.ground_reach_m(100.0, 95.0, 5000.0) == pytest.approx(5000.0)


# ----------------------------------------------------------------------------------------------
# (4) Windowed loading: bitwise the whole-region load on every window


def assert_tile_is_the_region(full, tile_region, window, f, device=False):
    r0, r1, c0, c1 = window
    assert tile_region.grid.res_m == full.grid.res_m and tile_region.grid.frame == full.grid.frame
    assert tile_region.grid.x_left_m == pytest.approx(full.grid.x_left_m + c0 * full.grid.res_m, abs=1e-9)
    assert tile_region.grid.y_top_m == pytest.approx(full.grid.y_top_m - r0 * full.grid.res_m, abs=1e-9)
    np.testing.assert_array_equal(tile_region.dem_m, full.dem_m[r0:r1, c0:c1])
    if full.dsm_m is not None:
        np.testing.assert_array_equal(tile_region.dsm_m, full.dsm_m[r0:r1, c0:c1])
    np.testing.assert_array_equal(tile_region.ortho_rgb, full.ortho_rgb[r0 * f : r1 * f, c0 * f : c1 * f])
    if not device:
        return
    hf, tex = tile_region.heightfield(), texture_of(tile_region)
    assert hf.shape == (r1 - r0, c1 - c0) and tex.rgb.shape == ((r1 - r0) * f, (c1 - c0) * f, 3)
    assert float(hf.x0_m) == pytest.approx(full.grid.x_left_m + (c0 + 0.5) * full.grid.res_m, abs=1e-3)


def some_tiles(plan):
    return [plan.tiles[0], plan.tiles[len(plan) // 2], plan.tiles[-1]]


@pytest.mark.parametrize("kind", ["vrt", "tif"])
def test_utm_tiles_equal_the_whole_region(utm_region, kind, monkeypatch):
    """A kept UTM grid, a hole, an orthophoto in UTM (the world frame is UTM with its origin moved):
    from the VRT mosaic and from the single GeoTIFF."""
    monkeypatch.setattr(imagery, "_MAX_BLOCK", 256)  # blocks smaller than the region: windows cut through them
    dem, ortho = utm_region["dem"][kind], utm_region["ortho"][kind]
    full = load_region(dem, ortho, **utm_region["kw"])
    assert full.frame.kind == "source_projection" and full.nodata_filled == 12 and full.ortho_coverage == 1.0
    if kind == "vrt":  # the mosaic is the single file
        single = load_region(utm_region["dem"]["tif"], utm_region["ortho"]["tif"], **utm_region["kw"])
        np.testing.assert_array_equal(full.dem_m, single.dem_m)
        np.testing.assert_array_equal(full.ortho_rgb, single.ortho_rgb)
    layout = tiles.open_region(dem, ortho, **utm_region["kw"])
    assert layout.grid == full.grid and layout.ortho_grid == full.ortho_grid and layout.dem.kept
    plan = layout.plan(full_bytes(full) // 3, halo_m=60.0)
    assert len(plan) >= 4
    for i, t in enumerate(some_tiles(plan)):
        assert_tile_is_the_region(full, tiles.load_tile(layout, t), t.window, layout.ortho_factor, device=i == 0)


def full_bytes(region) -> int:
    f = region.ortho_grid.nx // region.grid.nx
    return tiles.window_device_bytes(region.grid.ny, region.grid.nx, f, dsm=region.dsm_m is not None)


@pytest.mark.parametrize("bands", [None, (3, 2, 1)])
def test_resampled_tiles_equal_the_whole_region(geo_region, bands, monkeypatch):
    """A geographic DEM resampled onto a local TM (PROJ per node), a DSM in another pixel size, an
    orthophoto warped from UTM in blocks (small here, so windows cut through them) that covers part
    of the region (the rest: shaded relief); bands (3, 2, 1) take the percentile stretch."""
    monkeypatch.setattr(imagery, "_MAX_BLOCK", 192)
    src = imagery.OrthoSource(paths=(str(geo_region["ortho"]["vrt"]),), bands=bands)
    args = (geo_region["dem"]["vrt"], src)
    kw = dict(dsm_path=geo_region["dsm"]["vrt"], **geo_region["kw"])
    full = load_region(*args, **kw)
    assert full.frame.kind == "local_transverse_mercator" and full.nodata_filled == 2
    assert 0.3 < full.ortho_coverage < 0.9
    method = full.ortho_record["stretch"]["method"]
    assert method == ("none" if bands is None else "percentile")
    layout = tiles.open_region(*args, **kw)
    assert layout.grid == full.grid and not layout.dem.kept and layout.ortho_factor == 4
    if method == "percentile":
        assert layout.ortho.record["stretch"]["lo"] == full.ortho_record["stretch"]["lo"]
        assert layout.ortho.record["stretch"]["estimated"] is False
    heights = tiles.load_tile(layout, ortho=False)  # the whole region's heights alone (planning)
    np.testing.assert_array_equal(heights.dem_m, full.dem_m)
    np.testing.assert_array_equal(heights.dsm_m, full.dsm_m)
    assert heights.ortho_rgb.shape == (0, 0, 3)
    plan = layout.plan(full_bytes(full) // 3, halo_m=60.0)
    assert len(plan) >= 4
    for t in some_tiles(plan):
        region = tiles.load_tile(layout, t)
        assert_tile_is_the_region(full, region, t.window, layout.ortho_factor)
        assert region.ortho_record["stretch"]["method"] == method
    # blocks laid out from the window (exact=False): GDAL's block-dependent rounding, at most 1 DN
    t = plan.tiles[len(plan) // 2]
    r0, r1, c0, c1 = t.window
    loose = tiles.load_tile(layout, t, exact=False).ortho_rgb.astype(int)
    diff = np.abs(loose - full.ortho_rgb[r0 * 4 : r1 * 4, c0 * 4 : c1 * 4])
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3


def test_estimated_percentile_stretch_from_sampled_windows(geo_region):
    src = imagery.OrthoSource(paths=(str(geo_region["ortho"]["vrt"]),), bands=(3, 2, 1))
    exact = tiles.open_region(geo_region["dem"]["vrt"], src, **geo_region["kw"])
    sampled = tiles.open_region(geo_region["dem"]["vrt"], src, stats_max_px=64 * 64 * 8, **geo_region["kw"])
    st, se = exact.ortho.record["stretch"], sampled.ortho.record["stretch"]
    assert se["estimated"] is True and se["estimated_from_px"] <= 64 * 64 * 8
    assert np.allclose(se["lo"], st["lo"], atol=6) and np.allclose(se["hi"], st["hi"], atol=6)


def test_shaded_relief_tiles_equal_the_whole_region(utm_region):
    dem = utm_region["dem"]["vrt"]
    full = load_region(dem, None, relief_resolution_m=2.5)
    layout = tiles.open_region(dem, None, relief_resolution_m=2.5)
    assert layout.ortho_factor == 4
    plan = layout.plan(full_bytes(full) // 3, halo_m=40.0)
    for t in some_tiles(plan):
        assert_tile_is_the_region(full, tiles.load_tile(layout, t), t.window, 4)


def test_tile_loads_read_only_the_sources_they_need(utm_region, tmp_path, monkeypatch):
    """Corrupt the mosaics' far south-east tiles: a north-west tile still loads (bitwise), one over
    them fails naming the file."""
    monkeypatch.setattr(imagery, "_MAX_BLOCK", 128)
    monkeypatch.setattr(tiles, "FILL_MARGIN_PX", 4)
    e0, n0 = 400000.0, 2360000.0
    dem = tiles.synthesize_mosaic(tmp_path, "dem", "dem", UTM, e0, n0, 10.0, 120, 120, 40)
    ortho = tiles.synthesize_mosaic(tmp_path, "ortho", "rgb", UTM, e0, n0, 2.0, 600, 600, 150)
    full = load_region(dem["vrt"], ortho["vrt"], **utm_region["kw"])
    layout = tiles.open_region(dem["vrt"], ortho["vrt"], **utm_region["kw"])
    plan = layout.plan(full_bytes(full) // 3, halo_m=40.0)
    first, last = plan.tiles[0], plan.tiles[-1]
    assert first.window[1] + 4 <= 80 and first.window[3] + 4 <= 80  # nowhere near the corrupted tiles
    for p in (dem["tiles"][(2, 2)], ortho["tiles"][(3, 3)]):
        p.write_bytes(np.random.default_rng(0).integers(0, 256, p.stat().st_size, dtype=np.uint8).tobytes())
    layout = tiles.open_region(dem["vrt"], ortho["vrt"], **utm_region["kw"])  # opening reads no pixel
    assert_tile_is_the_region(full, tiles.load_tile(layout, first), first.window, layout.ortho_factor)
    with pytest.raises(TerrainError, match="could not be read"):
        tiles.load_tile(layout, last)


def test_windows_are_checked(utm_region):
    layout = tiles.open_region(utm_region["dem"]["vrt"], utm_region["ortho"]["vrt"], **utm_region["kw"])
    with pytest.raises(ValueError, match="not inside"):
        tiles.load_tile(layout, (0, 130, 0, 10))


# ----------------------------------------------------------------------------------------------
# (7) The tile switch, timed


def test_bench_tile_switch_reports_the_stages(utm_region):
    layout = tiles.open_region(utm_region["dem"]["vrt"], utm_region["ortho"]["vrt"], **utm_region["kw"])
    plan = layout.plan(tiles.window_device_bytes(layout.grid.ny, layout.grid.nx, 5) // 3, halo_m=40.0)
    r = tiles.bench_tile_switch(layout, plan.tiles[0])
    for k in ("load_s", "elevation_s", "ortho_s", "heightfield_s", "texture_s", "scene_s", "device_put_s", "total_s"):
        assert r[k] >= 0
    sy, sx = plan.window_shape
    assert r["window_nodes"] == [sy, sx] and r["ortho_px"] == [5 * sy, 5 * sx]
    assert r["device_bytes"] == tiles.window_device_bytes(sy, sx, 5, physics_hfield=False)
    assert dataclasses.asdict(plan.tiles[0])["window"] == plan.tiles[0].window


def test_ortho_tiles_have_averaged_overviews_the_vrt_reads(tmp_path):
    """The per-tile orthophoto GeoTIFFs carry averaged overviews (as ``gdaladdo -r average``), and
    GDAL serves a decimated read of the VRT over them from those overviews: a nearest-neighbour
    read at half size returns the 2×2 means, not every other pixel."""
    import rasterio
    from rasterio.enums import Resampling

    from rfodg_jax.terrain.region import write_geotiff

    rng = np.random.default_rng(3)
    frame = WorldFrame(origin_lat=21.2861, origin_lon=40.2247)  # the local transverse Mercator
    h, w = 512, 1024
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)  # noise: means and picks differ
    sources = []
    for k in range(2):
        grid = WorldGrid(frame, x_left_m=k * 512 * 0.5, y_top_m=256.0, res_m=0.5, ny=h, nx=512)
        p = tmp_path / f"t{k}.tif"
        write_geotiff(p, rgb[:, k * 512 : (k + 1) * 512], grid, overviews=True)
        sources.append((p, k * 512, 0, 512, h))
        with rasterio.open(p) as ds:
            assert ds.overviews(1) == [2, 4]
            assert ds.tags(ns="rio_overview")["resampling"] == "average"
            assert np.array_equal(np.moveaxis(ds.read(), 0, -1), rgb[:, k * 512 : (k + 1) * 512])
    whole = WorldGrid(frame, x_left_m=0.0, y_top_m=256.0, res_m=0.5, ny=h, nx=w)
    vrt = tmp_path / "ortho.vrt"
    tiles.write_vrt(vrt, sources, w, h, frame.crs, whole.transform, "uint8", 3, mask=True)
    mean2 = rgb.reshape(h // 2, 2, w // 2, 2, 3).astype(np.float64).mean(axis=(1, 3))
    with rasterio.open(vrt) as ds:
        half = np.moveaxis(ds.read(out_shape=(3, h // 2, w // 2), resampling=Resampling.nearest), 0, -1)
    assert np.abs(half.astype(np.float64) - mean2).max() <= 1.0
    assert not np.array_equal(half, rgb[::2, ::2])
