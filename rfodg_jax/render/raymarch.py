"""The camera renderer: one ray per pixel through the heightfield, coloured from the orthophoto.

For one frame (vmap for many): each pixel's ray leaves the optical centre along its direction in
the optical frame (x right, y down, z forward; the pixel's undistorted normalised coordinates with
z = 1, so the ray parameter *is* the z-depth), is cut to the stretch that can meet terrain (between
the DEM's lowest and highest points and inside the grid), marched and refined by
:func:`rfodg_jax.core.heightfield.ray_cast`, and takes the orthophoto colour at its first hit, so
nearer terrain hides farther terrain. That colour is filtered by the pixel's ground footprint
(``render.texture_filter=trilinear``, the default: a mip-map level from analytic ray differentials,
so frames do not alias where a pixel covers many orthophoto pixels, and are the bilinear colour
where it covers at most one) or one bilinear sample (``bilinear``). Rays that hit nothing (sky, off
the map) get the sky colour and depth 0, the "no measurement" value of ROS 16-bit depth images.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core import prng, transfer
from rfodg_jax.core.config import boolean, choice, finite_float, finite_vector, integer
from rfodg_jax.core.heightfield import Heightfield, height_at, ray_cast, slab_limits
from rfodg_jax.core.math3d import quat_from_rotvec, quat_mul, quat_to_rot
from rfodg_jax.core.pytree import pytree_dataclass
from rfodg_jax.render import appearance as app
from rfodg_jax.render import soa
from rfodg_jax.render.texture import Texture, sample_rgb, sample_rgb_trilinear

MARCH_MODES = ("auto", "early_exit", "unrolled", "soa")
# trilinear: mip-mapped by each pixel's ground footprint; bilinear: one sample of the full-resolution image
TEXTURE_FILTERS = ("trilinear", "bilinear")


def march_form(cfg: RenderConfig) -> str:
    """The renderer's form for ``render.march``: ``early_exit`` / ``unrolled``, the loop forms of
    :func:`rfodg_jax.core.heightfield.ray_cast` over vmapped 3-vector rays, or ``soa``, the
    structure-of-arrays renderer (:mod:`rfodg_jax.render.soa`: component arrays, staged
    straight-line refinement, no loop). auto: ``early_exit`` on a CPU (a frame's rays stop marching
    once all have hit), ``unrolled`` on a GPU (one fused pass per ray; a loop keeps every ray's
    state in device memory between turns). docs/rendering.md has them measured."""
    if cfg.march == "auto":
        return "early_exit" if jax.default_backend() == "cpu" else "unrolled"
    return cfg.march


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static renderer settings (each value compiles its own renderer)."""

    enabled: bool = True
    depth: bool = False
    depth_scale_m: float = 0.001  # metres per count of the 16-bit depth PNG (0.001: millimetres)
    march_steps: int = 48  # samples over the stretch of a ray that can meet terrain
    refine_steps: int = 12  # bisections of the step that crosses the surface
    march: str = "auto"  # MARCH_MODES: "early_exit", "unrolled" (the same image) or "soa"; auto: by backend
    max_depth_m: float = 5000.0  # rays longer than this (z-depth) see sky
    sky_rgb: tuple = (0.80, 0.86, 0.93)
    batch_frames: int = 0  # frames per device call (bounds device memory); 0: 64 on CPU, 1024 on GPU (at 320×240)
    png_workers: int = 0  # PNG encoders; 0: one per CPU core
    png_compression: int = 1  # cv2.IMWRITE_PNG_COMPRESSION 0–9 (lossless at every level)
    texture_filter: str = "trilinear"  # TEXTURE_FILTERS; bilinear where a pixel covers ≤ 1 texel either way
    appearance: app.AppearanceConfig = app.AppearanceConfig()

    @classmethod
    def from_cfg(cls, c) -> RenderConfig:
        if c is None:
            return cls(enabled=False)

        def num(name, lo, hi, kind=float):
            v = c.get(name, getattr(cls, name))
            return (integer if kind is int else finite_float)(v, f"render.{name}", lo, hi)

        march = choice(c.get("march", "auto"), "render.march", MARCH_MODES)
        texture_filter = choice(c.get("texture_filter", cls.texture_filter), "render.texture_filter", TEXTURE_FILTERS)
        sky = finite_vector(c.get("sky_rgb", cls.sky_rgb), "render.sky_rgb", 3, 0.0, 1.0, what="r g b")
        return cls(
            enabled=boolean(c.get("enabled", True), "render.enabled"),
            depth=boolean(c.get("depth", False), "render.depth"),
            depth_scale_m=num("depth_scale_m", 1e-6, 10.0),
            march_steps=num("march_steps", 8, 100000, int),
            refine_steps=num("refine_steps", 0, 64, int),
            march=march,
            max_depth_m=num("max_depth_m", 1.0, 1e7),
            sky_rgb=sky,
            batch_frames=num("batch_frames", 0, 1 << 20, int) if c.get("batch_frames") is not None else 0,
            png_workers=num("png_workers", 0, 1024, int),
            png_compression=num("png_compression", 0, 9, int),
            texture_filter=texture_filter,
            appearance=app.AppearanceConfig.from_cfg(c.get("appearance")),
        )

    @property
    def depth_limit_m(self) -> float:
        """Largest depth a 16-bit PNG holds at this scale."""
        return 65535 * self.depth_scale_m

    def manifest(self) -> dict:
        return {
            "enabled": self.enabled,
            "renderer": "JAX ray-march of the heightfield (surface: see terrain_surface), "
            + (
                "trilinear mip-mapped orthophoto colour (level: log2 of the ground footprint in orthophoto pixels)"
                if self.texture_filter == "trilinear"
                else "bilinear orthophoto colour"
            ),
            "texture_filter": self.texture_filter,
            "march_steps": self.march_steps,
            "refine_steps": self.refine_steps,
            "march": self.march,
            "max_depth_m": self.max_depth_m,
            "sky_rgb": list(self.sky_rgb),
            "rgb": "8-bit sRGB PNG, 3 channels",
            "depth": (
                {
                    "enabled": True,
                    "encoding": "16-bit single-channel PNG (16UC1)",
                    "quantity": "z-depth in the optical frame",
                    "scale_m": self.depth_scale_m,
                    "unit": "mm" if self.depth_scale_m == 0.001 else f"{self.depth_scale_m} m",
                    "invalid": 0,
                    "invalid_means": f"no terrain within max_depth_m, or deeper than {self.depth_limit_m:.3f} m",
                }
                if self.depth
                else {"enabled": False}
            ),
            "appearance": self.appearance.manifest(),
        }


