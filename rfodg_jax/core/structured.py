"""Matrix products that skip the entries known to be zero (or one) when the program is traced.

The filter's matrices are mostly structure: the error-state transition F is the identity plus a
few 3×3 blocks (49 of its 361 entries are not 0, and 13 of those are exactly 1), and I − K H of a
measurement is the identity but for the columns the measurement depends on. A dense product
spends 19 multiply-adds on each output entry whatever the zeros; these multiply only by the
structural nonzeros and take the exact ones as they are, as EKF2's generated covariance code does.

Same bits as :func:`rfodg_jax.core.math3d.matmul`: each output entry is summed in the same index
order, and a skipped term is an exact 0 (x + 0·y = x and 1·y = y for finite y); only the sign of
an entry that is exactly zero may differ. The pattern is a static NumPy array of :data:`ZERO`,
:data:`ONE` and :data:`ANY`; an entry it calls zero or one must be exactly that (the callers'
tests check it).

Consecutive rows whose terms line up (the same shared columns, or the same offset from the
diagonal, in the same order) are computed together as one block, so the program stays small: F's
19 rows are 5 blocks, 15 block terms in all against the dense product's 19 full-size ones.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

ZERO, ONE, ANY = 0, 1, 2


def _groups(pattern: np.ndarray) -> list[tuple[int, int, list[tuple[int, str, int]]]]:
    """Runs of consecutive rows [i0, i1) computable as one block, each with its terms in column
    order: (kind, "col", k) for the same column k in every row, (kind, "diag", d) for column i + d
    in row i."""
    nz = [np.flatnonzero(row) for row in pattern]
    runs, i0, n = [], 0, pattern.shape[0]
    while i0 < n:
        cols, modes, i1 = nz[i0], None, i0 + 1
        while i1 < n and len(nz[i1]) == len(cols) and np.array_equal(pattern[i1, nz[i1]], pattern[i0, cols]):
            step = nz[i1] - cols
            here = ["col" if (d == 0) else "diag" if d == i1 - i0 else None for d in step]
            if None in here or (modes is not None and here != modes):
                break
            modes, i1 = here, i1 + 1
        modes = modes or ["col"] * len(cols)
        terms = [(int(pattern[i0, k]), m, int(k) if m == "col" else int(k - i0)) for k, m in zip(cols, modes)]
        runs.append((i0, i1, terms))
        i0 = i1
    return runs


def matmul_left(a, pattern: np.ndarray, b):
    """a @ b for a (n, k) whose entries follow ``pattern`` (n, k), and b (k, m)."""
    blocks = []
    for i0, i1, terms in _groups(pattern):
        acc = None
        for kind, how, k in terms:
            if how == "col":
                rows_b = jnp.broadcast_to(b[k], (i1 - i0, b.shape[1]))
                coef = a[i0:i1, k]
            else:  # row i uses column i + k
                rows_b = b[i0 + k : i1 + k]
                # static slices, not jnp.diagonal's gather (cheaper to compile and to fuse)
                coef = jnp.stack([a[i, i + k] for i in range(i0, i1)])
            term = rows_b if kind == ONE else coef[:, None] * rows_b
            acc = term if acc is None else acc + term
        blocks.append(jnp.zeros((i1 - i0, b.shape[1]), b.dtype) if acc is None else acc)
    return jnp.concatenate(blocks, axis=0)


def matmul_right(a, b, pattern: np.ndarray):
    """a @ b for a (n, k) and b (k, m) whose entries follow ``pattern`` (k, m): (bᵀ aᵀ)ᵀ, whose
    entries are the same products (x·y = y·x exactly) summed in the same order."""
    return matmul_left(b.T, pattern.T, a.T).T


def _runs(idx) -> list[tuple[int, int]]:
    """[start, stop) of each run of consecutive indices in the ascending ``idx``."""
    runs = []
    for i in idx:
        if runs and runs[-1][1] == i:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


def take(a, idx, axis: int = 0):
    """``a`` at the static ascending indices ``idx`` along ``axis``, as slices (no gather)."""
    return jnp.concatenate([jax.lax.slice_in_dim(a, i, j, axis=axis) for i, j in _runs(idx)], axis=axis)


def embed(values, idx, n: int):
    """A length-``n`` vector holding ``values`` at the static ascending indices ``idx`` and 0
    elsewhere, by concatenation (no scatter)."""
    parts, at, v = [], 0, 0
    for i, j in _runs(idx):
        if i > at:
            parts.append(jnp.zeros(i - at, values.dtype))
        parts.append(values[v : v + j - i])
        at, v = j, v + j - i
    if at < n:
        parts.append(jnp.zeros(n - at, values.dtype))
    return jnp.concatenate(parts)


def identity_but_columns(n: int, columns) -> np.ndarray:
    """The pattern of I − X with X nonzero only in ``columns``: ones on the diagonal elsewhere."""
    p = np.diag(np.full(n, ONE, np.int8))
    p[:, list(columns)] = ANY
    return p
