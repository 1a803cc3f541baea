"""The orthophoto as a JAX texture: bilinear and mip-mapped (trilinear) colour lookups at world (x, y).

The texture is stored north-up as the GeoTIFF is: pixel (row, col) has its centre at
x = x_left_m + (col + ½)·res_m, y = y_top_m − (row + ½)·res_m. Lookups outside take the nearest
edge pixel (the orthophoto grid nests inside the DEM grid, so only the outer half-pixel rim does).

**Pyramid (mip-map).** :func:`make_texture` builds it once on the host. Level 0 is the image itself;
level k+1 is the 2×2 box average of level k, of shape (⌈h_k/2⌉, ⌈w_k/2⌉); a level of odd size is
padded by repeating its last row / column first (for a 2×2 window that is the same as averaging
the pixels there are). Level k's pixel (row, col) has its centre at x = x_left_m + (col + ½)·res_m·2^k,
y = y_top_m − (row + ½)·res_m·2^k (the 2×2 parents' centres average to it). Levels go on to 1×1.
Every level is uint8: each is rounded once from the *exact* box mean (integer sums of the base
image), so a coarse texel is within 0.5 DN of the mean of the 4^k base pixels under it and rounding
errors do not pile up from level to level. That is the 8-bit frame's own quantisation, and it keeps
the pyramid at 4/3 of the image's bytes (float16 levels would make it 5/3).

**Layout.** All levels live in one uint8 array ``texels`` (H + R, W, 3) of the base width W: rows
[0, H) are level 0 exactly as the image (so the bilinear lookup is the pre-pyramid code), and each
coarser level k ≥ 1 is written row-major as one run of h_k·w_k texels starting at the first column
of row ``row_k``, wrapping at W (R ≈ H/3 rows): its texel (j, i) is element row_k·W + j·w_k + i of
the flat (rows·W, 3) view, so one jitted gather reaches the level chosen per pixel at run time
(beyond 2^31 texels, past int32, ``texels[row_k + e // W, e % W]`` with e = j·w_k + i). The level
table ((row_k, h_k, w_k) per level) is static pytree metadata: one compiled renderer per texture
shape, as before.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core import transfer
from rfodg_jax.core.pytree import pytree_dataclass

# Texel arrays smaller than this are gathered by one int32 flat index, larger ones by (row, column).
FLAT_INDEX_LIMIT = 2**31


@pytree_dataclass
class Texture:
    # (H + R, W, 3) uint8: rows [0, H) the image (level 0, north-up), then the coarser levels packed
    texels: jnp.ndarray
    x_left_m: jnp.ndarray
    y_top_m: jnp.ndarray
    res_m: jnp.ndarray
    # ((row_k, h_k, w_k), ...) per level, level 0 first: (0, H, W)
    levels: tuple = dataclasses.field(metadata={"static": True})

    @property
    def rgb(self):
        """Level 0, the image: (H, W, 3) uint8."""
        return self.texels[: self.levels[0][1]]

    @property
    def n_levels(self) -> int:
        return len(self.levels)


def _half_sums(s: np.ndarray, dtype) -> np.ndarray:
    """2×2 block sums of ``s`` (h, w, 3), the last row / column repeated where h / w is odd:
    (⌈h/2⌉, ⌈w/2⌉, 3) of ``dtype``."""
    h, w = s.shape[:2]
    rows = s[0::2].astype(dtype)
    rows[: h // 2] += s[1::2]
    if h % 2:
        rows[-1] *= 2
    out = rows[:, 0::2].copy()
    out[:, : w // 2] += rows[:, 1::2]
    if w % 2:
        out[:, -1] *= 2
    return out


def mip_levels(rgb_u8: np.ndarray) -> list[np.ndarray]:
    """The pyramid of an (H, W, 3) uint8 image: [level 0 (the image itself), level 1, …, 1×1], each
    uint8, level k the round-half-up of the exact mean of its 2^k × 2^k block of the (edge-padded)
    image."""
    levels = [rgb_u8]
    sums, k = rgb_u8, 0
    while max(sums.shape[:2]) > 1:
        k += 1
        n = 4**k  # base pixels summed into one texel of level k
        sums = _half_sums(sums, np.uint16 if 256 * n <= 2**16 else np.uint32 if 256 * n <= 2**32 else np.uint64)
        levels.append(((sums + n // 2) // n).astype(np.uint8))
    return levels


def level_table(H: int, W: int) -> tuple[list, int]:
    """The texel array's layout for an (H, W) image: ([(first row, height, width)] of every mip
    level, each level halving and rounding up down to 1 × 1 as :func:`mip_levels` makes them, level 0
    at row 0 and each coarser one packed row-major after it), and the array's row count. Known from
    the shape alone, so a renderer can be compiled before the image exists."""
    table, row, h, w = [(0, H, W)], H, H, W
    while max(h, w) > 1:
        h, w = -(-h // 2), -(-w // 2)
        table.append((row, h, w))
        row += -(-h * w // W)
    return table, row


def make_texture(rgb_u8, x_left_m, y_top_m, res_m) -> Texture:
    rgb = np.asarray(rgb_u8)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"texture must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    H, W = rgb.shape[:2]
    pyr = mip_levels(rgb)
    table, row = level_table(H, W)
    assert [(h, w) for _, h, w in table] == [lv.shape[:2] for lv in pyr]
    texels = transfer.aligned_empty((row, W, 3), np.uint8)  # on the CPU the texture's buffer as it is
    texels[:H] = rgb
    flat = texels[H:].reshape(-1, 3)
    flat[:] = 0
    for (r, h, w), lv in zip(table[1:], pyr[1:]):
        e0 = (r - H) * W
        flat[e0 : e0 + h * w] = lv.reshape(-1, 3)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return Texture(jnp.asarray(texels), f32(x_left_m), f32(y_top_m), f32(res_m), tuple(table))


def abstract_texture(grid) -> Texture:
    """The texture of an orthophoto on ``grid`` (a :class:`rfodg_jax.terrain.region.WorldGrid`) without its
    pixels: the texel array as a ``jax.ShapeDtypeStruct`` (its shape and the level table follow from
    the grid's; :func:`level_table`), the placement as the values :func:`texture_of` gives. What a
    renderer is compiled for, or a scene described by, before the orthophoto exists."""
    table, rows = level_table(grid.ny, grid.nx)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return Texture(
        jax.ShapeDtypeStruct((rows, grid.nx, 3), jnp.uint8),
        f32(grid.x_left_m),
        f32(grid.y_top_m),
        f32(grid.res_m),
        tuple(table),
    )


def texture_of(region) -> Texture:
    """The texture of a :class:`rfodg_jax.terrain.region.Region` (its orthophoto or shaded relief)."""
    g = region.ortho_grid
    return make_texture(region.ortho_rgb, g.x_left_m, g.y_top_m, g.res_m)


def sample_rgb(tex: Texture, x_m, y_m):
    """Bilinear colour at world (x_m, y_m) (scalars), linear in the stored 8-bit values: (3,) in [0, 1].
    Level 0 only (``render.texture_filter=bilinear``): one point sample of the full-resolution image."""
    _, h, w = tex.levels[0]
    u = jnp.clip((x_m - tex.x_left_m) / tex.res_m - 0.5, 0.0, w - 1.0)
    v = jnp.clip((tex.y_top_m - y_m) / tex.res_m - 0.5, 0.0, h - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, w - 2)
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, h - 2)
    fu, fv = u - i0, v - j0
    c = lambda j, i: tex.texels[j, i].astype(jnp.float32)
    top = c(j0, i0) * (1 - fu) + c(j0, i0 + 1) * fu
    bottom = c(j0 + 1, i0) * (1 - fu) + c(j0 + 1, i0 + 1) * fu
    return (top * (1 - fv) + bottom * fv) / 255.0


def _sample_level(tex: Texture, k, a_u, a_v):
    """Bilinear value (3,) in DN (unscaled) of level k (traced int32) at level-0 texel coordinates
    (a_u, a_v) = ((x − x_left)/res, (y_top − y)/res). For k = 0 the arithmetic is :func:`sample_rgb`'s."""
    tab = np.asarray(tex.levels, np.int64)
    row_k, h_i, w_i = (jnp.asarray(tab[:, c].astype(np.int32))[k] for c in range(3))
    scale = jnp.asarray(np.ldexp(1.0, -np.arange(len(tab))), jnp.float32)[k]  # 2^-k, exact
    h, w = h_i.astype(jnp.float32), w_i.astype(jnp.float32)
    u = jnp.clip(a_u * scale - 0.5, 0.0, w - 1.0)
    v = jnp.clip(a_v * scale - 0.5, 0.0, h - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, jnp.maximum(w_i - 2, 0))
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, jnp.maximum(h_i - 2, 0))
    i1, j1 = jnp.minimum(i0 + 1, w_i - 1), jnp.minimum(j0 + 1, h_i - 1)
    fu, fv = u - i0, v - j0
    rows, W = tex.texels.shape[:2]
    if rows * W < FLAT_INDEX_LIMIT:  # one flat index into the texels (a free reshape): 1.6× faster
        flat = tex.texels.reshape(-1, 3)
        base = jnp.asarray((tab[:, 0] * W).astype(np.int32))[k]  # level k starts at column 0 of row_k
        c = lambda j, i: flat[base + j * w_i + i].astype(jnp.float32)
    else:  # int32 cannot index every texel: (row, column) from e = j·w_k + i (< 2^31 in levels ≥ 1)

        def c(j, i):
            e = j * w_i + i
            row = jnp.where(k == 0, j, row_k + e // W)
            col = jnp.where(k == 0, i, e % W)
            return tex.texels[row, col].astype(jnp.float32)

    top = c(j0, i0) * (1 - fu) + c(j0, i1) * fu
    bottom = c(j1, i0) * (1 - fu) + c(j1, i1) * fu
    return top * (1 - fv) + bottom * fv


def sample_rgb_trilinear(tex: Texture, x_m, y_m, lod):
    """Mip-mapped colour at world (x_m, y_m) for a footprint of 2^lod level-0 texels (scalars):
    bilinear samples of levels ⌊λ⌋ and ⌊λ⌋ + 1, blended by the fraction of λ = clip(lod, 0, levels − 1);
    (3,) in [0, 1]. Where lod ≤ 0 (magnification) the result is :func:`sample_rgb`'s, bit for bit."""
    lam = jnp.clip(lod, 0.0, tex.n_levels - 1.0)
    k0 = jnp.floor(lam).astype(jnp.int32)
    k1 = jnp.minimum(k0 + 1, tex.n_levels - 1)
    f = lam - k0
    a_u = (x_m - tex.x_left_m) / tex.res_m
    a_v = (tex.y_top_m - y_m) / tex.res_m
    s0 = _sample_level(tex, k0, a_u, a_v)
    s1 = _sample_level(tex, k1, a_u, a_v)
    return jnp.where(lod > 0, s0 * (1 - f) + s1 * f, s0) / 255.0


# ------------------------------------------------------------------------------------------------
# Structure-of-arrays lookups (the ``soa`` renderer, rfodg_jax/render/soa.py): the same values as
# sample_rgb / sample_rgb_trilinear, on arrays of any shape, each channel its own array, so that no
# (N, 3) intermediate is laid out.


def _take(table, index):
    """``table[index]`` (first axis) for an in-bounds int32 ``index``: one plain gather, without jnp
    indexing's wrapping of negative indices."""
    return table.at[index].get(mode="promise_in_bounds", wrap_negative_indices=False)


def _channels(tex: Texture, base, w_i, j, i):
    """The three channels (float32 arrays, DN) of the texels (j, i) of the level starting at flat
    element ``base`` of row width ``w_i``. Each channel is its own gather of one byte of the flat
    (rows·W·3,) view (below 2^31 bytes), so a gather yields one array per channel, never an (N, 3)
    record."""
    flat = tex.texels.reshape(-1)
    e = 3 * (base + j * w_i + i)
    return tuple(_take(flat, e + ch).astype(jnp.float32) for ch in range(3))


def _channels_rc(tex: Texture, k, row_k, w_i, j, i):
    """As :func:`_channels` for textures of ≥ 2^31 bytes: (row, column) from e = j·w_k + i."""
    W = tex.texels.shape[1]
    e = j * w_i + i
    row = jnp.where(k == 0, j, row_k + e // W)
    col = jnp.where(k == 0, i, e % W)
    return tuple(tex.texels[row, col, ch].astype(jnp.float32) for ch in range(3))


def _bilinear(c00, c01, c10, c11, fu, fv):
    return tuple(
        (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv for a, b, c, d in zip(c00, c01, c10, c11)
    )


def sample_rgb_soa(tex: Texture, x_m, y_m):
    """:func:`sample_rgb` on arrays: the bilinear colour of level 0 at world (x_m, y_m) as three
    arrays (r, g, b) in [0, 1] of their shape."""
    _, h, w = tex.levels[0]
    u = jnp.clip((x_m - tex.x_left_m) / tex.res_m - 0.5, 0.0, w - 1.0)
    v = jnp.clip((tex.y_top_m - y_m) / tex.res_m - 0.5, 0.0, h - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, w - 2)
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, h - 2)
    fu, fv = u - i0, v - j0
    rows, W = tex.texels.shape[:2]
    if rows * W * 3 < FLAT_INDEX_LIMIT:
        c = lambda j, i: _channels(tex, 0, W, j, i)
    else:
        c = lambda j, i: _channels_rc(tex, 0, 0, W, j, i)
    out = _bilinear(c(j0, i0), c(j0, i0 + 1), c(j0 + 1, i0), c(j0 + 1, i0 + 1), fu, fv)
    return tuple(ch / 255.0 for ch in out)


def _sample_level_soa(tex: Texture, k, a_u, a_v):
    """:func:`_sample_level` on arrays: the bilinear value of level k (int32 array) at level-0 texel
    coordinates (a_u, a_v), three arrays in DN."""
    tab = np.asarray(tex.levels, np.int64)
    row_k, h_i, w_i = (_take(jnp.asarray(tab[:, c].astype(np.int32)), k) for c in range(3))
    scale = _take(jnp.asarray(np.ldexp(1.0, -np.arange(len(tab))), jnp.float32), k)  # 2^-k, exact
    h, w = h_i.astype(jnp.float32), w_i.astype(jnp.float32)
    u = jnp.clip(a_u * scale - 0.5, 0.0, w - 1.0)
    v = jnp.clip(a_v * scale - 0.5, 0.0, h - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, jnp.maximum(w_i - 2, 0))
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, jnp.maximum(h_i - 2, 0))
    i1, j1 = jnp.minimum(i0 + 1, w_i - 1), jnp.minimum(j0 + 1, h_i - 1)
    fu, fv = u - i0, v - j0
    rows, W = tex.texels.shape[:2]
    if rows * W * 3 < FLAT_INDEX_LIMIT:
        base = _take(jnp.asarray((tab[:, 0] * W).astype(np.int32)), k)
        c = lambda j, i: _channels(tex, base, w_i, j, i)
    else:
        c = lambda j, i: _channels_rc(tex, k, row_k, w_i, j, i)
    return _bilinear(c(j0, i0), c(j0, i1), c(j1, i0), c(j1, i1), fu, fv)


def sample_rgb_trilinear_soa(tex: Texture, x_m, y_m, lod):
    """:func:`sample_rgb_trilinear` on arrays: three arrays (r, g, b) in [0, 1]. Where lod ≤ 0 the
    second level's lookup reads the first level's texels again (cache hits; the blend ignores it),
    so magnified pixels — every pixel at the default heights — gather from one level only."""
    lam = jnp.clip(lod, 0.0, tex.n_levels - 1.0)
    k0 = jnp.floor(lam).astype(jnp.int32)
    k1 = jnp.where(lod > 0, jnp.minimum(k0 + 1, tex.n_levels - 1), k0)
    f = lam - k0
    a_u = (x_m - tex.x_left_m) / tex.res_m
    a_v = (tex.y_top_m - y_m) / tex.res_m
    s0 = _sample_level_soa(tex, k0, a_u, a_v)
    s1 = _sample_level_soa(tex, k1, a_u, a_v)
    return tuple(jnp.where(lod > 0, a * (1 - f) + b * f, a) / 255.0 for a, b in zip(s0, s1))
