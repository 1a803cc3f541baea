"""Products over a static zero/one pattern against the dense product: the same bits, and the
same values as float64 NumPy, with the rows grouped into blocks."""

import jax
import numpy as np
import pytest

from rfodg_jax.core import structured
from rfodg_jax.core.math3d import matmul
from rfodg_jax.core.structured import ANY, ONE, ZERO


def _pattern(rng, n, k, p_zero=0.6, p_one=0.15):
    return rng.choice([ZERO, ONE, ANY], size=(n, k), p=[p_zero, p_one, 1 - p_zero - p_one]).astype(np.int8)


def _matrix(rng, pattern):
    a = rng.normal(size=pattern.shape).astype(np.float32)
    a[pattern == ZERO] = 0.0
    a[pattern == ONE] = 1.0
    return a


def _block_diagonal(n=19):
    """Identity, an offset diagonal, full blocks and an empty row: the shapes the filter's F has."""
    p = structured.identity_but_columns(n, ())
    p[0:3, 3:6] = np.diag([ANY] * 3)
    p[3:6, 6:12] = ANY
    p[6:9, 6:9] = ANY
    p[16:19, 16:19] = np.diag([ANY] * 3)
    p[12] = ZERO
    return p


PATTERNS = {
    "random": lambda rng: _pattern(rng, 11, 13),
    "blocks": lambda rng: _block_diagonal(),
    "identity but columns": lambda rng: structured.identity_but_columns(19, (2, 15)),
    "all zero": lambda rng: np.zeros((4, 5), np.int8),
    "dense": lambda rng: np.full((6, 6), ANY, np.int8),
}


@pytest.mark.parametrize("name", sorted(PATTERNS))
def test_products_have_the_dense_products_bits(name):
    rng = np.random.default_rng(len(name))
    pattern = PATTERNS[name](rng)
    n, k = pattern.shape
    a = _matrix(rng, pattern)
    b = rng.normal(size=(k, 7)).astype(np.float32)
    c = rng.normal(size=(5, n)).astype(np.float32)
    left = np.asarray(jax.jit(lambda a, b: structured.matmul_left(a, pattern, b))(a, b))
    right = np.asarray(jax.jit(lambda c, a: structured.matmul_right(c, a, pattern))(c, a))
    assert np.array_equal(left, np.asarray(jax.jit(matmul)(a, b)))
    assert np.array_equal(right, np.asarray(jax.jit(matmul)(c, a)))
    np.testing.assert_allclose(left, a.astype(np.float64) @ b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(right, c.astype(np.float64) @ a, rtol=1e-5, atol=1e-5)


def test_batched_products_have_the_dense_products_bits():
    """Under vmap, as the filter runs (each flight its own matrices, one pattern)."""
    rng = np.random.default_rng(3)
    pattern = _block_diagonal()
    a = np.stack([_matrix(rng, pattern) for _ in range(6)])
    p = rng.normal(size=(6, 19, 19)).astype(np.float32)
    f = jax.jit(jax.vmap(lambda a, p: structured.matmul_right(structured.matmul_left(a, pattern, p), a.T, pattern.T)))
    dense = jax.jit(jax.vmap(lambda a, p: matmul(matmul(a, p), a.T)))
    assert np.array_equal(np.asarray(f(a, p)), np.asarray(dense(a, p)))


def test_rows_are_grouped_into_blocks():
    """F's shapes plus an empty row: runs of rows with diagonal offsets or shared columns, the
    identity rows split by the empty one (the filter's own F makes 5 blocks)."""
    from rfodg_jax.estimation.ekf import F_PATTERN

    assert len(structured._groups(F_PATTERN)) == 5
    assert sum(len(t) for _, _, t in structured._groups(F_PATTERN)) == 15
    runs = structured._groups(_block_diagonal())
    assert [(i0, i1) for i0, i1, _ in runs] == [(0, 3), (3, 6), (6, 9), (9, 12), (12, 13), (13, 16), (16, 19)]
    assert runs[0][2] == [(ONE, "diag", 0), (ANY, "diag", 3)]
    assert runs[2][2] == [(ANY, "col", 6), (ANY, "col", 7), (ANY, "col", 8)]
    assert runs[4][2] == []  # the empty row
