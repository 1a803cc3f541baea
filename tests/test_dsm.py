"""Surface and terrain layers (terrain.dsm): the vehicle, LiDAR, camera and placement see the DSM;
terrain_elevation stays the bare-earth DEM and surface_elevation holds the DSM. One job on a
projected (UTM) DTM + DSM with a multiband orthophoto in another CRS, checked against independent
samples of the source rasters (rasterio + PROJ + SciPy, rfodg_jax.evaluation.raster)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import rasterio
from conftest import TINY, cfg, rough_terrain, write_tif
from pyproj import Transformer
from rasterio.transform import from_origin

from rfodg_jax.evaluation.raster import sample_bilinear

UTM37 = "EPSG:32637"
E0, N0, RES = 624_000.0, 2_355_000.0, 30.0
H, W = 120, 160
CANOPY_M = 12.0


def _layers():
    dtm = rough_terrain(H, W, RES, relief_m=150.0, seed=11)
    dsm = dtm + CANOPY_M
    yy, xx = np.mgrid[0:H, 0:W]
    for cy, cx in ((40, 50), (80, 110), (60, 80)):  # three 20 m buildings on the canopy
        dsm = np.where((abs(yy - cy) <= 2) & (abs(xx - cx) <= 3), dsm + 20.0, dsm)
    return dtm.astype(np.float32), dsm.astype(np.float32)


@pytest.fixture(scope="module")
def dsm_job(tmp_path_factory):
    from rfodg_jax.job.generate import generate

    d = tmp_path_factory.mktemp("dsm")
    dtm, dsm = _layers()
    tr = from_origin(E0, N0, RES, RES)
    dem_p = write_tif(d / "dtm.tif", dtm, crs=UTM37, transform=tr)
    dsm_p = write_tif(d / "dsm.tif", dsm, crs=UTM37, transform=tr)
    # a 4-band uint16 reflectance stack in WGS84 over the region (bands B, G, R, NIR)
    to_ll = Transformer.from_crs(UTM37, "EPSG:4326", always_xy=True)
    lon0, lat1 = to_ll.transform(E0 - 300, N0 + 300)
    lon1, lat0 = to_ll.transform(E0 + W * RES + 300, N0 - H * RES - 300)
    n_lat, n_lon = 300, 400
    rng = np.random.default_rng(0)
    bands = rng.integers(200, 3000, size=(4, n_lat, n_lon)).astype(np.uint16)
    ortho_p = write_tif(
        d / "s2.tif",
        bands,
        crs="EPSG:4326",
        transform=from_origin(lon0, lat1, (lon1 - lon0) / n_lon, (lat1 - lat0) / n_lat),
    )
    out = d / "out"
    generate(
        cfg(
            *TINY,
            f"terrain.dem={dem_p}",
            f"terrain.dsm={dsm_p}",
            f"terrain.ortho={ortho_p}",
            "terrain.ortho_bands=[3,2,1]",
            "terrain.ortho_resolution_m=10",
            "trajectory.margin_m=300",
            "render.enabled=true",
            f"output.dir={out}",
        )
    )
    m = json.loads((out / "manifest.json").read_text())
    tabs = [pq.read_table(out / sh["path"]) for sh in m["shards"]]
    cols = {n: np.concatenate([t[n].to_numpy(zero_copy_only=False) for t in tabs]) for n in tabs[0].schema.names}
    return {"out": out, "m": m, "cols": cols, "dem": dem_p, "dsm": dsm_p, "dtm_arr": dtm, "dsm_arr": dsm}


def test_the_manifest_and_region_record_both_layers(dsm_job):
    m, out = dsm_job["m"], dsm_job["out"]
    reg = m["region"]
    assert reg["surface"] == "dsm" and reg["dsm"] == "region/dsm.tif" and reg["source_dsm"] == str(dsm_job["dsm"])
    assert m["world_frame"]["kind"] == "source_projection" and m["world_frame"]["source_crs"] == UTM37
    with rasterio.open(out / "region" / "dsm.tif") as a, rasterio.open(out / "region" / "dem.tif") as b:
        np.testing.assert_array_equal(a.read(1), dsm_job["dsm_arr"])  # on the DEM's own grid: copied
        np.testing.assert_array_equal(b.read(1), dsm_job["dtm_arr"])
        assert a.transform == b.transform
    src = reg["ortho_source"]
    assert src["bands"] == [3, 2, 1] and src["stretch"]["method"] == "percentile"


def test_columns_hold_the_dem_and_the_dsm_under_the_vehicle(dsm_job):
    c = dsm_job["cols"]
    assert "surface_elevation" in c
    lon, lat = c["gt_longitude"], c["gt_latitude"]
    dtm = sample_bilinear(dsm_job["dem"], lon, lat, crs="EPSG:4326")
    dsm = sample_bilinear(dsm_job["dsm"], lon, lat, crs="EPSG:4326")
    np.testing.assert_allclose(c["terrain_elevation"], dtm, atol=2e-3)
    np.testing.assert_allclose(c["surface_elevation"], dsm, atol=2e-3)
    assert (c["surface_elevation"] - c["terrain_elevation"] >= CANOPY_M - 1e-3).all()


def test_wgs84_columns_follow_the_source_utm_grid(dsm_job):
    c, wf = dsm_job["cols"], dsm_job["m"]["world_frame"]
    e0, n0 = wf["false_origin_m"]
    lon, lat = Transformer.from_crs(UTM37, "EPSG:4326", always_xy=True).transform(
        c["tx"].astype(np.float64) + e0, c["ty"].astype(np.float64) + n0
    )
    np.testing.assert_allclose(c["gt_longitude"], lon, atol=1e-9)
    np.testing.assert_allclose(c["gt_latitude"], lat, atol=1e-9)


def test_placement_and_the_recorded_clearance_are_above_the_surface(dsm_job):
    c, m = dsm_job["cols"], dsm_job["m"]
    for f in m["flights"]:
        rows = (c["flight_id"] == f["flight_id"]) & ~c["crashed"]
        agl = c["tz"][rows] - c["surface_elevation"][rows]
        assert f["flown_min_agl_m"] == pytest.approx(float(agl.min()), abs=1e-3)
        assert f["flown_min_agl_m"] > 35.0  # placement's clearance (40-70 m) is kept above the DSM


def test_elevation_profiles_report_against_both(dsm_job):
    from rfodg_jax.dataset.reader import Dataset
    from rfodg_jax.evaluation import elevation
    from rfodg_jax.terrain.world_frame import WorldFrame

    ds = Dataset(dsm_job["out"])
    frame = WorldFrame.from_dict(ds.manifest["world_frame"])
    fid, a = next(iter(ds.iter_flights()))
    p = elevation.profiles(a, ds.manifest, frame, dsm_job["dem"], False, (dsm_job["dsm"], False))
    e = elevation.flight_metrics(p)
    # the LiDAR (its beam tilted with the vehicle, attitude-corrected here) saw the DSM ...
    assert e["measured_vs_dsm"]["rmse_m"] < 1.0 and e["lidar_returns"] > 10
    assert e["measured"]["bias_m"] > CANOPY_M - 1.5  # … which stands on the bare earth
    assert e["truth"]["rmse_m"] < 0.01 and e["surface_truth"]["rmse_m"] < 0.01


def test_the_stream_splits_the_layers_as_the_shards_do(dsm_job):
    from rfodg_jax.job.stream import stream

    m = dsm_job["m"]
    chunk = next(iter(stream(cfg(*[f"{k}" for k in _overrides(m)]), frames=False)))
    c = dsm_job["cols"]
    n = int(chunk.n_rows[0])
    rows0 = c["flight_id"] == chunk.flight_ids[0]
    k = min(len(chunk.columns["tx"]), n)
    for name in ("terrain_elevation", "surface_elevation"):
        np.testing.assert_array_equal(np.asarray(chunk.columns[name])[:k, 0], c[name][rows0][:k])


def _overrides(m):
    """The job's own overrides back from its manifest's config (the same flights, without the output)."""
    conf = m["config"]
    t = conf["terrain"]
    return [
        *TINY,
        f"terrain.dem={t['dem']}",
        f"terrain.dsm={t['dsm']}",
        f"terrain.ortho={t['ortho']}",
        "terrain.ortho_bands=[3,2,1]",
        "terrain.ortho_resolution_m=10",
        "trajectory.margin_m=300",
    ]


def test_the_evaluation_scores_both_layers(dsm_job, tmp_path):
    """rfodg-evaluate on the DSM dataset: the LiDAR profile against the DSM it saw and against the
    bare earth, surface_elevation against the source DSM, every consistency check passing."""
    from rfodg_jax.evaluation.run import evaluate

    res = evaluate(
        dsm_job["out"],
        {
            "out": str(tmp_path / "eval"),
            "sift": {"frames_per_flight": 0},
            "plots": {"enabled": False},
            "progress": False,
        },
    )
    agg = res["metrics"]["aggregate"]
    assert res["failed"] == []
    assert agg["elevation_measured_vs_dsm_rmse_m"]["max"] < 1.0
    assert agg["elevation_measured_rmse_m"]["min"] > CANOPY_M - 2.0  # the canopy, seen against the bare earth
    assert agg["elevation_truth_rmse_m"]["max"] < 0.01 and agg["elevation_surface_truth_rmse_m"]["max"] < 0.01
    report = (tmp_path / "eval" / "report.md").read_text()
    assert "AMSL − LiDAR vs DSM" in report and "surface_elevation vs DSM" in report
