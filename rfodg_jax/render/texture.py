"""The orthophoto as a JAX texture: bilinear colour lookups at world (x, y).

The texture is stored north-up as the GeoTIFF is: pixel (row, col) has its centre at
x = x_left_m + (col + ½)·res_m, y = y_top_m − (row + ½)·res_m. Lookups outside take the nearest
edge pixel (the orthophoto grid nests inside the DEM grid, so only the outer half-pixel rim does).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rfodg_jax.core.pytree import pytree_dataclass


@pytree_dataclass
class Texture:
    rgb: jnp.ndarray  # (H, W, 3) uint8, north-up
    x_left_m: jnp.ndarray
    y_top_m: jnp.ndarray
    res_m: jnp.ndarray


def make_texture(rgb_u8, x_left_m, y_top_m, res_m) -> Texture:
    rgb = np.asarray(rgb_u8)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"texture must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return Texture(jnp.asarray(rgb), f32(x_left_m), f32(y_top_m), f32(res_m))


def texture_of(region) -> Texture:
    """The texture of a :class:`rfodg_jax.terrain.region.Region` (its orthophoto or shaded relief)."""
    g = region.ortho_grid
    return make_texture(region.ortho_rgb, g.x_left_m, g.y_top_m, g.res_m)


def sample_rgb(tex: Texture, x_m, y_m):
    """Bilinear colour at world (x_m, y_m) (scalars), linear in the stored 8-bit values: (3,) in [0, 1]."""
    h, w = tex.rgb.shape[:2]
    u = jnp.clip((x_m - tex.x_left_m) / tex.res_m - 0.5, 0.0, w - 1.0)
    v = jnp.clip((tex.y_top_m - y_m) / tex.res_m - 0.5, 0.0, h - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, w - 2)
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, h - 2)
    fu, fv = u - i0, v - j0
    c = lambda j, i: tex.rgb[j, i].astype(jnp.float32)
    top = c(j0, i0) * (1 - fu) + c(j0, i0 + 1) * fu
    bottom = c(j0 + 1, i0) * (1 - fu) + c(j0 + 1, i0 + 1) * fu
    return (top * (1 - fv) + bottom * fv) / 255.0
