"""The renderer: geometry against OpenCV's projection, depth, occlusion, SIFT registration to the
orthophoto on the default region, appearance variation, and the frames a dataset writes."""

import dataclasses
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import FRAMES, TINY, cfg, sensor_suite

from rfodg_jax.core import schema
from rfodg_jax.core.heightfield import height_at, make_heightfield
from rfodg_jax.core.math3d import rpy_to_quat_wxyz
from rfodg_jax.job.generate import generate
from rfodg_jax.render import appearance as app
from rfodg_jax.render import raymarch as rm
from rfodg_jax.render.texture import make_texture
from rfodg_jax.terrain import region as terrain

CFG = rm.RenderConfig()

# every appearance component on, each at one fixed value (ranges of one point)
APPEARANCE_ON = {
    "sun": {"enabled": True, "azimuth_deg": [120, 120], "elevation_deg": [30, 30], "ambient": 0.35},
    "season": {"enabled": True, "hue_shift_deg": [10, 10], "saturation": [0.7, 0.7]},
    "haze": {"enabled": True, "visibility_km": [1.0, 1.0], "rgb": [0.78, 0.80, 0.84]},
    "exposure": {"enabled": True, "ev": [0.3, 0.3], "gamma": [1.1, 1.1]},
    "noise": {"enabled": True, "sigma": [0.02, 0.02]},
}


quat_rpy = rpy_to_quat_wxyz  # w x y z of R = Rz(yaw) Ry(pitch) Rx(roll)


def scene_of(z_south_up, dx, tex_rgb, tex_res, x0=-500.0, y0=-500.0):
    """A scene on a grid whose node (0, 0) is at (x0, y0); the texture covers the same extent."""
    ny, nx = z_south_up.shape
    hf = make_heightfield(z_south_up, x0, y0, dx, dx)
    y_top = y0 + (ny - 1) * dx
    return rm.make_scene(hf, make_texture(tex_rgb, x0, y_top, tex_res))


def neutral(n):
    return jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n,)), app.to_internal({}))


def render(cfg, scene, cam, p, q, looks=None, keys=None):
    p, q = jnp.asarray(np.atleast_2d(p), jnp.float32), jnp.asarray(np.atleast_2d(q), jnp.float32)
    n = p.shape[0]
    looks = neutral(n) if looks is None else looks
    keys = jax.random.split(jax.random.PRNGKey(0), n) if keys is None else keys
    return rm.render_frames(cfg, scene, cam, p, q, looks, keys)


def world_from_pose(p, q, cam_cfg):
    """4×4 T_world_optical from the recorded pose and the manifest's T_base_sensor."""
    from rfodg_jax.core.math3d import quat_to_rot

    T_wb = np.eye(4)
    T_wb[:3, :3] = np.asarray(quat_to_rot(jnp.asarray(q, jnp.float32)), np.float64)
    T_wb[:3, 3] = p
    return T_wb @ np.asarray(cam_cfg.T_base_optical())


def project(points_w, T_wo, cam_cfg):
    """OpenCV projection of world points with the camera's K and D."""
    T_ow = np.linalg.inv(T_wo)
    rvec, _ = cv2.Rodrigues(T_ow[:3, :3])
    K = np.array(cam_cfg.camera_info()["K"]).reshape(3, 3)
    px, _ = cv2.projectPoints(np.asarray(points_w, np.float64), rvec, T_ow[:3, 3], K, np.asarray(cam_cfg.distortion))
    return px[:, 0, :]


def marker_texture(res, n_px, centres_px, size_px=5):
    """Grey texture with red square markers centred on the given (col, row) pixel positions."""
    rgb = np.full((n_px, n_px, 3), 128, np.uint8)
    h = size_px // 2
    for c, r in centres_px:
        rgb[r - h : r + h + 1, c - h : c + h + 1] = (255, 0, 0)
    return rgb


def red_centroids(img, guesses, radius=12):
    w = np.clip(img[..., 0].astype(float) - img[..., 1].astype(float), 0, None)
    out = []
    for u, v in guesses:
        u0, v0 = int(round(u)), int(round(v))
        sl = np.s_[max(v0 - radius, 0) : v0 + radius + 1, max(u0 - radius, 0) : u0 + radius + 1]
        vv, uu = np.mgrid[sl]
        ww = w[sl]
        out.append((float((ww * uu).sum() / ww.sum()), float((ww * vv).sum() / ww.sum())))
    return np.array(out)


