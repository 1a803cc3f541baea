"""Terrain height queries in JAX: the bilinear surface through the world-frame DEM grid.

The grid is stored south-up (row 0 = southernmost row, as MuJoCo's hfield wants it): node (j, i)
lies at world x = x0_m + i·dx_m, y = y0_m + j·dy_m and has height z_m[j, i] (metres AMSL).
Grid nodes are the DEM's pixel centres. Everything here is a pure function of arrays, usable
inside jit and vmap.
"""

from __future__ import annotations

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
