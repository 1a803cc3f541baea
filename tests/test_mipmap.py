"""Texture filtering by each pixel's ground footprint (render.texture_filter): the mip-map pyramid, the
ray-differential footprint, alias-free frames from high altitude against an independent box-filtered
reference, and frames unchanged from the bilinear filter where a pixel covers at most one texel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import sensor_suite
from omegaconf import OmegaConf

from rfodg_jax.core import schema
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.core.heightfield import height_at, make_heightfield
from rfodg_jax.core.math3d import rpy_to_quat_wxyz
from rfodg_jax.render import appearance as app
from rfodg_jax.render import raymarch as rm
from rfodg_jax.render import texture as tx

# The job's defaults (render.* of the schema), one per filter; each compiles its renderer once.
CFGS = {f: rm.RenderConfig.from_cfg(schema.default("render", texture_filter=f)) for f in rm.TEXTURE_FILTERS}

# A flat plane at 500 m under a 2000 × 1800 texel orthophoto at 1 m (x ∈ [−1000, 1000], y ∈ [−900, 900]):
# odd sizes appear on the way down the pyramid (… 250 × 225, 125 × 113, 63 × 57 …).
GROUND_M, TEX_W, TEX_H, X_LEFT, Y_TOP = 500.0, 2000, 1800, -1000.0, 900.0


def render(cfg, scene, cam, p, q, vmap_frames=1):
    """Frames one at a time (the CPU's default: a frame whose pixels are all magnified takes the
    bilinear lookup), or ``vmap_frames`` side by side (every pixel takes both mip levels' lookups)."""
    p, q = jnp.asarray(np.atleast_2d(p), jnp.float32), jnp.asarray(np.atleast_2d(q), jnp.float32)
    n = p.shape[0]
    looks = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n,)), app.to_internal({}))
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return np.asarray(rm.render_frames(cfg, scene, cam, p, q, looks, keys, vmap_frames=vmap_frames)["rgb"])


def texel_centres():
    """World (x, y) of every texel centre: (H, W) each."""
    col, row = np.meshgrid(np.arange(TEX_W), np.arange(TEX_H))
    return X_LEFT + col + 0.5, Y_TOP - row - 0.5


def checker():
    """±1 per texel: a checkerboard of 1 m squares, the highest frequency the orthophoto holds."""
    col, row = np.meshgrid(np.arange(TEX_W), np.arange(TEX_H))
    return np.where((row + col) % 2 == 0, 1.0, -1.0)


def flat_scene(texture_dn, z=None):
    z = np.full((19, 21), GROUND_M, np.float32) if z is None else z  # nodes every 100 m, south-up
    hf = make_heightfield(z, X_LEFT, Y_TOP - (z.shape[0] - 1) * 100.0, 100.0, 100.0)
    rgb = np.repeat(np.clip(np.round(texture_dn), 0, 255).astype(np.uint8)[..., None], 3, -1)
    return rm.make_scene(hf, tx.make_texture(rgb, X_LEFT, Y_TOP, 1.0))


@pytest.fixture(scope="module")
def cam_cfg():
    return sensor_suite().camera


@pytest.fixture(scope="module")
def cam(cam_cfg):
    return rm.camera_for(cam_cfg)


def pose_w(cam, p, q):
    o, R = rm.camera_pose_w(cam, jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32))
    return np.asarray(o, np.float64), np.asarray(R, np.float64)


def ground_of(o, R, xy_opt):
    """Where optical-frame rays (…, 2) through (x, y, 1) meet the plane z = GROUND_M: (…, 2) world x, y."""
    d = np.concatenate([xy_opt, np.ones(xy_opt.shape[:-1] + (1,))], -1) @ R.T
    s = (GROUND_M - o[2]) / d[..., 2]
    return o[:2] + s[..., None] * d[..., :2]