@pytest.mark.parametrize(
    "terrain_kind, distortion", [("flat", None), ("hills", None), ("hills", [-0.12, 0.03, 0.001, -0.002, 0.0])]
)
def test_painted_points_appear_at_their_projected_pixels(terrain_kind, distortion):
    """Markers painted into the orthophoto, projected by OpenCV with the pose and the camera model
    the manifest records, sit where the renderer draws them (≤ 0.5 px)."""
    dx, tex_res, n_tex = 10.0, 0.5, 2001  # 1 km square, texture at 0.5 m
    yy, xx = np.mgrid[0:101, 0:101] * dx - 500.0
    z = 800.0 + (0.0 if terrain_kind == "flat" else 1.0) * (25 * np.sin(xx / 90.0) * np.cos(yy / 70.0) + 0.02 * xx)
    overrides = {} if distortion is None else {"camera.distortion": distortion}
    cam_cfg = sensor_suite(**overrides).camera
    cam = rm.camera_for(cam_cfg)
    p = np.array([12.0, -7.0, 0.0])
    hf0 = make_heightfield(z.astype(np.float32), -500.0, -500.0, dx, dx)
    p[2] = float(height_at(hf0, p[0], p[1])) + 70.0
    q = quat_rpy(0.08, -0.06, 0.7)
    T_wo = world_from_pose(p, q, cam_cfg)
    # Marker ground points: where chosen pixels' rays meet the terrain (found independently by
    # a fine march), snapped to texture pixel centres; their projection is the prediction.
    targets = np.array([[40, 30], [280, 30], [40, 210], [280, 210], [160, 120], [100, 170]], float)
    K = np.array(cam_cfg.camera_info()["K"]).reshape(3, 3)
    norm = cv2.undistortPoints(
        targets[:, None, :],
        K,
        np.asarray(cam_cfg.distortion),
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12),
    )[:, 0, :]
    dirs = np.c_[norm, np.ones(len(norm))] @ T_wo[:3, :3].T
    from rfodg_jax.core.heightfield import ray_cast

    t, ok = jax.vmap(lambda d: ray_cast(hf0, T_wo[:3, 3], d, 0.0, 500.0, n_steps=4000, n_refine=30))(
        jnp.asarray(dirs, jnp.float32)
    )
    assert bool(np.all(ok))
    ground = T_wo[:3, 3] + np.asarray(t)[:, None] * dirs
    cols = np.round((ground[:, 0] + 500.0) / tex_res - 0.5).astype(int)
    rows = np.round((500.0 - ground[:, 1]) / tex_res - 0.5).astype(int)
    tex = marker_texture(tex_res, n_tex, zip(cols, rows))
    centres = np.c_[-500.0 + (cols + 0.5) * tex_res, 500.0 - (rows + 0.5) * tex_res]
    centres = np.c_[
        centres,
        np.asarray(height_at(hf0, jnp.asarray(centres[:, 0], jnp.float32), jnp.asarray(centres[:, 1], jnp.float32))),
    ]
    predicted = project(centres, T_wo, cam_cfg)
    scene = scene_of(z.astype(np.float32), dx, tex, tex_res)
    img = np.asarray(render(CFG, scene, cam, p, q)["rgb"][0])
    found = red_centroids(img, predicted)
    err = np.linalg.norm(found - predicted, axis=1)
    assert err.max() <= 0.5, (err, found, predicted)


def test_flat_ground_depth_and_footprint():
    """Nadir camera over flat ground at h: depth = camera height − h at every pixel, and the
    ground under the image corners is where the intrinsics put it."""
    h, dx = 812.5, 20.0
    z = np.full((51, 51), h, np.float32)
    cam_cfg = sensor_suite().camera
    cam = rm.camera_for(cam_cfg)
    scene = scene_of(z, dx, np.full((1000, 1000, 3), 90, np.uint8), 1.0)
    p, q = np.array([3.0, 4.0, h + 60.0]), np.array([1.0, 0, 0, 0])
    cfg = rm.RenderConfig(depth=True)
    depth = np.asarray(
        rm.render_depth_m(cfg, scene, cam, jnp.asarray(p[None], jnp.float32), jnp.asarray(q[None], jnp.float32))[0]
    )
    cam_z = p[2] - 0.05  # the mount is 5 cm below base_link
    np.testing.assert_allclose(depth, cam_z - h, atol=2e-3)
    counts = np.asarray(render(cfg, scene, cam, p, q)["depth"][0])
    assert counts.dtype == np.uint16 and np.all(np.abs(counts.astype(float) - (cam_z - h) * 1000) <= 2)
    # Footprint: the optical axis looks down, image x (right) is world −y, image y (down) is world −x.
    T_wo = world_from_pose(p, q, cam_cfg)
    o, R = T_wo[:3, 3], T_wo[:3, :3]
    rays = np.asarray(cam.rays_opt)
    for v, u in [(0, 0), (0, 319), (239, 0), (239, 319), (120, 160)]:
        g = o + depth[v, u] * (R @ rays[v, u])
        Z = cam_z - h
        expect = np.array([o[0] - (v - cam_cfg.cy) / cam_cfg.fy * Z, o[1] - (u - cam_cfg.cx) / cam_cfg.fx * Z, h])
        np.testing.assert_allclose(g, expect, atol=5e-3)
    width_m = 320 / cam_cfg.fx * (cam_z - h)
    g_left = o + depth[120, 0] * (R @ rays[120, 0])
    g_right = o + depth[120, 319] * (R @ rays[120, 319])
    assert abs(np.linalg.norm(g_left - g_right) - width_m * 319 / 320) < 0.01