@pytree_dataclass
class Camera:
    """A camera for the renderer: per-pixel ray directions and the mount, as arrays."""

    rays_opt: jnp.ndarray  # (H, W, 3) float32: undistorted normalised (x, y, 1) per pixel, optical frame
    R_base_opt: jnp.ndarray  # (3, 3) optical frame axes in base_link
    t_base_opt_m: jnp.ndarray  # (3,) optical centre in base_link, m


def pixel_rays(width: int, height: int, K, D) -> np.ndarray:
    """(H, W, 3) float64 ray directions (x, y, 1) in the optical frame for pixel centres at integer
    (u, v), as OpenCV and ROS CameraInfo place them; plumb_bob distortion removed with OpenCV."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], -1)[:, None, :]
    K = np.asarray(K, np.float64).reshape(3, 3)
    D = np.asarray(D, np.float64)
    if np.any(D != 0):
        import cv2  # only for a distorted lens: the renderer itself needs no OpenCV (GPU hosts without it)

        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPoints(pts, K, D, criteria=crit)[:, 0, :]
    else:
        xy = np.stack([(pts[:, 0, 0] - K[0, 2]) / K[0, 0], (pts[:, 0, 1] - K[1, 2]) / K[1, 1]], -1)
    return np.concatenate([xy, np.ones((len(xy), 1))], -1).reshape(height, width, 3)


def camera_for(cam_cfg) -> Camera:
    """From a :class:`rfodg_jax.sensors.camera.CameraConfig`."""
    K = np.array(cam_cfg.camera_info()["K"]).reshape(3, 3)
    T = cam_cfg.T_base_optical()
    return Camera(
        jnp.asarray(pixel_rays(cam_cfg.width, cam_cfg.height, K, cam_cfg.distortion), jnp.float32),
        jnp.asarray(T[:3, :3], jnp.float32),
        jnp.asarray(T[:3, 3], jnp.float32),
    )


@pytree_dataclass
class Scene:
    hf: Heightfield
    tex: Texture
    z_lo_pyr: jnp.ndarray  # (levels, ny, nx): lowest / highest node within 2^k cells (Chebyshev) of a node,
    z_hi_pyr: jnp.ndarray  # south-up like hf.z_m; the last level holds the whole grid's range
    bounds_m: jnp.ndarray  # (xmin, ymin, xmax, ymax) of the grid nodes


def _dilate(z: np.ndarray, r: int, op) -> np.ndarray:
    """op (np.minimum / np.maximum) over the (2r+1)² window around each node, edges clamped."""
    out = z
    for axis in (0, 1):
        n = out.shape[axis]
        pad = np.pad(out, [(r, r) if a == axis else (0, 0) for a in (0, 1)], mode="edge")
        acc = out.copy()
        for sh in range(0, 2 * r + 1, max(1, r)):  # r is a power of two: three shifts cover the window
            op(acc, pad[sh : sh + n] if axis == 0 else pad[:, sh : sh + n], out=acc)  # a view, no gather
        out = acc
    return out


def make_scene(hf: Heightfield, tex: Texture) -> Scene:
    z = np.asarray(hf.z_m, np.float32)
    lo, hi = [_dilate(z, 1, np.minimum)], [_dilate(z, 1, np.maximum)]
    r = 1
    while r < max(z.shape):  # level k has window radius 2^k: level k-1 dilated by its own radius
        lo.append(_dilate(lo[-1], r, np.minimum))
        hi.append(_dilate(hi[-1], r, np.maximum))
        r *= 2
    lo.append(np.full_like(z, z.min()))
    hi.append(np.full_like(z, z.max()))

    def stacked(levels, slack):  # in an aligned array, which the CPU backend takes without a copy
        out = transfer.aligned_empty((len(levels), *z.shape), np.float32)
        for k, level in enumerate(levels):
            np.add(level, np.float32(slack), out=out[k])
        return jnp.asarray(out)

    # A hair of slack so a ray grazing a highest node still starts above the surface.
    return Scene(hf, tex, stacked(lo, -0.01), stacked(hi, 0.01), jnp.asarray(hf.bounds_m(), jnp.float32))


def local_limits(cfg: RenderConfig, scene: Scene, o, d):
    """[t_lo, t_hi] of a ray: the stretch that can meet terrain, using the terrain's height range
    within the ray's horizontal reach of the point under the camera (a min/max pyramid), so the
    march samples a few metres of height instead of the whole region's relief."""
    hf = scene.hf
    n_lvl = scene.z_lo_pyr.shape[0]
    ny, nx = hf.z_m.shape
    i = jnp.clip(jnp.round((o[0] - hf.x0_m) / hf.dx_m).astype(jnp.int32), 0, nx - 1)
    j = jnp.clip(jnp.round((o[1] - hf.y0_m) / hf.dy_m).astype(jnp.int32), 0, ny - 1)
    z_lo, z_hi = scene.z_lo_pyr[-1, 0, 0], scene.z_hi_pyr[-1, 0, 0]
    h_speed = jnp.linalg.norm(d[:2])
    for _ in range(2):  # the reach from the current lowest bound; a tighter bound shortens it
        t_bottom = jnp.where(d[2] < 0, (o[2] - z_lo) / jnp.maximum(-d[2], 1e-12), jnp.inf)
        reach_cells = jnp.minimum(t_bottom, cfg.max_depth_m) * h_speed / jnp.minimum(hf.dx_m, hf.dy_m) + 1.5
        k = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(reach_cells, 1.0))).astype(jnp.int32), 0, n_lvl - 1)
        z_lo = jnp.maximum(z_lo, scene.z_lo_pyr[k, j, i])
        z_hi = jnp.minimum(z_hi, scene.z_hi_pyr[k, j, i])
    return slab_limits(z_lo, z_hi, scene.bounds_m, o, d, jnp.float32(cfg.max_depth_m))


