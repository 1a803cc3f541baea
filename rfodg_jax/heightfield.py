"""Terrain height queries in JAX: the bilinear surface through the world-frame DEM grid.

The grid is stored south-up (row 0 = southernmost row, as MuJoCo's hfield wants it): node (j, i)
lies at world x = x0_m + i·dx_m, y = y0_m + j·dy_m and has height z_m[j, i] (metres AMSL).
Grid nodes are the DEM's pixel centres. Everything here is a pure function of arrays, usable
inside jit and vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.pytree import pytree_dataclass


@pytree_dataclass
class Heightfield:
    """World-frame terrain grid. z_m: (ny, nx) float32 metres AMSL, south-up."""

    z_m: jnp.ndarray
    x0_m: jnp.ndarray  # world x of column 0 (west-most pixel centre)
    y0_m: jnp.ndarray  # world y of row 0 (south-most pixel centre)
    dx_m: jnp.ndarray
    dy_m: jnp.ndarray

    @property
    def shape(self):
        return self.z_m.shape

    def bounds_m(self):
        """(xmin, ymin, xmax, ymax) of the grid nodes, host floats."""
        ny, nx = self.z_m.shape
        x0, y0 = float(self.x0_m), float(self.y0_m)
        return (x0, y0, x0 + (nx - 1) * float(self.dx_m), y0 + (ny - 1) * float(self.dy_m))


def make_heightfield(z_south_up_m, x0_m, y0_m, dx_m, dy_m) -> Heightfield:
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return Heightfield(f32(np.asarray(z_south_up_m, np.float32)), f32(x0_m), f32(y0_m), f32(dx_m), f32(dy_m))


def height_at(hf: Heightfield, x_m, y_m):
    """Bilinear terrain height (m AMSL) at world (x_m, y_m); any broadcastable shapes.

    Points outside the grid take the height of the nearest edge (the terrain is extended flat);
    use :func:`inside` to tell them apart.
    """
    ny, nx = hf.z_m.shape
    u = jnp.clip((x_m - hf.x0_m) / hf.dx_m, 0.0, nx - 1.0)
    v = jnp.clip((y_m - hf.y0_m) / hf.dy_m, 0.0, ny - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, nx - 2)
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, ny - 2)
    fu = u - i0
    fv = v - j0
    z = hf.z_m
    z00 = z[j0, i0]
    z01 = z[j0, i0 + 1]
    z10 = z[j0 + 1, i0]
    z11 = z[j0 + 1, i0 + 1]
    return (z00 * (1 - fu) + z01 * fu) * (1 - fv) + (z10 * (1 - fu) + z11 * fu) * fv


def inside(hf: Heightfield, x_m, y_m, margin_m=0.0):
    """True where (x_m, y_m) lies inside the grid by at least ``margin_m``."""
    ny, nx = hf.z_m.shape
    x1 = hf.x0_m + (nx - 1) * hf.dx_m
    y1 = hf.y0_m + (ny - 1) * hf.dy_m
    return (
        (x_m >= hf.x0_m + margin_m) & (x_m <= x1 - margin_m) & (y_m >= hf.y0_m + margin_m) & (y_m <= y1 - margin_m)
    )


def ray_cast(hf: Heightfield, origin_m, direction, t_min_m, t_max_m, n_steps: int = 128, n_refine: int = 24):
    """Distance along a ray to its first intersection with the bilinear terrain surface.

    The ray is marched at ``n_steps`` even samples over [t_min_m, t_max_m] to find the first
    sample below the surface, then the crossing is refined by bisection (``n_refine`` halvings:
    float32-exact for any range this is used for). MJX's own ray has no heightfield case, hence
    this. Returns (t_m, hit): t_m is NaN where the ray finds no terrain inside the grid within
    the limits (open sky, or leaving the mapped region). For one ray; vmap for many.
    """
    origin_m = jnp.asarray(origin_m, jnp.float32)
    direction = jnp.asarray(direction, jnp.float32)

    def below(t):
        p = origin_m + t * direction
        return p[2] - height_at(hf, p[0], p[1])

    ts = jnp.linspace(t_min_m, t_max_m, n_steps)
    gaps = jax.vmap(below)(ts)
    under = gaps <= 0.0
    k = jnp.argmax(under)  # first sample at or below the surface
    any_hit = jnp.any(under)
    lo = jnp.where(k > 0, ts[jnp.maximum(k - 1, 0)], t_min_m)
    hi = ts[k]
    starts_below = under[0]

    def bisect(_, lh):
        lo, hi = lh
        mid = 0.5 * (lo + hi)
        b = below(mid) <= 0.0
        return jnp.where(b, lo, mid), jnp.where(b, mid, hi)

    lo, hi = jax.lax.fori_loop(0, n_refine, bisect, (lo, hi))
    # Linear interpolation of the gap between the bracketing points for the last fraction.
    glo, ghi = below(lo), below(hi)
    t = jnp.where(ghi != glo, lo + (hi - lo) * glo / (glo - ghi), hi)
    p = origin_m + t * direction
    ok = any_hit & ~starts_below & inside(hf, p[0], p[1])
    return jnp.where(ok, t, jnp.nan), ok