def test_another_resolution_and_principal_point():
    """A 64 × 48 camera with an off-centre principal point: the image has that shape and the ray
    through (cx, cy) is the optical axis."""
    cam_cfg = sensor_suite(
        **{
            "camera.width": 64,
            "camera.height": 48,
            "camera.fx": 50.0,
            "camera.fy": 55.0,
            "camera.cx": 30.0,
            "camera.cy": 20.0,
        }
    ).camera
    cam = rm.camera_for(cam_cfg)
    z = np.full((21, 21), 500.0, np.float32)
    scene = scene_of(z, 50.0, np.full((500, 500, 3), 60, np.uint8), 2.0)
    img = np.asarray(render(CFG, scene, cam, [0.0, 0.0, 540.0], [1.0, 0, 0, 0])["rgb"][0])
    assert img.shape == (48, 64, 3)
    np.testing.assert_allclose(np.asarray(cam.rays_opt[20, 30]), [0.0, 0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(np.asarray(cam.rays_opt[0, 0]), [-30.0 / 50.0, -20.0 / 55.0, 1.0], atol=1e-6)


def test_a_ridge_hides_the_valley_behind_it():
    dx = 5.0
    yy, xx = np.mgrid[0:201, 0:201] * dx - 500.0
    valley = np.full(xx.shape, 700.0)
    ridge = valley + 90.0 * np.exp(-((xx - 100.0) ** 2) / (2 * 8.0**2))
    tex = np.zeros((1000, 1000, 3), np.uint8)
    cols_x = -500.0 + (np.arange(1000) + 0.5)
    tex[:, np.abs(cols_x - 100.0) < 25.0] = (255, 0, 0)  # the ridge is red
    tex[:, cols_x > 140.0] = (0, 0, 255)  # the valley beyond it blue
    # Oblique: pitch the camera 20° below the horizon, looking east (+x) from 60 m above the floor.
    cam_cfg = sensor_suite(**{"camera.mount.rpy_rad": [0.0, float(np.deg2rad(20.0)), 0.0]}).camera
    cam = rm.camera_for(cam_cfg)
    p, q = np.array([0.0, 0.0, 760.0]), np.array([1.0, 0, 0, 0])
    with_ridge = np.asarray(render(CFG, scene_of(ridge.astype(np.float32), dx, tex, 1.0), cam, p, q)["rgb"][0])
    without = np.asarray(render(CFG, scene_of(valley.astype(np.float32), dx, tex, 1.0), cam, p, q)["rgb"][0])
    centre = np.s_[110:130, 150:170]
    assert np.all(without[centre][..., 2] > 200)  # the flat valley floor is seen along the axis
    assert np.all(with_ridge[centre][..., 0] > 200) and np.all(with_ridge[centre][..., 2] < 50)  # the ridge blocks it
    d_ridge = np.asarray(
        rm.render_depth_m(
            CFG,
            scene_of(ridge.astype(np.float32), dx, tex, 1.0),
            cam,
            jnp.asarray(p[None], jnp.float32),
            jnp.asarray(q[None], jnp.float32),
        )[0]
    )
    fine = rm.RenderConfig(march_steps=4000, refine_steps=30)
    d_fine = np.asarray(
        rm.render_depth_m(
            fine,
            scene_of(ridge.astype(np.float32), dx, tex, 1.0),
            cam,
            jnp.asarray(p[None], jnp.float32),
            jnp.asarray(q[None], jnp.float32),
        )[0]
    )
    assert np.array_equal(np.isnan(d_ridge), np.isnan(d_fine))
    # Level, the camera sees sky above the horizon: sky colour, depth NaN (0 in a depth PNG).
    level = rm.camera_for(sensor_suite(**{"camera.mount.rpy_rad": [0.0, 0.0, 0.0]}).camera)
    flat_scene = scene_of(valley.astype(np.float32), dx, tex, 1.0)
    d_level = np.asarray(
        rm.render_depth_m(CFG, flat_scene, level, jnp.asarray(p[None], jnp.float32), jnp.asarray(q[None], jnp.float32))[
            0
        ]
    )
    assert np.isnan(d_level[:100]).all() and not np.isnan(d_level[200:]).any()
    sky = np.asarray(render(CFG, flat_scene, level, p, q)["rgb"][0])[10, 10]
    np.testing.assert_array_equal(sky, np.round(np.asarray(CFG.sky_rgb) * 255).astype(np.uint8))
    np.testing.assert_allclose(d_ridge, d_fine, atol=0.05, equal_nan=True)  # the default march finds the first hit


@pytest.fixture(scope="module")
def default_scene(default_region):
    region = terrain.load_region(*default_region)
    from rfodg_jax.render.texture import texture_of

    return region, rm.make_scene(region.heightfield(), texture_of(region))


def test_frames_register_to_the_orthophoto_with_sift(default_scene):
    """Frames at 100 m above the default region match the orthophoto crop under them (SIFT + RANSAC
    homography): inlier ratio ≥ 0.9 and the frame centre geolocated within 1 m."""
    region, scene = default_scene
    hf, g = scene.hf, region.ortho_grid
    cam = rm.camera_for(sensor_suite().camera)
    rng = np.random.default_rng(11)
    n = 6
    x, y = rng.uniform(-2500, 2500, n), rng.uniform(-900, 900, n)
    z = np.asarray(height_at(hf, jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))) + 100.0
    yaw = rng.uniform(0, 2 * np.pi, n)
    p = np.c_[x, y, z]
    q = np.stack([quat_rpy(0.03, -0.02, a) for a in yaw])
    imgs = np.asarray(render(CFG, scene, cam, p, q)["rgb"])
    depth = np.asarray(rm.render_depth_m(CFG, scene, cam, jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32)))
    sift = cv2.SIFT_create()
    for f in range(n):
        o, R = (
            np.asarray(a, np.float64)
            for a in rm.camera_pose_w(cam, jnp.asarray(p[f], jnp.float32), jnp.asarray(q[f], jnp.float32))
        )
        truth = o + depth[f, 120, 160] * (R @ np.asarray(cam.rays_opt[120, 160], np.float64))
        half = 140.0
        c0, r0 = int((truth[0] - half - g.x_left_m) / g.res_m), int((g.y_top_m - truth[1] - half) / g.res_m)
        crop = np.ascontiguousarray(
            region.ortho_rgb[r0 : r0 + int(2 * half / g.res_m), c0 : c0 + int(2 * half / g.res_m)]
        )
        # Bring the map crop to the frame's nominal ground sampling (known from the altitude), as
        # image-to-map registration does; SIFT then matches like with like.
        s = g.res_m / (100.0 / 277.19)
        crop = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        k1, d1 = sift.detectAndCompute(cv2.cvtColor(imgs[f], cv2.COLOR_RGB2GRAY), None)
        k2, d2 = sift.detectAndCompute(cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY), None)
        good = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.75 * b.distance]
        assert len(good) >= 15, f"frame {f}: only {len(good)} SIFT matches"
        src = np.float32([k1[a.queryIdx].pt for a in good])
        dst = (np.float32([k2[a.trainIdx].pt for a in good]) + 0.5) / s - 0.5  # crop pixels (cv2.resize centres)
        H, mask = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
        c = H @ np.array([160.0, 120.0, 1.0])
        col, row = c[0] / c[2], c[1] / c[2]
        est = np.array([g.x_left_m + (c0 + col + 0.5) * g.res_m, g.y_top_m - (r0 + row + 0.5) * g.res_m])
        assert mask.mean() >= 0.9, f"frame {f}: inlier ratio {mask.mean():.2f}"
        assert np.linalg.norm(est - truth[:2]) < 1.0, (
            f"frame {f}: geolocation error {np.linalg.norm(est - truth[:2]):.2f} m"
        )