def terrain_normal_w(hf: Heightfield, x_m, y_m):
    """Unit surface normal (world) from central differences over one grid cell."""
    ex, ey = hf.dx_m, hf.dy_m
    gx = (height_at(hf, x_m + ex, y_m) - height_at(hf, x_m - ex, y_m)) / (2 * ex)
    gy = (height_at(hf, x_m, y_m + ey) - height_at(hf, x_m, y_m - ey)) / (2 * ey)
    n = jnp.stack([-gx, -gy, jnp.ones_like(gx)], -1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def pixel_steps_opt(rays_opt):
    """(du, dv) (H·W, 2): the change of each pixel's ray direction (optical x, y; z stays 1) for a
    one-pixel step right / down: central differences of the rays (one-sided at the image edges), so
    lens distortion is in them."""
    H, W, _ = rays_opt.shape
    xy = rays_opt[..., :2]
    du = jnp.gradient(xy, axis=1) if W > 1 else jnp.zeros_like(xy)
    dv = jnp.gradient(xy, axis=0) if H > 1 else jnp.zeros_like(xy)
    return du.reshape(-1, 2), dv.reshape(-1, 2)


def surface_slope(hf: Heightfield, x_m, y_m):
    """(∂z/∂x, ∂z/∂y) of the surface ``hf.surface`` at world (x_m, y_m): the exact gradient of the
    grid cell's bilinear patch (or triangle) there, from one gather of its corner record."""
    ny, nx = hf.z_m.shape
    u = jnp.clip((x_m - hf.x0_m) / hf.dx_m, 0.0, nx - 1.0)
    v = jnp.clip((y_m - hf.y0_m) / hf.dy_m, 0.0, ny - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, nx - 2)
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, ny - 2)
    fu, fv = u - i0, v - j0
    c = hf.cells_m[j0, i0]
    z00, z01, z10, z11 = c[..., 0], c[..., 1], c[..., 2], c[..., 3]
    if hf.surface == "triangles":
        lower = fu >= fv  # (z00, z01, z11) below the diagonal, (z00, z10, z11) above it
        gx = jnp.where(lower, z01 - z00, z11 - z10)
        gy = jnp.where(lower, z11 - z01, z10 - z00)
    else:
        gx = (z01 - z00) * (1 - fv) + (z11 - z10) * fv
        gy = (z10 - z00) * (1 - fu) + (z11 - z01) * fu
    return gx / hf.dx_m, gy / hf.dy_m


