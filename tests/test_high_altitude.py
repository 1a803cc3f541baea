"""The high-altitude preset (experiment=high_altitude, in the spirit of UAV-VisLoc: nadir frames
400-2000 m above the terrain): it composes and validates on a user's DEM + orthophoto and flies
there, and the image-to-map check (SIFT against the orthophoto) registers its frames."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cfg, rough_terrain, write_tif
from rasterio.transform import from_origin

from rfodg_jax.core.heightfield import height_at
from rfodg_jax.core.math3d import rpy_to_quat_wxyz
from rfodg_jax.render import appearance as app
from rfodg_jax.render import raymarch as rm
from rfodg_jax.render.texture import texture_of
from rfodg_jax.terrain import region as terrain

UTM37 = "EPSG:32637"


def test_the_preset_composes_and_validates():
    from rfodg_jax.job.settings import Settings

    c = cfg("experiment=high_altitude")
    s = Settings.from_cfg(c)
    assert s.placement.clearance_m[0] >= 400 and s.placement.max_mean_agl_m >= 1500
    assert s.sensors.lidar.max_range_m >= 2000  # a long-range altimeter, not the 120 m rangefinder
    assert s.render.texture_filter == "trilinear" and s.render.depth_limit_m > 2000
    np.testing.assert_allclose(c.sensors.camera.mount.rpy_rad, [0.0, 1.5708, 0.0])  # nadir
    assert c.evaluate.after_generate and c.evaluate.sift.frames_per_flight > 0


def test_nadir_frames_from_1500_m_register_to_the_map(default_region):
    """Frames 1,500 m above the default region, rendered with the preset's settings, register to the
    orthophoto with the evaluation's own image-to-map code (footprint, crop at the frame's ground
    sampling, SIFT, RANSAC homography) within a few ground pixels."""
    from rfodg_jax.evaluation.image_to_map import MapImage, SiftConfig, register
    from rfodg_jax.job.settings import Settings

    s = Settings.from_cfg(cfg("experiment=high_altitude"))
    region = terrain.load_region(*default_region)
    hf = region.heightfield()
    scene = rm.make_scene(hf, texture_of(region))
    cam_cfg = s.sensors.camera
    cam = rm.camera_for(cam_cfg)
    ci = cam_cfg.camera_info()
    x, y = np.array([-3000.0, 0.0, 2500.0]), np.array([200.0, -300.0, 100.0])
    z = np.asarray(height_at(hf, jnp.float32(x), jnp.float32(y))) + 1500.0
    p = np.c_[x, y, z]
    q = np.stack([rpy_to_quat_wxyz(0.02, -0.01, a) for a in (0.3, 2.0, 4.0)])
    n = len(p)
    looks = app.to_internal({})
    import jax

    looks = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n,)), looks)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    pj, qj = jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32)
    rgb = np.asarray(rm.render_frames(s.render, scene, cam, pj, qj, looks, keys)["rgb"])
    ortho = MapImage.open(default_region[1])
    for f in range(n):
        o, R = (np.asarray(a, np.float64) for a in rm.camera_pose_w(cam, pj[f], qj[f]))
        r = register(rgb[f], ci["K"], ci["D"], o, R, hf, ortho, SiftConfig(margin_m=100.0))
        print(f, r["gsd_m"], r["inliers"], r["matches"], r["error_xy_m"], r["reason"])
        assert r["registered"], r["reason"]
        assert 5.0 < r["gsd_m"] < 6.0  # ≈ 1500 m / fx
        # the homography takes the hilly ground as a plane: a few ground pixels of parallax
        assert np.hypot(*r["error_xy_m"]) < 5 * r["gsd_m"] and r["precision"] > 0.3


@pytest.mark.slow  # CI budget: a compile of its own (runs with pytest -m slow)
def test_the_preset_flies_on_a_users_dem_and_orthophoto(tmp_path):
    from rfodg_jax.job.generate import generate

    res = 30.0
    z = rough_terrain(240, 300, res, relief_m=300.0, seed=2)
    dem = write_tif(tmp_path / "dem.tif", z, crs=UTM37, transform=from_origin(600_000.0, 2_360_000.0, res, res))
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 255, size=(3, 240 * 3, 300 * 3), dtype=np.uint8)  # a 10 m RGB ortho
    ortho = write_tif(tmp_path / "ortho.tif", rgb, crs=UTM37, transform=from_origin(600_000.0, 2_360_000.0, 10, 10))
    out = tmp_path / "ha"
    generate(
        cfg(
            "experiment=high_altitude",
            f"terrain.dem={dem}",
            f"terrain.ortho={ortho}",
            "terrain.ortho_resolution_m=10",
            "trajectory.num_flights=1",
            "trajectory.duration_s=3",
            "trajectory.radius_m=[300,500]",
            "evaluate.after_generate=false",
            "output.progress=false",
            "estimator.enabled=false",
            "controller.feedback=truth",
            "vehicle.variability.enabled=false",
            f"output.dir={out}",
        )
    )
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] and m["summary"]["frames"] > 0 and m["world_frame"]["kind"] == "source_projection"
    (f,) = m["flights"]
    assert f["flown_min_agl_m"] > 380 and not f["crashed"]
    # the long-range altimeter reaches the ground: its attitude-corrected terrain profile (the
    # evaluation's, which takes the beam as the body-fixed altimeter tilts with the vehicle) sits on the DEM
    from rfodg_jax.dataset.reader import Dataset
    from rfodg_jax.evaluation import elevation
    from rfodg_jax.terrain.world_frame import WorldFrame

    ds = Dataset(out)
    _, a = next(iter(ds.iter_flights()))
    e = elevation.flight_metrics(
        elevation.profiles(a, ds.manifest, WorldFrame.from_dict(ds.manifest["world_frame"]), dem, False)
    )
    assert e["lidar_returns"] >= 0.9 * e["lidar_samples"] > 0 and e["measured"]["rmse_m"] < 5.0


@pytest.mark.parametrize("bad", ["sensors.lidar.max_range_m=-1"])
def test_bad_values_in_the_preset_are_config_errors(bad):
    from rfodg_jax.core.errors import ConfigError
    from rfodg_jax.job.settings import Settings

    with pytest.raises(ConfigError, match="max_range_m"):
        Settings.from_cfg(cfg("experiment=high_altitude", bad))