@pytest.mark.slow  # CI budget: a compile of its own (runs with pytest -m slow)
def test_appearance_variations_change_frames_reproducibly(default_scene):
    region, scene = default_scene
    cam = rm.camera_for(sensor_suite().camera)
    hf = scene.hf
    p = np.array([[300.0, 100.0, float(height_at(hf, 300.0, 100.0)) + 90.0]] * 2)
    q = np.array([[1.0, 0, 0, 0]] * 2)
    base = np.asarray(render(CFG, scene, cam, p, q)["rgb"])
    from omegaconf import OmegaConf

    for comp in APPEARANCE_ON:
        acfg = app.AppearanceConfig.from_cfg(OmegaConf.create({comp: APPEARANCE_ON[comp]}))
        vals = app.draw(acfg, jax.random.PRNGKey(3))
        assert set(vals) == {n for n, _ in acfg.ranges}
        look = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (2,)), app.to_internal(vals))
        rc = rm.RenderConfig(appearance=acfg)
        keys = jax.random.split(jax.random.PRNGKey(1), 2)
        a = np.asarray(render(rc, scene, cam, p, q, look, keys)["rgb"])
        b = np.asarray(render(rc, scene, cam, p, q, look, keys)["rgb"])
        assert np.array_equal(a, b), comp  # reproducible from the keys
        diff = np.abs(a.astype(int) - base.astype(int)).mean()
        assert diff > 1.0, (comp, diff)  # and it really changes the frame
        if comp == "noise":  # noise differs between frames of the same pose; nothing else does
            assert not np.array_equal(a[0], a[1])
        else:
            assert np.array_equal(a[0], a[1])
    # The sun over flat ground keeps its brightness (the shading is relative to level ground).
    acfg = app.AppearanceConfig.from_cfg(OmegaConf.create({"sun": APPEARANCE_ON["sun"]}))
    look = app.to_internal(app.draw(acfg, jax.random.PRNGKey(0)))
    assert abs(float(app.sun_shade(acfg, look, jnp.array([0.0, 0.0, 1.0]))) - 1.0) < 1e-6


# ------------------------------------------------------------------------------------------------
# Frames in a dataset


