"""The main job end to end on tiny configs: real Hydra, real GeoTIFFs, real Parquet."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import rasterio
from conftest import REPO, TINY, cfg, hills, write_tif

from rfodg_jax.core.errors import ConfigError, OutputError, PlacementError, TerrainError
from rfodg_jax.dataset.columns import PAPER_COLUMNS
from rfodg_jax.job.generate import generate
from rfodg_jax.terrain.world_frame import WorldFrame


def shard_hashes(out):
    return {r["path"]: r["sha256"] for r in json.loads((out / "manifest.json").read_text())["shards"]}


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return tiny_dataset


def test_layout_manifest_and_shards_agree(dataset):
    m = json.loads((dataset / "manifest.json").read_text())
    for key in [
        "format_version",
        "engine",
        "config",
        "seed",
        "world_frame",
        "region",
        "sensors",
        "tf",
        "flights",
        "shards",
    ]:
        assert key in m
    assert m["complete"] is True and m["engine"]["name"] == "rfodg-jax" and m["engine"]["git_revision"]
    assert m["config"]["trajectory"]["num_flights"] == 6  # the resolved Hydra config
    assert {"proj", "origin_lat", "origin_lon"} <= set(m["world_frame"]) and "+proj=tmerc" in m["world_frame"]["proj"]
    for key in [
        "dem",
        "ortho",
        "overview",
        "bounds_world",
        "bounds_wgs84",
        "source_dem",
        "source_ortho",
        "nodata_filled",
    ]:
        assert key in m["region"]
    assert m["region"]["nodata_filled"] > 0  # the default DEM has SRTM-like voids
    assert [s["path"] for s in m["shards"]] == ["shards/part-00000.parquet", "shards/part-00001.parquet"]
    assert sorted(p.name for p in (dataset / "shards").iterdir()) == ["part-00000.parquet", "part-00001.parquet"]
    assert [s["flight_ids"] for s in m["shards"]] == [[0, 1, 2, 3], [4, 5]]
    total = 0
    for s in m["shards"]:
        f = pq.ParquetFile(dataset / s["path"])
        assert f.metadata.num_rows == s["rows"]
        total += s["rows"]
    assert total == 6 * (3 * 200 + 1) == m["summary"]["rows"]
    for f in m["flights"]:
        assert {"flight_id", "type", "center", "normal", "v1", "v2", "radius", "omega", "duration", "crashed"} <= set(f)
        assert f["crashed"] is False and f["duration"] == 3.0 and f["rows"] == 601
        assert f["tracking_rms_m"] < 0.5


def test_shard_schema_order_and_sorting(dataset):
    t = pq.read_table(dataset / "shards" / "part-00000.parquet")
    names = t.schema.names
    paper_present = [c for c in PAPER_COLUMNS if c in names]
    assert names[: len(paper_present)] == paper_present  # the paper's columns first, in its order
    assert paper_present == PAPER_COLUMNS  # all 21 of the paper's columns
    for c in [
        "flight_id",
        "qw",
        "qx",
        "qy",
        "qz",
        "gt_latitude",
        "gt_longitude",
        "gt_amsl",
        "terrain_elevation",
        "crashed",
        "gps_altitude",
        "baro_pressure",
        "gps_stamp",
        "baro_stamp",
        "lidar_stamp",
    ]:
        assert c in names
    for c in ["latitude", "longitude", "gps_stamp", "baro_stamp", "lidar_stamp", "imu_stamp"]:
        assert str(t.schema.field(c).type) == "double"
    assert str(t.schema.field("timestamp").type) == "double"
    assert str(t.schema.field("gt_latitude").type) == "double" and str(t.schema.field("flight_id").type) == "int64"
    fid = t["flight_id"].to_numpy()
    ts = t["timestamp"].to_numpy()
    order = np.lexsort((ts, fid))
    np.testing.assert_array_equal(order, np.arange(len(fid)))
    np.testing.assert_allclose(ts[fid == 1], np.arange(601) / 200.0)


def test_rows_follow_the_recorded_reference_and_geodesy(dataset):
    """The manifest alone reproduces each flight's reference (Eq. 1/2 at timestamp), and the
    truth lat/lon columns are the world positions through the recorded PROJ string."""
    m = json.loads((dataset / "manifest.json").read_text())
    t = pq.read_table(dataset / "shards" / "part-00000.parquet")
    t = {n: t[n].to_numpy() for n in t.schema.names}
    frame = WorldFrame(m["world_frame"]["origin_lat"], m["world_frame"]["origin_lon"])
    for f in m["flights"][:4]:
        sel = t["flight_id"] == f["flight_id"]
        col = lambda *names: np.stack([t[n][sel] for n in names], axis=1)
        k = 2.0 if f["type"] == "lemniscate" else 1.0
        wt = f["omega"] * t["timestamp"][sel][:, None]
        ref = np.array(f["center"]) + f["radius"] * (
            np.cos(wt) * np.array(f["v1"]) + np.sin(k * wt) * np.array(f["v2"])
        )
        err = np.linalg.norm(col("tx", "ty", "tz") - ref, axis=1)
        assert err.max() < 0.5
        lon, lat = frame.to_wgs84(t["tx"][sel], t["ty"][sel])
        np.testing.assert_allclose(t["gt_longitude"][sel], lon, atol=1e-9)
        np.testing.assert_allclose(t["gt_latitude"][sel], lat, atol=1e-9)
        assert (t["tz"][sel] - t["terrain_elevation"][sel]).min() > 30  # the configured clearance
        q = col("qw", "qx", "qy", "qz")
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-4)


def test_region_files(dataset):
    m = json.loads((dataset / "manifest.json").read_text())
    with rasterio.open(dataset / m["region"]["dem"]) as ds:
        assert ds.crs.is_projected and ds.count == 1
        x0, y0, x1, y1 = m["region"]["bounds_world"]
        assert ds.bounds.left == pytest.approx(x0) and ds.bounds.top == pytest.approx(y1)
    with rasterio.open(dataset / m["region"]["ortho"]) as ds:
        # 1 m asked, rounded so 7 ortho pixels nest in each 7.2 m world-grid pixel
        assert ds.count == 3 and ds.res[0] <= 1.03 and ds.crs == rasterio.open(dataset / m["region"]["dem"]).crs
    img = cv2.imread(str(dataset / m["region"]["overview"]))
    assert img is not None and img.shape[1] == 1600


def test_same_seed_reproduces_identical_shards(dataset, tmp_path):
    out = tmp_path / "again"
    generate(cfg(*TINY, f"output.dir={out}", "output.spool=disk"))  # the session's dataset spooled in memory
    assert shard_hashes(out) == shard_hashes(dataset)
    for name in shard_hashes(out):
        assert (out / name).read_bytes() == (dataset / name).read_bytes()
    other = tmp_path / "seed1"
    generate(cfg(*TINY, "seed=1", f"output.dir={other}"))
    assert set(shard_hashes(other).values()).isdisjoint(shard_hashes(dataset).values())


def test_rerun_resumes_and_refuses_a_different_dataset(dataset, tmp_path):
    import shutil

    out = tmp_path / "resume"
    shutil.copytree(dataset, out)
    before = shard_hashes(out)
    stamp = (out / "manifest.json").stat().st_mtime_ns
    generate(cfg(*TINY, f"output.dir={out}"))  # complete and checked: nothing is redone
    assert (out / "manifest.json").stat().st_mtime_ns == stamp
    (out / "shards" / "part-00001.parquet").unlink()  # as if the run had been killed there
    stamp = (out / "shards" / "part-00000.parquet").stat().st_mtime_ns
    generate(cfg(*TINY, f"output.dir={out}"))
    assert shard_hashes(out) == before
    assert (out / "shards" / "part-00001.parquet").exists()
    assert (out / "shards" / "part-00000.parquet").stat().st_mtime_ns == stamp  # complete shard kept
    with pytest.raises(OutputError, match="different config"):
        generate(cfg(*TINY, "trajectory.duration_s=2", f"output.dir={out}"))
    generate(cfg(*TINY, "trajectory.duration_s=2", f"output.dir={out}", "output.overwrite=true"))
    assert json.loads((out / "manifest.json").read_text())["summary"]["rows"] == 6 * 401


@pytest.mark.slow  # CI budget: a compile of its own (runs with pytest -m slow)
def test_crashed_flights_are_flagged_in_manifest_and_rows(tmp_path, default_region):
    # A touch tolerance larger than the clearance makes every flight touch on its first step.
    # (4 flights: the tiny job's batch shape, so its compiled programs serve; the tolerance is a leaf.)
    out = tmp_path / "crash"
    generate(cfg(*TINY, "trajectory.num_flights=4", "physics.touch_tolerance_m=500", f"output.dir={out}"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["summary"]["crashed_flights"] == 4
    for f in m["flights"]:
        assert f["crashed"] is True and f["crash_time_s"] == pytest.approx(0.005) and len(f["crash_position"]) == 3
    t = pq.read_table(out / "shards" / "part-00000.parquet")
    crashed = t["crashed"].to_numpy()
    assert not crashed[0] and crashed[1:601].all()  # row 0 is the start; from the first step on
    assert t.num_rows == 4 * 601  # nothing dropped


def _assert_nothing_written(out):
    assert not out.exists(), f"{out} was created by a failed run"


@pytest.mark.parametrize(
    "override,error,text",
    [
        ("trajectory.radius_m=[0,100]", ConfigError, "trajectory.radius_m must be > 0"),
        ("trajectory.radius_m=[-10,100]", ConfigError, "trajectory.radius_m must be > 0"),
        ("trajectory.radius_m=[nan,100]", ConfigError, "finite"),
        ("trajectory.speed_mps=[0,0]", ConfigError, "trajectory.speed_mps must be > 0"),
        ("trajectory.speed_mps=[nan,5]", ConfigError, "finite"),
        ("trajectory.num_flights=0", ConfigError, "trajectory.num_flights must be a positive integer"),
        ("trajectory.radius_m=[3000,4000]", PlacementError, "could not place"),
        ("physics.rate_hz=250", ConfigError, "integer multiple"),
        ("render.march_steps=2", ConfigError, "render.march_steps must be in"),
        ("render.depth_scale_m=0", ConfigError, "render.depth_scale_m must be in"),
        (
            "render.appearance.haze.enabled=true render.appearance.haze.visibility_km=[5,1]",
            ConfigError,
            "render.appearance.haze.visibility_km must satisfy",
        ),
    ],
)
def test_bad_config_is_a_clear_error_with_no_output(tmp_path, override, error, text, default_region):
    out = tmp_path / "never"
    with pytest.raises(error, match=text.replace("[", r"\[")):
        generate(cfg(*TINY, *override.split(), f"output.dir={out}"))
    _assert_nothing_written(out)


def test_bad_terrain_files_are_clear_errors_with_no_output(tmp_path):
    out = tmp_path / "never"
    cases = {
        "missing": (tmp_path / "nope.tif", "not found"),
        "no_crs": (write_tif(tmp_path / "nocrs.tif", hills(20, 20), crs=None), "no coordinate reference system"),
        "all_nodata": (write_tif(tmp_path / "void.tif", np.full((20, 20), -32768, np.int16), nodata=-32768), "nodata"),
    }
    for path, text in cases.values():
        with pytest.raises(TerrainError, match=text) as e:
            generate(cfg(*TINY, f"terrain.dem={path}", f"output.dir={out}"))
        assert str(path) in str(e.value)
        _assert_nothing_written(out)


def test_unwritable_output_folder(tmp_path, default_region):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    out = blocker / "dataset"
    with pytest.raises(OutputError, match="not a folder"):
        generate(cfg(*TINY, f"output.dir={out}"))
    assert blocker.read_text() == "not a folder"
    foreign = tmp_path / "someone_elses"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(OutputError, match="not empty"):
        generate(cfg(*TINY, f"output.dir={foreign}"))
    assert (foreign / "thesis.tex").read_text() == "keep me" and len(list(foreign.iterdir())) == 1


def _cli(*args, cwd):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, str(REPO / "scripts" / "generate.py"), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_cli_end_to_end_on_the_real_taif_dem(tmp_path, taif_dem):
    """The real command, through Hydra, on the real SRTM DEM (shaded relief, no orthophoto): the
    paper's experiment, shortened, which generates and then evaluates."""
    out = tmp_path / "taif"
    r = _cli(
        "experiment=paper_taif",
        f"terrain.dem={taif_dem}",
        "trajectory.num_flights=3",
        "trajectory.distance_m=[60,90]",
        "output.flights_per_shard=2",
        f"output.dir={out}",
        "evaluate.sift.frames_per_flight=1",
        "evaluate.plots.profiles=1",
        "evaluate.progress=false",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"dataset written to {out}" in r.stdout and f"evaluation written to {out / 'eval'}" in r.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and m["region"]["ortho_is_shaded_relief"]
    assert m["region"]["elevation_range_m"][1] > 2000  # the real escarpment
    for f in m["flights"]:
        assert 60 <= f["planned_distance_m"] <= 90 and f["type"] in ("circle", "lemniscate")
    assert not any(p.name.startswith(".tmp") for p in out.iterdir())
    ev = json.loads((out / "eval" / "metrics.json").read_text())
    assert ev["aggregate"]["flights"] == 3 and ev["checks_failed"] == []
    for f in ev["flights"]:  # flown in the valleys, as the experiment asks
        assert f["elevation"]["elevation_min_m"] >= 740 and f["elevation"]["elevation_max_m"] <= 1050
        # terrain_elevation against the source DEM (rasterio, at the true positions): ≤ 0.3 m (issue 18)
        assert f["elevation"]["truth"]["rmse_m"] <= 0.3
        assert 0.05 <= f["alignment"]["horizontal_length_km"] <= 0.1
    assert (out / "eval" / "report.md").is_file()
    # the default job flies on its onboard estimate, recorded beside the truth
    assert m["physics"]["controller"]["feedback"] == "estimate" and m["physics"]["estimator"]["use_gps"]
    for f in m["flights"]:
        assert 0.05 < f["estimate_error_rms_m"] < 10.0 and f["estimate_tracking_rms_m"] < 1.5
    t = pq.read_table(out / m["shards"][0]["path"])
    est = np.stack([t[c].to_numpy() for c in ("est_tx", "est_ty", "est_tz")], 1)
    true = np.stack([t[c].to_numpy() for c in ("tx", "ty", "tz")], 1)
    sd = np.stack([t[c].to_numpy() for c in ("est_pos_std_x", "est_pos_std_y", "est_pos_std_z")], 1)
    assert np.isfinite(est).all() and (sd > 0).all()
    assert (np.abs(est - true) <= 4 * sd).mean() > 0.99  # inside the filter's own bounds


def test_cli_bad_input_exits_2_with_message(tmp_path):
    r = _cli("terrain.dem=/no/such/dem.tif", f"output.dir={tmp_path / 'x'}", cwd=tmp_path)
    assert r.returncode == 2
    assert "DEM file not found: /no/such/dem.tif" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


def test_sensor_columns_are_consistent_with_truth(dataset):
    """The written measurements sit where the truth says, within their noise, on their grids."""
    from rfodg_jax.terrain.world_frame import WorldFrame

    m = json.loads((dataset / "manifest.json").read_text())
    t = pq.read_table(dataset / "shards" / "part-00000.parquet")
    d = {n: t[n].to_numpy(zero_copy_only=False) for n in t.schema.names}
    frame = WorldFrame(m["world_frame"]["origin_lat"], m["world_frame"]["origin_lon"])
    gx, gy = frame.from_wgs84(d["longitude"], d["latitude"])
    err_h = np.hypot(gx - d["tx"], gy - d["ty"])
    assert np.percentile(err_h, 50) < 6.0 and err_h.max() < 25.0  # σ 2 m per axis
    assert np.abs(d["AMSL"] - d["gt_amsl"]).max() < 1.0  # σ 0.1 m plus a slow drift
    agl = d["tz"] - d["terrain_elevation"]
    ok = np.isfinite(d["lidar_range"])
    in_range = agl < 0.95 * 120.0  # the 120 m LiDAR (tilted a few degrees) reaches the ground from here
    assert in_range.mean() > 0.5 and ok[in_range].mean() > 0.9  # dropouts aside, it returns
    assert np.median(np.abs(d["lidar_range"][ok] - agl[ok])) < 2.0
    assert np.abs(np.median(d["linear_acc_z"]) - 9.81) < 0.5  # near-level flight: ≈ g on body z
    for name, rate in (("gps", 5.0), ("baro", 50.0), ("lidar", 10.0), ("imu", 200.0)):
        stamp = d[f"{name}_stamp"]
        np.testing.assert_allclose(stamp * rate, np.round(stamp * rate), atol=1e-9)  # on its own grid
        assert np.all(stamp <= d["timestamp"] + 1e-12) and np.all(d["timestamp"] - stamp < 1 / rate)
    names = d["image_name"]
    with_frame = np.flatnonzero([n is not None for n in names])
    np.testing.assert_allclose(d["timestamp"][with_frame] % 1.0, 0.0)  # 1 Hz trigger on the row grid
    assert len(set(names[with_frame])) == len(with_frame)  # unique
    assert m["sensors"]["camera"]["frames_rendered"] is True
    assert all((dataset / n).exists() for n in names[with_frame])


def test_interrupted_run_looks_incomplete_and_resumes(dataset, tmp_path, monkeypatch):
    from rfodg_jax.job import assemble

    out = tmp_path / "killed"
    real = assemble.write_flights_shard
    calls = []

    def dies_on_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C while the second batch was written
        return real(*a, **k)

    monkeypatch.setattr(assemble, "write_flights_shard", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        generate(cfg(*TINY, f"output.dir={out}"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] is False and [s["path"] for s in m["shards"]] == ["shards/part-00000.parquet"]
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["part-00000.parquet"]  # no half-written shard
    assert not list(out.glob(".tmp-*")) and not list(out.rglob("*.tmp"))
    monkeypatch.setattr(assemble, "write_flights_shard", real)
    generate(cfg(*TINY, f"output.dir={out}"))
    assert json.loads((out / "manifest.json").read_text())["complete"] is True
    assert shard_hashes(out) == shard_hashes(dataset)


@pytest.mark.slow
def test_terrain_contact_mode_through_the_job(tmp_path, default_region):
    out = tmp_path / "contact"
    generate(cfg(*TINY, "trajectory.num_flights=2", "physics.terrain_contact=true", f"output.dir={out}"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["physics"]["terrain_contact"] is True and "contact" in m["physics"]["crash_check"]
    assert m["summary"]["crashed_flights"] == 0 and m["summary"]["rows"] == 2 * 601
    assert max(f["tracking_rms_m"] for f in m["flights"]) < 0.5


def test_compilation_cache_switch(tmp_path, monkeypatch):
    """The CLI's persistent compilation cache: under the cache root by default, moved or turned
    off by RFODG_XLA_CACHE; the jax setting is restored afterwards."""
    import jax

    from rfodg_jax.job import compile_cache

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("RFODG_XLA_CACHE", "0")
        assert compile_cache.enable(tmp_path) is None
        assert jax.config.jax_compilation_cache_dir == before
        monkeypatch.delenv("RFODG_XLA_CACHE")
        assert compile_cache.enable(tmp_path) == tmp_path / "xla"
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "xla") and (tmp_path / "xla").is_dir()
        monkeypatch.setenv("RFODG_XLA_CACHE", str(tmp_path / "elsewhere"))
        assert compile_cache.enable(tmp_path) == tmp_path / "elsewhere"
        (tmp_path / "file").write_text("")
        monkeypatch.setenv("RFODG_XLA_CACHE", str(tmp_path / "file" / "x"))  # cannot be made: off, with a warning
        assert compile_cache.enable(tmp_path) is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