def box_mean_nadir(tex_dn, o, R, cam_cfg):
    """The exact area-mean of the piecewise-constant texture over every pixel's ground footprint, for a
    camera whose footprints are axis-aligned rectangles (nadir, yaw 0): a summed-area table, bilinear
    between texel corners (exact for a piecewise-constant image)."""
    sat = np.zeros((TEX_H + 1, TEX_W + 1))
    sat[1:, 1:] = np.cumsum(np.cumsum(tex_dn, 0), 1)

    def integral(X, Y):  # ∫∫ over [0, X] × [0, Y] in texel units (X east, Y south from the top-left corner)
        i, j = np.clip(np.floor(X).astype(int), 0, TEX_W - 1), np.clip(np.floor(Y).astype(int), 0, TEX_H - 1)
        fx, fy = X - i, Y - j
        top = sat[j, i] * (1 - fx) + sat[j, i + 1] * fx
        return top * (1 - fy) + (sat[j + 1, i] * (1 - fx) + sat[j + 1, i + 1] * fx) * fy

    u, v = np.meshgrid(np.arange(cam_cfg.width), np.arange(cam_cfg.height))
    corners = [
        ground_of(o, R, np.stack([(u + du - cam_cfg.cx) / cam_cfg.fx, (v + dv - cam_cfg.cy) / cam_cfg.fy], -1))
        for du in (-0.5, 0.5)
        for dv in (-0.5, 0.5)
    ]
    X = np.stack([(c[..., 0] - X_LEFT) for c in corners])
    Y = np.stack([(Y_TOP - c[..., 1]) for c in corners])
    X0, X1, Y0, Y1 = X.min(0), X.max(0), Y.min(0), Y.max(0)
    assert X0.min() > 0 and Y0.min() > 0 and X1.max() < TEX_W and Y1.max() < TEX_H  # the frame sees only texture
    area = (X1 - X0) * (Y1 - Y0)
    return (integral(X1, Y1) - integral(X0, Y1) - integral(X1, Y0) + integral(X0, Y0)) / area


def supersampled_mean(tex_dn, o, R, cam_cfg, n=8):
    """Mean of the piecewise-constant texture over n × n sub-pixel rays per pixel, projected to the
    plane in float64 (any camera pose)."""
    u, v = np.meshgrid(np.arange(cam_cfg.width), np.arange(cam_cfg.height))
    acc = np.zeros(u.shape)
    for a in (np.arange(n) + 0.5) / n - 0.5:
        for b in (np.arange(n) + 0.5) / n - 0.5:
            g = ground_of(o, R, np.stack([(u + a - cam_cfg.cx) / cam_cfg.fx, (v + b - cam_cfg.cy) / cam_cfg.fy], -1))
            col, row = np.floor(g[..., 0] - X_LEFT).astype(int), np.floor(Y_TOP - g[..., 1]).astype(int)
            assert col.min() >= 0 and row.min() >= 0 and col.max() < TEX_W and row.max() < TEX_H
            acc += tex_dn[row, col]
    return acc / (n * n)


# ------------------------------------------------------------------------------------------------
# The pyramid