def test_every_named_frame_exists_and_no_frame_lacks_a_row(rendered):
    m = json.loads((rendered / "manifest.json").read_text())
    assert m["sensors"]["camera"]["frames_rendered"] and m["render"]["enabled"]
    names, dnames, tables = set(), set(), []
    for s in m["shards"]:
        t = pq.read_table(rendered / s["path"])
        tables.append(t)
        names |= set(t.column("image_name").drop_null().to_pylist())
        dnames |= set(t.column("depth_name").drop_null().to_pylist())
    on_disk = {str(p.relative_to(rendered)) for p in (rendered / "data_recordings").rglob("*.png")}
    assert on_disk == names | dnames and len(names) == len(dnames) == m["summary"]["frames"] > 0
    assert not list((rendered / "data_recordings").rglob("*.tmp"))
    import pyarrow as pa

    t = pa.concat_tables(tables)
    col = {
        c: np.asarray(t.column(c).to_pylist(), object if c.endswith("name") else float)
        for c in ("image_name", "depth_name", "timestamp", "flight_id", "tz", "terrain_elevation")
    }
    framed = np.array([n is not None for n in col["image_name"]])
    ts, fid = col["timestamp"][framed], col["flight_id"][framed].astype(int)
    # At 1 Hz on the 200 Hz rows: rows 0, 200, 400, 600 of each 3 s flight.
    assert sorted(set(np.round(ts, 6))) == [0.0, 1.0, 2.0, 3.0]
    assert all(
        n == f"data_recordings/flight_{i:06d}/frame_{int(round(x)):06d}.png"
        for n, i, x in zip(col["image_name"][framed], fid, ts)
    )
    for n, dn, tz, terr in list(
        zip(*(col[c][framed] for c in ("image_name", "depth_name", "tz", "terrain_elevation")))
    )[:6]:
        img = cv2.imread(str(rendered / n), cv2.IMREAD_UNCHANGED)
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8
        d = cv2.imread(str(rendered / dn), cv2.IMREAD_UNCHANGED)
        assert d.shape == (240, 320) and d.dtype == np.uint16
        # The centre pixel looks (nearly) straight down: its depth is about the height above terrain.
        assert abs(d[120, 160] * 0.002 - (tz - 0.05 - terr)) < 3.0
    assert all(set(f["appearance"]) == {"azimuth_deg", "elevation_deg", "sigma"} for f in m["flights"])
    assert m["render"]["depth"]["scale_m"] == 0.002 and m["sensors"]["camera"]["camera_info"]["K"][0] == 277.19
    T = np.array(m["sensors"]["camera"]["T_base_sensor"]).reshape(4, 4)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-4)  # the optical axis looks down base_link's −z


