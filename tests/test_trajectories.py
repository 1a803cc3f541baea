import jax.numpy as jnp
import numpy as np
import pytest

from rfodg_jax.flights.parametric import (
    CIRCLE,
    LEMNISCATE,
    Parametric,
    basis_from_normal,
    derivatives,
    position,
    reference,
)


def level(kind, c=(10.0, -20.0, 900.0), r=50.0, w=0.2):
    n, v1, v2 = basis_from_normal(jnp.array([0.0, 0.0, 1.0]))
    return Parametric(jnp.int32(kind), jnp.array(c), n, v1, v2, jnp.float32(r), jnp.float32(w))


def test_circle_hand_computed_points():
    tr = level(CIRCLE)
    # Level path, heading 0: v1 = east, v2 = north. p(t) = c + r(cos ωt v1 + sin ωt v2).
    np.testing.assert_allclose(position(tr, 0.0), [60.0, -20.0, 900.0], atol=1e-4)  # starts at c + r·v1
    quarter = (np.pi / 2) / 0.2
    np.testing.assert_allclose(position(tr, quarter), [10.0, 30.0, 900.0], atol=1e-3)
    np.testing.assert_allclose(position(tr, 2 * quarter), [-40.0, -20.0, 900.0], atol=1e-3)
    p, v, a, j = derivatives(tr, jnp.float32(1.3))
    np.testing.assert_allclose(jnp.linalg.norm(v), 50 * 0.2, rtol=1e-5)  # speed r·ω
    np.testing.assert_allclose(jnp.linalg.norm(a), 50 * 0.2**2, rtol=1e-5)  # centripetal r·ω²
    np.testing.assert_allclose(jnp.linalg.norm(j), 50 * 0.2**3, rtol=1e-5)


def test_lemniscate_hand_computed_points():
    tr = level(LEMNISCATE)
    # p(t) = c + r(cos ωt v1 + sin 2ωt v2): at ωt = π/4 → (r cos π/4, r sin π/2).
    t = (np.pi / 4) / 0.2
    np.testing.assert_allclose(position(tr, t), [10 + 50 * np.cos(np.pi / 4), -20 + 50.0, 900.0], atol=1e-3)
    np.testing.assert_allclose(position(tr, (np.pi / 2) / 0.2), [10.0, -20.0, 900.0], atol=1e-3)  # crossing point
    # Velocity at t = 0 is r ω (0, 2): the peak speed, twice r·ω.
    _, v, a, _ = derivatives(tr, jnp.float32(0.0))
    np.testing.assert_allclose(v, [0.0, 2 * 50 * 0.2, 0.0], atol=1e-4)
    np.testing.assert_allclose(a, [-50 * 0.04, 0.0, 0.0], atol=1e-4)


def test_derivatives_match_finite_differences():
    n, v1, v2 = basis_from_normal(jnp.array([0.3, -0.2, 0.9]), 0.7)
    tr = Parametric(jnp.int32(LEMNISCATE), jnp.array([1.0, 2.0, 3.0]), n, v1, v2, jnp.float32(80.0), jnp.float32(0.11))
    c, V1, V2 = np.asarray(tr.center_m, np.float64), np.asarray(v1, np.float64), np.asarray(v2, np.float64)

    def p64(s):  # Eq. 2 in float64, independent of the JAX code
        return c + 80.0 * (np.cos(0.11 * s) * V1 + np.sin(2 * 0.11 * s) * V2)

    t, h = 7.0, 1e-2
    _, v, a, j = derivatives(tr, jnp.float32(t))
    np.testing.assert_allclose(v, (p64(t + h) - p64(t - h)) / (2 * h), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a, (p64(t + h) - 2 * p64(t) + p64(t - h)) / h**2, rtol=1e-3, atol=1e-4)
    fd_j = (p64(t + 2 * h) - 2 * p64(t + h) + 2 * p64(t - h) - p64(t - 2 * h)) / (2 * h**3)
    np.testing.assert_allclose(j, fd_j, rtol=1e-2, atol=1e-4)


@pytest.mark.parametrize("seed", range(5))
def test_basis_orthonormal_right_handed(seed):
    rng = np.random.default_rng(seed)
    for normal in [rng.normal(size=3), [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1e-4, 0.0]]:
        n, v1, v2 = basis_from_normal(jnp.asarray(normal, jnp.float32), float(rng.uniform(0, 6.3)))
        M = np.stack([v1, v2, n])
        np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(np.cross(v1, v2), n, atol=1e-5)
        np.testing.assert_allclose(n, np.asarray(normal) / np.linalg.norm(normal), atol=1e-5)


def test_basis_deterministic_and_level_default():
    n, v1, v2 = basis_from_normal(jnp.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(v1, [1, 0, 0], atol=1e-7)
    np.testing.assert_allclose(v2, [0, 1, 0], atol=1e-7)
    a = basis_from_normal(jnp.array([0.1, 0.2, 0.9]), 0.3)
    b = basis_from_normal(jnp.array([0.1, 0.2, 0.9]), 0.3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_reference_yaw_follows_velocity():
    tr = level(CIRCLE)
    ref = reference(tr, jnp.float32(0.0))  # velocity is +north at t = 0
    np.testing.assert_allclose(ref.yaw_rad, np.pi / 2, atol=1e-5)
    np.testing.assert_allclose(ref.yaw_rate_radps, 0.2, atol=1e-5)  # turning left at ω