def test_the_pyramid_is_the_box_average_of_each_level_and_the_image_stays_level_0():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (37, 50, 3), dtype=np.uint8)
    tex = tx.make_texture(img, 100.0, 200.0, 0.5)
    np.testing.assert_array_equal(np.asarray(tex.rgb), img)
    shapes = [(h, w) for _, h, w in tex.levels]
    assert shapes == [(37, 50), (19, 25), (10, 13), (5, 7), (3, 4), (2, 2), (1, 1)]
    # Level k+1 is the 2×2 mean of level k (odd sizes padded by repeating the last row / column),
    # computed exactly; each level is rounded once, so it is within 0.5 DN of the exact mean.
    exact, levels, xs, ys, lods = img.astype(np.float64), [], [], [], []
    for k, (_, h, w) in enumerate(tex.levels):
        if k:
            exact = np.pad(exact, ((0, exact.shape[0] % 2), (0, exact.shape[1] % 2), (0, 0)), mode="edge")
            exact = exact.reshape(exact.shape[0] // 2, 2, exact.shape[1] // 2, 2, 3).mean((1, 3))
        assert exact.shape[:2] == (h, w)
        # Level k's texel centres: x = x_left + (col + ½)·res·2^k, y = y_top − (row + ½)·res·2^k.
        col, row = np.meshgrid(np.arange(w), np.arange(h))
        xs.append(100.0 + (col.ravel() + 0.5) * 0.5 * 2**k)
        ys.append(200.0 - (row.ravel() + 0.5) * 0.5 * 2**k)
        lods.append(np.full(h * w, float(k)))
        levels.append(exact)
    # Read back through the packed layout: a lookup at level k (lod = k) at its texel centres returns the texel.
    got = jax.jit(jax.vmap(lambda x, y, lv: tx.sample_rgb_trilinear(tex, x, y, lv)))(
        *(jnp.asarray(np.concatenate(c), jnp.float32) for c in (xs, ys, lods))
    )
    got = np.asarray(got) * 255.0
    for k, (exact, n0) in enumerate(zip(levels, np.cumsum([0] + [len(c) for c in xs]))):
        h, w = exact.shape[:2]
        assert np.abs(got[n0 : n0 + h * w].reshape(h, w, 3) - exact).max() <= 0.5 + 1e-3, k
    # 4/3 of the image's bytes (+ the partly filled last row of each level).
    assert tex.texels.shape[1] == 50 and tex.texels.nbytes <= img.nbytes * 4 / 3 + len(tex.levels) * 50 * 3


def test_huge_textures_gather_by_row_and_column_with_the_same_result(monkeypatch):
    """Past int32 (≥ 2^31 texels) the lookup indexes (row, column) instead of one flat index: same values."""
    rng = np.random.default_rng(2)
    tex = tx.make_texture(rng.integers(0, 256, (45, 70, 3), dtype=np.uint8), 0.0, 45.0, 1.0)
    x, y = (jnp.asarray(rng.uniform(-2, 72, 3000), jnp.float32) for _ in range(2))
    lod = jnp.asarray(rng.uniform(-1, 7, 3000), jnp.float32)
    f = lambda: np.asarray(jax.jit(jax.vmap(lambda x, y, lv: tx.sample_rgb_trilinear(tex, x, y, lv)))(x, y, lod))
    flat = f()
    monkeypatch.setattr(tx, "FLAT_INDEX_LIMIT", 0)
    np.testing.assert_allclose(f(), flat, rtol=0, atol=1e-6)


def test_the_soa_lookups_are_the_per_point_lookups(monkeypatch):
    """The structure-of-arrays lookups (render.march=soa: arrays in, one array per channel out) give
    the per-point lookups' values bit for bit, by flat index and by (row, column) alike."""
    rng = np.random.default_rng(3)
    tex = tx.make_texture(rng.integers(0, 256, (45, 70, 3), dtype=np.uint8), 0.0, 45.0, 1.0)
    x, y = (jnp.asarray(rng.uniform(-2, 72, (30, 100)), jnp.float32) for _ in range(2))
    lod = jnp.asarray(rng.uniform(-1, 7, (30, 100)), jnp.float32)
    per_point = jax.vmap(jax.vmap(lambda x, y, lv: tx.sample_rgb_trilinear(tex, x, y, lv)))
    want = np.asarray(jax.jit(per_point)(x, y, lod))
    want_bil = np.asarray(jax.jit(jax.vmap(jax.vmap(lambda x, y: tx.sample_rgb(tex, x, y))))(x, y))
    for limit in (tx.FLAT_INDEX_LIMIT, 0):
        monkeypatch.setattr(tx, "FLAT_INDEX_LIMIT", limit)
        got = jax.jit(lambda x, y, lv: jnp.stack(tx.sample_rgb_trilinear_soa(tex, x, y, lv), -1))(x, y, lod)
        got_bil = jax.jit(lambda x, y: jnp.stack(tx.sample_rgb_soa(tex, x, y), -1))(x, y)
        np.testing.assert_array_equal(np.asarray(got), want)
        np.testing.assert_array_equal(np.asarray(got_bil), want_bil)


def test_bilinear_lookup_is_the_pre_pyramid_code():
    """sample_rgb reads level 0 of the packed texels exactly as the lookup before the pyramid read the image."""
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    tex = tx.make_texture(img, -10.0, 20.0, 0.7)
    x = jnp.asarray(rng.uniform(-12, 60, 4000), jnp.float32)
    y = jnp.asarray(rng.uniform(-30, 22, 4000), jnp.float32)

    def before(x_m, y_m):  # the lookup as it was, on the bare image
        rgb = jnp.asarray(img)
        h, w = rgb.shape[:2]
        u = jnp.clip((x_m - tex.x_left_m) / tex.res_m - 0.5, 0.0, w - 1.0)
        v = jnp.clip((tex.y_top_m - y_m) / tex.res_m - 0.5, 0.0, h - 1.0)
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, w - 2)
        j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, h - 2)
        fu, fv = u - i0, v - j0
        c = lambda j, i: rgb[j, i].astype(jnp.float32)
        top = c(j0, i0) * (1 - fu) + c(j0, i0 + 1) * fu
        bottom = c(j0 + 1, i0) * (1 - fu) + c(j0 + 1, i0 + 1) * fu
        return (top * (1 - fv) + bottom * fv) / 255.0

    a = np.asarray(jax.jit(jax.vmap(before))(x, y))
    b = np.asarray(jax.jit(jax.vmap(lambda x, y: tx.sample_rgb(tex, x, y)))(x, y))
    c = np.asarray(jax.jit(jax.vmap(lambda x, y: tx.sample_rgb_trilinear(tex, x, y, -0.5)))(x, y))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)  # magnification: the trilinear lookup is the bilinear one