def test_missing_frames_make_a_rerun_redo_their_shard(rendered, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(rendered, out)
    m = json.loads((out / "manifest.json").read_text())
    victim = sorted((out / "data_recordings").rglob("frame_*.png"))[-1]
    victim.unlink()
    before = {s["path"]: (out / s["path"]).stat().st_mtime_ns for s in m["shards"]}
    generate(cfg(*FRAMES, f"output.dir={out}"))
    assert victim.exists()
    m2 = json.loads((out / "manifest.json").read_text())
    # The flights of the shards kept from the first run still count their frames.
    assert m2["summary"]["frames"] == m["summary"]["frames"]
    assert [f["frames"] for f in m2["flights"]] == [f["frames"] for f in m["flights"]]
    after = {
        s["path"]: (out / s["path"]).stat().st_mtime_ns
        for s in json.loads((out / "manifest.json").read_text())["shards"]
    }
    changed = [k for k in before if before[k] != after[k]]
    assert len(changed) == 1  # only the shard that named the missing frame was redone


def test_render_off_writes_no_frames_and_no_names(tmp_path, default_region):
    out = tmp_path / "noframes"
    generate(cfg(*TINY, f"output.dir={out}", "render.enabled=false"))
    m = json.loads((out / "manifest.json").read_text())
    assert not m["sensors"]["camera"]["frames_rendered"] and not (out / "data_recordings").exists()
    t = pq.read_table(out / m["shards"][0]["path"])
    assert t.column("image_name").null_count == t.num_rows and "depth_name" not in t.column_names


def test_the_in_memory_stream_yields_what_the_job_writes(rendered):
    """rfodg_jax.job.stream flies the job's config without touching disk: its rows equal the written
    shards bit for bit (same batch size) and its frames the written PNGs (within one level)."""
    from rfodg_jax.dataset.reader import Dataset
    from rfodg_jax.job.stream import stream

    ds = Dataset(rendered)
    seen = {}
    for chunk in stream(cfg(*FRAMES)):
        assert isinstance(chunk.columns["tx"], jax.Array)  # device arrays, not host copies
        for j, fid in enumerate(chunk.flight_ids):
            if not chunk.valid[j]:
                continue
            a = seen.setdefault(int(fid), {"tx": [], "linear_acc_x": [], "lidar_range": []})
            n = max(0, min(chunk.columns["tx"].shape[0], int(chunk.n_rows[j]) - chunk.row0))
            for c in a:
                a[c].append(np.asarray(chunk.columns[c][:n, j]))
            for f, r in enumerate(chunk.frame_rows):
                if r < chunk.n_rows[j]:
                    png = ds.image(f"data_recordings/flight_{int(fid):06d}/frame_{r // 200:06d}.png")
                    assert np.abs(np.asarray(chunk.frames[f, j]).astype(int) - png).max() <= 1
                    if chunk.depth is not None:
                        d = ds.image(f"data_recordings/flight_{int(fid):06d}/depth_{r // 200:06d}.png")
                        assert np.abs(np.asarray(chunk.depth[f, j]).astype(int) - d).max() <= 1
    assert sorted(seen) == ds.flight_ids
    for fid, a in seen.items():
        rows = ds.flight_arrays(fid, list(a))
        for c, parts in a.items():
            np.testing.assert_array_equal(np.concatenate(parts), rows[c])


# ------------------------------------------------------------------------------------------------
# The structure-of-arrays renderer (render.march=soa)


def test_soa_refinement_stages_split_the_halvings():
    from rfodg_jax.render.soa import refine_stages

    assert [refine_stages(n) for n in (0, 3, 4, 6, 7, 12)] == [[], [3], [2, 2], [3, 3], [3, 2, 2], [3, 3, 3, 3]]
    assert all(sum(refine_stages(n)) == n and max(refine_stages(n) or [0]) <= 3 for n in range(65))
    assert "soa" in rm.MARCH_MODES and rm.RenderConfig.from_cfg({"march": "soa"}).march == "soa"


def _ridge_views():
    """A 90 m ridge over rolling ground (5 m grid, a blurred noise texture at 1 m), three 32 × 24
    cameras (nadir, 20° below the horizon, 52° oblique) and five views (camera, position, attitude):
    nadir, the ridge hiding the valley behind it, over the horizon, oblique across the ridge and a
    high nadir one whose footprint leaves the map."""
    dx = 5.0
    yy, xx = np.mgrid[0:201, 0:201] * dx - 500.0
    z = 700.0 + 90.0 * np.exp(-((xx - 100.0) ** 2) / (2 * 8.0**2)) + 6.0 * np.sin(xx / 37.0) * np.cos(yy / 23.0)
    rng = np.random.default_rng(4)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (1000, 1000, 3), dtype=np.uint8), (0, 0), 2.0)
    scene = scene_of(z.astype(np.float32), dx, tex, 1.0)
    small = {"camera.width": 32, "camera.height": 24, "camera.fx": 27.7, "camera.fy": 27.7, "camera.cx": 16.0}
    small["camera.cy"] = 12.0
    cams = [
        rm.camera_for(sensor_suite(**small, **{"camera.mount.rpy_rad": list(rpy)}).camera)
        for rpy in ([0.0, 1.5708, 0.0], [0.0, float(np.deg2rad(20.0)), 0.0], [0.0, 0.9, 0.0])
    ]
    views = [
        (0, [30.0, -40.0, 800.0], quat_rpy(0.03, -0.02, 0.4)),
        (1, [0.0, 0.0, 760.0], quat_rpy(0.0, 0.0, 0.0)),
        (1, [-200.0, 150.0, 790.0], quat_rpy(0.05, -0.1, 2.5)),
        (2, [-150.0, -60.0, 850.0], quat_rpy(-0.05, 0.05, 0.3)),
        (0, [0.0, 0.0, 2200.0], quat_rpy(0.0, 0.0, 0.0)),
    ]
    return scene, cams, views


def test_soa_frames_are_the_unrolled_frames():
    """render.march=soa (rays as component arrays, staged straight-line refinement) draws the frames
    of the unrolled form: the same hit / sky pixels and colours within one level of 255 on ≥ 99.5 %
    of pixels (measured: all), from a nadir view, a ridge hiding the valley behind it, a view over
    the horizon, a 52° oblique one across the ridge and a high one whose footprint leaves the map.
    32 × 24 frames: the renderer's compile is the cost."""
    scene, cams, views = _ridge_views()
    out = {}
    for march in ("unrolled", "soa"):
        cfg = rm.RenderConfig(march_steps=16, refine_steps=6, march=march, depth=True, depth_scale_m=0.05)
        frames = [render(cfg, scene, cams[c], p, q) for c, p, q in views]
        out[march] = [(np.asarray(f["rgb"][0]).astype(int), np.asarray(f["depth"][0])) for f in frames]
    for (_, p, _), (a, da), (b, db) in zip(views, out["unrolled"], out["soa"]):
        assert np.array_equal(da > 0, db > 0), p  # the same pixels hit terrain
        assert (np.abs(a - b).max(-1) <= 1).mean() >= 0.995, p
        assert np.abs(da.astype(float) - db).max() <= 2, p  # depth within 0.1 m
    hits = [float((d > 0).mean()) for _, d in out["soa"]]
    assert hits[0] == 1.0 and 0.0 < hits[2] < 1.0 and 0.0 < hits[4] < 1.0, hits  # sky and off-map pixels too
    # The ridge hides the valley: the oblique view's centre sees the near slope (≈ 100 m away), not the floor beyond.
    assert out["soa"][1][1][12, 16] * 0.05 < 140.0