def footprint_lod(d, t, slope, du, dv, R_wo, res_m):
    """log2 of each pixel's ground footprint in texture pixels, from analytic ray differentials.

    For rays d (N, 3) (world, unnormalised, optical z = 1, so t (N,) is z-depth) meeting at
    p = o + t·d a surface of normal n ∝ (−∂z/∂x, −∂z/∂y, 1) (``slope``: the two (N,) derivatives), a
    change dd of the ray direction moves the hit point by dp = t·(dd − d·(n·dd)/(n·d)). The steps dd
    of one pixel right / down are R_wo·(du, 0) and R_wo·(dv, 0) (du, dv: (N, 2), :func:`pixel_steps_opt`).
    The footprint is max(|dp_u|, |dp_v|) over the horizontal (x, y) parts (the orthophoto is a
    plan-view map), in units of res_m; −inf where t = 0 (no hit). Written component by component:
    (N, 3) products would cost XLA layout transposes worth 10× the arithmetic on a CPU."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    nx, ny = -slope[0], -slope[1]
    nd = nx * dx + ny * dy + dz
    # hits face the ray (n·d < 0); bound grazing ones (and a normal smoothed past the silhouette)
    nd = jnp.minimum(nd, -1e-3 * jnp.sqrt(dx * dx + dy * dy + dz * dz) * jnp.sqrt(nx * nx + ny * ny + 1))
    n_r0 = nx * R_wo[0, 0] + ny * R_wo[1, 0] + R_wo[2, 0]  # n · (optical x axis in the world)
    n_r1 = nx * R_wo[0, 1] + ny * R_wo[1, 1] + R_wo[2, 1]

    def sq(step):
        a, b = step[:, 0], step[:, 1]
        k = (a * n_r0 + b * n_r1) / nd
        px = t * (a * R_wo[0, 0] + b * R_wo[0, 1] - dx * k)
        py = t * (a * R_wo[1, 0] + b * R_wo[1, 1] - dy * k)
        return px * px + py * py

    return 0.5 * jnp.log2(jnp.maximum(sq(du), sq(dv)) / (res_m * res_m))


def camera_pose_w(cam: Camera, p_w_m, q_wxyz):
    """(optical centre in the world, m; R_world_optical) of a vehicle pose (base_link in the world)."""
    R_wb = quat_to_rot(q_wxyz / jnp.linalg.norm(q_wxyz))
    return p_w_m + R_wb @ cam.t_base_opt_m, R_wb @ cam.R_base_opt


@jax.jit
def misaligned_poses(cam: Camera, p_w_m, q_wxyz, rotvec_b):
    """Vehicle poses (F, 3), (F, 4) that put the *nominal* camera where a camera mounted with the
    rotation error Exp(rotvec_b) (F, 3; base_link, :mod:`rfodg_jax.physics.variability`) looks from:
    R_world_optical = R_wb Exp(φ) R_base_opt, optical centre unchanged. Zero rotvecs give the poses back."""

    def one(p, q, phi):
        R_wb = quat_to_rot(q / jnp.linalg.norm(q))
        q2 = quat_mul(q, quat_from_rotvec(phi))
        q2 = q2 / jnp.linalg.norm(q2)
        return p + (R_wb - quat_to_rot(q2)) @ cam.t_base_opt_m, q2

    return jax.vmap(one)(
        jnp.asarray(p_w_m, jnp.float32), jnp.asarray(q_wxyz, jnp.float32), jnp.asarray(rotvec_b, jnp.float32)
    )


def render_frame(
    cfg: RenderConfig, scene: Scene, cam: Camera, p_w_m, q_wxyz, look: app.Appearance, key, alone: bool = False
):
    """One frame from the vehicle pose (base_link position p_w_m, quaternion w x y z body→world).

    ``alone`` (static): the frame is rendered by itself, not vmapped beside others, so a branch on
    the frame's values is taken, not computed both ways (``jax.lax.cond`` under ``vmap`` becomes a
    select of both). The frame is the same either way.
    Returns (rgb (H, W, 3) uint8, depth_m (H, W) float32, NaN where no hit)."""
    o, R_wo = camera_pose_w(cam, jnp.asarray(p_w_m, jnp.float32), jnp.asarray(q_wxyz, jnp.float32))
    if march_form(cfg) == "soa":  # the structure-of-arrays renderer (render/soa.py): the same frame
        return soa.render_frame(cfg, scene, cam, o, R_wo, look, key)
    H, W, _ = cam.rays_opt.shape
    d = cam.rays_opt.reshape(-1, 3) @ R_wo.T

    def one_ray(d):
        t0, t1 = local_limits(cfg, scene, o, d)
        return ray_cast(
            scene.hf, o, d, t0, t1, n_steps=cfg.march_steps, n_refine=cfg.refine_steps, march=march_form(cfg)
        )

    t, ok = jax.vmap(one_ray)(d)
    p = o + jnp.where(ok, t, 0.0)[:, None] * d
    a = cfg.appearance

    def bilinear():
        return jax.vmap(lambda q: sample_rgb(scene.tex, q[0], q[1]))(p)

    if cfg.texture_filter == "trilinear":
        du, dv = pixel_steps_opt(cam.rays_opt)
        slope = surface_slope(scene.hf, p[:, 0], p[:, 1])
        lod = footprint_lod(d, jnp.where(ok, t, 0.0), slope, du, dv, R_wo, scene.tex.res_m)

        def trilinear():
            return jax.vmap(lambda q, lv: sample_rgb_trilinear(scene.tex, q[0], q[1], lv))(p, lod)

        # Where no pixel's footprint exceeds one orthophoto pixel (lod ≤ 0: most frames at the
        # default heights), the trilinear colour is the bilinear one bit for bit: a frame rendered
        # alone then takes one lookup a pixel, not two (a fifth less CPU time on the default job).
        rgb = jax.lax.cond(jnp.any(lod > 0), trilinear, bilinear) if alone else trilinear()
    else:
        rgb = bilinear()
    if a.season:
        rgb = app.season_shift(look, rgb)
    if a.sun:
        rgb = rgb * app.sun_shade(a, look, terrain_normal_w(scene.hf, p[:, 0], p[:, 1]))[:, None]
    if a.haze:
        rgb = app.haze(a, look, rgb, jnp.where(ok, t, 0.0) * jnp.linalg.norm(d, axis=-1))
    rgb = jnp.where(ok[:, None], rgb, jnp.asarray(cfg.sky_rgb, jnp.float32))
    if a.exposure:
        rgb = app.expose(look, rgb)
    if a.noise:
        rgb = app.sensor_noise(look, rgb, key)
    rgb_u8 = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8).reshape(H, W, 3)
    return rgb_u8, jnp.where(ok, t, jnp.nan).reshape(H, W)


def depth_counts(cfg: RenderConfig, depth_m):
    """16-bit depth image: round(depth / scale), 0 where there is no hit or it would overflow."""
    c = jnp.round(jnp.nan_to_num(depth_m, nan=0.0) / cfg.depth_scale_m)
    return jnp.where((c >= 1) & (c <= 65535), c, 0).astype(jnp.uint16)


@functools.partial(jax.jit, static_argnames=("cfg", "vmap_frames"))
def render_frames(
    cfg: RenderConfig, scene: Scene, cam: Camera, p_w_m, q_wxyz, looks: app.Appearance, keys, vmap_frames: int = 1
):
    """A batch of frames: p_w_m (F, 3), q_wxyz (F, 4), looks and keys batched over F.

    ``vmap_frames`` frames are rendered side by side at a time (``lax.map`` over groups): a GPU wants
    them all at once, a CPU one at a time, so that a frame's working arrays stay in cache (on a
    2-core CPU one frame at a time is 4× faster than 64 at once).
    Returns {"rgb": (F, H, W, 3) uint8[, "depth": (F, H, W) uint16 counts of depth_scale_m]}."""

    batch = min(vmap_frames, p_w_m.shape[0])

    def one(args):
        rgb, depth = render_frame(cfg, scene, cam, *args, alone=batch == 1)
        out = {"rgb": rgb}
        if cfg.depth:
            out["depth"] = depth_counts(cfg, depth)
        return out

    # One at a time: a plain scan over frames (lax.map's batch_size=1 would vmap each frame over
    # an axis of one, and a branch on its values would then be computed both ways).
    return jax.lax.map(one, (p_w_m, q_wxyz, looks, keys), batch_size=None if batch == 1 else batch)


@functools.partial(jax.jit, static_argnames=("cfg",))
def render_depth_m(cfg: RenderConfig, scene: Scene, cam: Camera, p_w_m, q_wxyz):
    """Metric z-depth (F, H, W) float32 (NaN: no hit) for a batch of poses, without colour."""
    look = app.to_internal({})
    key = jax.random.PRNGKey(0)
    return jax.vmap(lambda p, q: render_frame(cfg, scene, cam, p, q, look, key)[1])(p_w_m, q_wxyz)


def frame_key(flight_key, frame_index):
    """PRNG key of one frame's sensor noise: fold_in(domain_key(flight_key, FRAMES), frame_index)."""
    return jax.random.fold_in(prng.domain_key(flight_key, prng.FRAMES), frame_index)


def appearance_key(flight_key):
    """PRNG key of a flight's appearance draw (range i: fold_in(key, i), render/appearance.py)."""
    return prng.domain_key(flight_key, prng.APPEARANCE)