def test_host_buffers_for_the_device_start_on_64_byte_boundaries():
    """transfer.aligned_empty (the texture's texels, the scene's pyramids, the orthophoto's strips):
    the shape and dtype asked, writable, its data on a 64-byte boundary (XLA on the CPU then takes
    it without a copy), for sizes that leave NumPy's own arrays off one."""
    from rfodg_jax.core import transfer

    offsets = set()
    for shape, dtype in [
        ((6154, 11606, 3), np.uint8),
        ((13, 658, 1658), np.float32),
        ((7,), np.float64),
        ((5, 3), np.int32),
    ]:
        a = transfer.aligned_empty(shape, dtype)
        assert a.shape == shape and a.dtype == dtype and a.flags.c_contiguous and a.flags.writeable
        assert a.ctypes.data % 64 == 0, (shape, a.ctypes.data % 64)
        a[...] = 1
        assert (a == 1).all()
        offsets.add(np.empty(shape, dtype).ctypes.data % 64)
    assert offsets != {0}  # plain NumPy arrays of these sizes are not all aligned: the helper is needed


def test_texture_filter_config():
    assert rm.RenderConfig().texture_filter == "trilinear"
    assert rm.RenderConfig.from_cfg(schema.default("render")).texture_filter == "trilinear"
    bil = rm.RenderConfig.from_cfg(schema.default("render", texture_filter="bilinear"))
    assert bil.manifest()["texture_filter"] == "bilinear" and "bilinear" in bil.manifest()["renderer"]
    assert "mip-mapped" in rm.RenderConfig().manifest()["renderer"]
    with pytest.raises(ConfigError, match=r"render\.texture_filter"):
        rm.RenderConfig.from_cfg(OmegaConf.create({"texture_filter": "anisotropic"}))


# ------------------------------------------------------------------------------------------------
# The footprint


def test_ray_differential_footprint_matches_neighbouring_hits_on_smooth_hills(cam):
    """On smooth terrain seen obliquely, the analytic footprint (ray differentials with the hit cell's
    surface slope) is the finite difference of neighbouring pixels' hit points."""
    yy, xx = np.mgrid[0:19, 0:21] * 100.0
    z = (GROUND_M + 60 * np.sin(xx / 300.0) * np.cos(yy / 250.0) + 0.1 * xx).astype(np.float32)
    scene = flat_scene(np.full((TEX_H, TEX_W), 128.0), z)
    p = np.array([-600.0, 50.0, float(height_at(scene.hf, -600.0, 50.0)) + 300.0])
    q = rpy_to_quat_wxyz(0.1, -0.6, 0.3)
    depth = np.asarray(rm.render_depth_m(CFGS["trilinear"], scene, cam, jnp.asarray(p[None]), jnp.asarray(q[None]))[0])
    assert not np.isnan(depth).any()
    o, R = rm.camera_pose_w(cam, jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32))
    d = cam.rays_opt.reshape(-1, 3) @ R.T
    hit = o + jnp.asarray(depth.reshape(-1))[:, None] * d
    du, dv = rm.pixel_steps_opt(cam.rays_opt)
    g = np.asarray(hit, np.float64).reshape(depth.shape + (3,))[..., :2]
    fd_u = np.linalg.norm(g[1:-1, 2:] - g[1:-1, :-2], axis=-1) / 2
    fd_v = np.linalg.norm(g[2:, 1:-1] - g[:-2, 1:-1], axis=-1) / 2
    fd = np.log2(np.maximum(fd_u, fd_v))

    def lod_err(slope):
        lod = rm.footprint_lod(d, jnp.asarray(depth.reshape(-1)), slope, du, dv, R, 1.0)
        lod = np.asarray(lod).reshape(depth.shape)
        return lod, np.abs(lod[1:-1, 1:-1] - fd)

    lod, err = lod_err(rm.surface_slope(scene.hf, hit[:, 0], hit[:, 1]))
    assert lod.min() < 0.0 < 1.0 < lod.max()  # the view spans magnification and minification
    assert np.median(err) < 1e-3 and np.percentile(err, 99) < 0.02, (np.median(err), np.percentile(err, 99))
    # The slope matters off nadir: a flat-ground normal would be 0.2 octave off here.
    _, err_flat = lod_err((jnp.zeros(hit.shape[0]), jnp.zeros(hit.shape[0])))
    assert np.median(err_flat) > 0.1