@pytest.mark.slow  # CI budget: three renderer compiles with every appearance variation on
def test_soa_appearance_triangles_and_big_grids_are_the_unrolled_frames(monkeypatch):
    """soa with every appearance variation on (sun, season, haze, exposure, sensor noise: the (N, 3)
    code after its lookups), on the triangle surface MuJoCo collides with, draws unrolled's frames
    (hits, depth within 0.1 m, colours within one level on ≥ 99.5 % of pixels); and the gathers by
    (row, column) that grids past int32's flat index take give the flat-index frames bit for bit."""
    from omegaconf import OmegaConf

    from rfodg_jax.core.heightfield import with_surface
    from rfodg_jax.render import soa

    scene, cams, views = _ridge_views()
    scene = rm.Scene(with_surface(scene.hf, "triangles"), scene.tex, scene.z_lo_pyr, scene.z_hi_pyr, scene.bounds_m)
    acfg = app.AppearanceConfig.from_cfg(OmegaConf.create(APPEARANCE_ON))
    look = jax.tree_util.tree_map(lambda v: v[None], app.to_internal(app.draw(acfg, jax.random.PRNGKey(3))))
    keys = jax.random.split(jax.random.PRNGKey(1), 1)
    # a fresh jit per run, so that the patched limit is traced rather than a cached program reused
    fresh = lambda: jax.jit(rm.render_frames.__wrapped__, static_argnames=("cfg", "vmap_frames"))
    out = {}
    flat = soa.INDEX_LIMIT
    for name, march, limit in (("unrolled", "unrolled", flat), ("soa", "soa", flat), ("rc", "soa", 0)):
        monkeypatch.setattr(soa, "INDEX_LIMIT", limit)  # 0: every gather by (row, column)
        cfg = rm.RenderConfig(march_steps=16, refine_steps=6, march=march, depth=True, depth_scale_m=0.05)
        cfg = dataclasses.replace(cfg, appearance=acfg)
        f = fresh()
        pose = lambda p, q: (jnp.asarray([p], jnp.float32), jnp.asarray([q], jnp.float32))
        frames = [f(cfg, scene, cams[c], *pose(p, q), look, keys) for c, p, q in views]
        out[name] = [(np.asarray(fr["rgb"][0]).astype(int), np.asarray(fr["depth"][0])) for fr in frames]
    for (_, p, _), (a, da), (b, db), (c, dc) in zip(views, out["unrolled"], out["soa"], out["rc"]):
        assert np.array_equal(b, c) and np.array_equal(db, dc), p  # by (row, column): the same frame
        assert np.array_equal(da > 0, db > 0), p
        assert np.abs(da.astype(float) - db).max() <= 2, p
        assert (np.abs(a - b).max(-1) <= 1).mean() >= 0.995, p
    base = rm.RenderConfig(march_steps=16, refine_steps=6, march="soa")
    plain = np.asarray(render(base, scene, cams[0], views[0][1], views[0][2])["rgb"][0]).astype(int)
    assert np.abs(out["soa"][0][0] - plain).mean() > 5.0  # the variations do change the frame


def _soa_against_unrolled(out, views, depth_scale_m):
    """Per view, soa's frame against unrolled's: (fraction of pixels within one level of 255 and
    fraction identical, both over the pixels whose hit did not move; fraction whose hit moved,
    more than 0.1 m). Asserts the same pixels hit terrain and that a hit moves only nearer: where
    one march step crosses the surface more than once (grazing rays over ridges), soa's refinement
    keeps the first crossing and unrolled's bisection may keep a later one, an occluded point."""
    within, same, moved_frac = [], [], []
    for (_, p, _), (a, da), (b, db) in zip(views, out["unrolled"], out["soa"]):
        assert np.array_equal(da > 0, db > 0), p  # the same pixels hit terrain
        moved = np.abs(da.astype(float) - db) > max(1.0, 0.1 / depth_scale_m)
        assert np.all(db[moved] < da[moved]), p  # only ever to a nearer crossing
        diff = np.abs(a - b).max(-1)[~moved]
        within.append((diff <= 1).mean())
        same.append((diff == 0).mean())
        moved_frac.append(moved.mean())
    return np.array(within), np.array(same), np.array(moved_frac)


@pytest.mark.slow  # CI budget: four 320×240 renderer compiles (about 20 s on the 2-core CPU)
def test_soa_frames_are_the_unrolled_frames_on_the_default_region(default_scene):
    """On the default job's terrain, orthophoto, camera and render settings (320×240, march_steps 16,
    refine_steps 6), with either texture filter, soa draws unrolled's frames: the same hit pixels,
    depth within 0.1 m and every pixel within one level of 255 (measured: ≥ 99.9 % of each frame's
    pixels identical), from the nadir camera and a 52° oblique one, 40-110 m above the
    terrain (the default flights), 600 m and 1,500 m (trilinear's coarse mip levels). A camera 20°
    below the horizon (its upper rows see sky) has grazing rays: there soa's hit moves nearer on
    < 0.5 % of pixels (measured 0-0.2 %), where unrolled's bisection took a farther, occluded
    crossing (soa's was the 4000-sample march's in each, measured once: docs/rendering.md)."""
    _, scene = default_scene
    hf = scene.hf
    rpys = ([0, 1.5708, 0], [0, 0.9, 0], [0, 0.35, 0])
    cams = [rm.camera_for(sensor_suite(**{"camera.mount.rpy_rad": rpy}).camera) for rpy in rpys]
    rng = np.random.default_rng(5)
    n = 6
    x, y = rng.uniform(-2500, 2500, n), rng.uniform(-900, 900, n)
    agl = np.r_[rng.uniform(40, 110, n - 2), 600.0, 1500.0]
    z = np.asarray(height_at(hf, jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))) + agl
    q = quat_rpy(rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), rng.uniform(0, 2 * np.pi, n))
    p = np.c_[x, y, z]
    views = [(c, p[f], q[f]) for c in range(len(cams)) for f in range(n)]
    scale_m = 0.1  # 16-bit counts reach 6553 m, past max_depth_m: every hit has a count
    for texture_filter in rm.TEXTURE_FILTERS:
        out = {}
        for march in ("unrolled", "soa"):
            over = {"march": march, "texture_filter": texture_filter, "depth": True, "depth_scale_m": scale_m}
            cfg = rm.RenderConfig.from_cfg(schema.default("render", **over))
            assert (cfg.march_steps, cfg.refine_steps) == (16, 6)  # the default job's settings
            frames = [render(cfg, scene, c, p, q) for c in cams]
            out[march] = [
                (np.asarray(fr["rgb"][f]).astype(int), np.asarray(fr["depth"][f])) for fr in frames for f in range(n)
            ]
        within, same, moved = _soa_against_unrolled(out, views, scale_m)
        assert within.min() == 1.0 and same.min() >= 0.998, (texture_filter, within, same)
        assert moved[: 2 * n].max() == 0.0 and moved.max() < 0.005, (texture_filter, moved)
        hit = np.array([(d > 0).mean() for _, d in out["soa"]]).reshape(len(cams), n)
        assert hit[:2].min() == 1.0 and hit[2].min() > 0.0 and hit[2].max() < 1.0, hit  # sky in the last


def test_frames_rendered_in_many_chunks_side_by_side_are_the_same_files(rendered, tmp_path, monkeypatch):
    """The job renders a batch's frames in chunks of render.batch_frames, on the CPU several chunks
    at once from host threads (stage.RenderStage.cpu_calls): in chunks of two frames, many calls
    side by side, every frame and depth PNG is the one-call job's, byte for byte, under its name.
    The scene made to compile the renderer during the set-up is the one the job renders with: its
    height pyramids are made once a job, not again by the runner."""
    from rfodg_jax.job.generate import generate
    from rfodg_jax.render import stage

    out = tmp_path / "chunks"
    calls, scenes = [], []
    real, make_scene = stage.render_frames, rm.make_scene

    def counted(*a, **k):
        calls.append(a[3].shape[0])
        return real(*a, **k)

    monkeypatch.setattr(stage, "render_frames", counted)
    monkeypatch.setattr(rm, "make_scene", lambda hf, tex: scenes.append(tex) or make_scene(hf, tex))
    generate(cfg(*FRAMES, "render.batch_frames=2", f"output.dir={out}"))
    pngs = sorted(p.relative_to(rendered) for p in (rendered / "data_recordings").rglob("*.png"))
    assert len(pngs) > 8 and set(calls) == {2} and len(calls) >= len(pngs) // 4  # frames and depths: many calls
    assert len(scenes) == 1
    assert sorted(p.relative_to(out) for p in (out / "data_recordings").rglob("*.png")) == pngs
    for p in pngs:
        assert (out / p).read_bytes() == (rendered / p).read_bytes(), p


def test_the_height_pyramids_are_the_lowest_and_highest_node_in_each_window():
    """Level k of the scene's min / max pyramids holds, at each node, the lowest / highest node within
    2^k cells (Chebyshev distance, the grid's edges clamped), less / plus 0.01 m; the last level
    holds the whole grid's range. Against a direct window scan on an odd-sized grid."""
    rng = np.random.default_rng(3)
    z = (rng.random((37, 53)) * 300.0 + 700.0).astype(np.float32)
    scene = rm.make_scene(make_heightfield(z, 0.0, 0.0, 10.0, 10.0), None)
    lo, hi = np.asarray(scene.z_lo_pyr), np.asarray(scene.z_hi_pyr)
    ny, nx = z.shape
    radii = [2**k for k in range(int(np.ceil(np.log2(max(ny, nx)))) + 1)]
    assert lo.shape == hi.shape == (len(radii) + 1, ny, nx)
    for k, r in enumerate(radii):
        want_lo = np.empty_like(z)
        want_hi = np.empty_like(z)
        for i in range(ny):
            for j in range(nx):
                w = z[max(i - r, 0) : i + r + 1, max(j - r, 0) : j + r + 1]
                want_lo[i, j], want_hi[i, j] = w.min(), w.max()
        np.testing.assert_array_equal(lo[k], want_lo - 0.01, err_msg=f"level {k}")
        np.testing.assert_array_equal(hi[k], want_hi + 0.01, err_msg=f"level {k}")
    np.testing.assert_array_equal(lo[-1], np.full_like(z, z.min()) - 0.01)
    np.testing.assert_array_equal(hi[-1], np.full_like(z, z.max()) + 0.01)