# ------------------------------------------------------------------------------------------------
# Alias-free frames


def test_a_checkerboard_from_1500_m_is_the_box_filtered_frame_not_moire(cam, cam_cfg):
    """Nadir from 1,500 m (a pixel covers 5.4 × 5.4 texels): a 1 m checkerboard (the orthophoto's
    Nyquist frequency), alone and plus a gentle 96 m grating. The box-filtered reference is the exact
    area mean of the texture over each pixel's ground footprint. The trilinear frame matches it (mean
    error < 1 DN, every pixel within 4 DN; measured 0.4 / 0.6 DN and 0.8 / 2.4 DN) and the checkerboard
    alone renders as flat grey (std < 0.5 DN); the bilinear frame, one point sample per pixel, is
    moiré (mean error > 10 DN, std > 15 DN; measured 15.6 DN and 21 DN)."""
    xc, yc = texel_centres()
    grating = 50.0 * np.sin(2 * np.pi * (0.8 * xc + 0.6 * yc) / 96.0)
    p, q = np.array([0.0, 0.0, GROUND_M + 1500.05]), np.array([1.0, 0.0, 0.0, 0.0])
    o, R = pose_w(cam, p, q)
    frames, errors = {}, {}
    textures = {"checker": 128.0 + 64.0 * checker(), "checker+grating": 128.0 + 64.0 * checker() + grating}
    for name, tex_dn in textures.items():
        tex_dn = np.clip(np.round(tex_dn), 0, 255)
        scene = flat_scene(tex_dn)
        ref = box_mean_nadir(tex_dn, o, R, cam_cfg)
        for f, cfg in CFGS.items():
            img = render(cfg, scene, cam, p, q)[0]
            assert (img[..., 0] == img[..., 1]).all()
            frames[name, f] = img[..., 0].astype(float)
            errors[name, f] = np.abs(frames[name, f] - ref)
    for name in ("checker", "checker+grating"):
        e = errors[name, "trilinear"]
        assert e.mean() < 1.0 and e.max() <= 4.0, (name, e.mean(), e.max())
        assert errors[name, "bilinear"].mean() > 10.0, (name, errors[name, "bilinear"].mean())
    assert frames["checker", "trilinear"].std() < 0.5, frames["checker", "trilinear"].std()
    assert frames["checker", "bilinear"].std() > 15.0, frames["checker", "bilinear"].std()


def test_an_oblique_view_of_the_checkerboard_is_grey_where_pixels_span_texels(cam, cam_cfg):
    """45° oblique from 400 m: footprints grow from 1.5 texels (bottom rows) to over 10 (top rows,
    stretched along the view). Against 8 × 8 supersampling of each pixel the trilinear frame is
    within 4 DN on average (measured 2.75: isotropic trilinear still blends in some of level 0 where
    a footprint spans 1–2 texels, the bottom rows); point sampling is not (> 10 DN, measured 14.9)."""
    tex_dn = np.round(128.0 + 64.0 * checker())
    scene = flat_scene(tex_dn)
    p = np.array([-700.0, 30.0, GROUND_M + 400.0])
    q = rpy_to_quat_wxyz(0.0, -np.pi / 4, 0.0)
    o, R = pose_w(cam, p, q)
    if R[0, 2] < 0:  # look toward +x (the side of the map with room)
        q = rpy_to_quat_wxyz(0.0, np.pi / 4, 0.0)
        o, R = pose_w(cam, p, q)
    ref = supersampled_mean(tex_dn, o, R, cam_cfg)
    err = {f: np.abs(render(cfg, scene, cam, p, q)[0][..., 0].astype(float) - ref) for f, cfg in CFGS.items()}
    assert err["trilinear"].mean() < 4.0, err["trilinear"].mean()
    assert err["bilinear"].mean() > 10.0, err["bilinear"].mean()


# ------------------------------------------------------------------------------------------------
# Low flights are unchanged


def test_frames_from_75_m_are_the_bilinear_frames_bit_for_bit(default_region):
    """At the default heights a pixel covers less than one orthophoto pixel (GSD 0.27 m at 75 m on the
    1 m orthophoto): the trilinear frames are exactly the bilinear ones, alone (one lookup) and side
    by side (both levels looked up, the level-0 weight 1). Each filter is compared with the other
    rendered the same way: over real terrain a frame rendered alone and the same frame rendered side
    by side are two programs, whose march may round a few pixels differently on some CPUs
    (docs/rendering.md#texture-filtering)."""
    from rfodg_jax.terrain import region as terrain

    region = terrain.load_region(*default_region)
    scene = rm.make_scene(region.heightfield(), tx.texture_of(region))
    cam = rm.camera_for(sensor_suite().camera)
    rng = np.random.default_rng(5)
    n = 3
    x, y = rng.uniform(-2500, 2500, n), rng.uniform(-900, 900, n)
    z = np.asarray(height_at(scene.hf, jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))) + 75.0
    p = np.c_[x, y, z]
    q = np.stack([rpy_to_quat_wxyz(r, pt, a) for r, pt, a in zip(*rng.normal(0, 0.05, (2, n)), rng.uniform(0, 6.3, n))])
    for vmap_frames in (1, n):  # alone, then side by side (both levels looked up)
        a = render(CFGS["bilinear"], scene, cam, p, q, vmap_frames=vmap_frames)
        b = render(CFGS["trilinear"], scene, cam, p, q, vmap_frames=vmap_frames)
        assert a.std() > 10  # real orthophoto frames, not sky
        assert np.array_equal(a, b), vmap_frames


def test_a_frame_alone_is_the_frame_rendered_beside_others_magnified_or_not(cam):
    """A frame rendered alone looks its pixels up in one mip level where none of its footprints
    exceeds a texel (render_frame's branch), in two otherwise; side by side, every pixel takes two.
    Over a random texture, nadir frames from 75 m (every pixel magnified), 45° oblique from 400 m
    (magnified at the bottom, minified at the top) and nadir from 1,500 m (all minified) are the
    same alone as side by side, bit for bit, and only the first is the bilinear frame."""
    rng = np.random.default_rng(3)
    scene = flat_scene(rng.integers(0, 256, (TEX_H, TEX_W)).astype(float))
    p = np.array([[0.0, 0.0, GROUND_M + 75.0], [-700.0, 30.0, GROUND_M + 400.0], [0.0, 0.0, GROUND_M + 1500.05]])
    q = np.stack([[1.0, 0.0, 0.0, 0.0]] + [rpy_to_quat_wxyz(0.0, s * np.pi / 4, 0.0) for s in (-1, 1)])
    looks_x = [pose_w(cam, p[1], q[i])[1][0, 2] for i in (1, 2)]  # the oblique pose that looks toward +x
    q = q[[0, 1 if looks_x[0] > 0 else 2, 0]]
    alone = render(CFGS["trilinear"], scene, cam, p, q)
    beside = render(CFGS["trilinear"], scene, cam, p, q, vmap_frames=3)
    point = render(CFGS["bilinear"], scene, cam, p, q)
    assert alone.std() > 10
    assert np.array_equal(alone, beside)
    assert np.array_equal(alone[0], point[0])
    for f in (1, 2):
        assert (alone[f] != point[f]).mean() > 0.1, f
