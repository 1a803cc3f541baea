"""Every rotation, quaternion and Euler-angle helper of the project, in one place.

Conventions (REP 103): quaternions are (w, x, y, z) and rotate body → world; rotation matrices
are body→world (a body vector v_b maps to R @ v_b in the world); roll-pitch-yaw are fixed-axis
(R = Rz(yaw) Ry(pitch) Rx(roll)), the same as Z-Y-X intrinsic Euler angles, as ROS TF uses them.

The JAX functions are written for one rotation (vmap for many); the NumPy ones (``rpy_*``)
serve the host side (mounts, manifests, exports) and broadcast.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

# Per-flight sums and products, batch-size independent. Under vmap, XLA CPU picks a dot's or a
# reduction's summation order from the shapes it sees, the batch included: a dot with an operand
# that vmap leaves unbatched (a constant, a parameter) becomes one GEMM with the flights folded into
# its rows, and Eigen treats the remainder rows of a block differently; a batch of one drops the
# batch dimension and takes another kernel; a reduce vectorises by the array's size. A flight's
# value then changes in its last bits with physics.batch_size, and the closed loop (controller,
# EKF) amplifies that. A chain of elementwise adds in index order is evaluated the same way for
# every element whatever the batch, so every per-flight sum and product of the step uses these.


def fsum(x, axis=-1):
    """Sum over one (small, static) axis in index order, x[0] + x[1] + …, by elementwise adds."""
    x = jnp.moveaxis(jnp.asarray(x), axis, 0)
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i]
    return acc


def fdot(u, v):
    """u · v over the last axis, in index order (see fsum)."""
    return fsum(jnp.asarray(u) * jnp.asarray(v), -1)


def fnorm(v, axis=-1, keepdims=False):
    """Euclidean norm over one axis, the squares summed in index order (see fsum)."""
    v = jnp.asarray(v)
    n = jnp.sqrt(fsum(v * v, axis))
    return jnp.expand_dims(n, axis) if keepdims else n


def matmul(a, b):
    """a @ b for matrices (..., n, k) and vectors (k,), leading dimensions broadcast, with each
    output element summed over k in index order by elementwise ops (see fsum): the same bits for a
    flight whatever the batch size, where ``a @ b`` differs once either operand is unbatched."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.ndim == 1 and b.ndim == 1:
        terms = [a[k] * b[k] for k in range(a.shape[0])]
    elif b.ndim == 1:
        terms = [a[..., :, k] * b[k] for k in range(a.shape[-1])]
    elif a.ndim == 1:
        terms = [a[k] * b[..., k, :] for k in range(a.shape[0])]
    else:
        terms = [a[..., :, k, None] * b[..., None, k, :] for k in range(a.shape[-1])]
    acc = terms[0]
    for t in terms[1:]:
        acc = acc + t
    return acc


def solve_spd(S, B):
    """S⁻¹ B for a small symmetric positive-definite S (n, n) (static n) and B (n, ...): Cholesky,
    forward and back substitution unrolled into elementwise ops (batch-size independent, unlike
    jnp.linalg.solve's LU kernels)."""
    n = S.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = S[j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            t = S[i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t / L[j][j]
    y = []
    for i in range(n):
        t = B[i]
        for k in range(i):
            t = t - L[i][k] * y[k]
        y.append(t / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        t = y[i]
        for k in range(i + 1, n):
            t = t - L[k][i] * x[k]
        x[i] = t / L[i][i]
    return jnp.stack(x)


def quat_to_rot(q_wxyz):
    """Rotation matrix (body→world) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q_wxyz
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w ≥ 0 (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = jnp.array(
        [
            [1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]],
            [R[2, 1] - R[1, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]],
            [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1]],
            [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - R[0, 0] - R[1, 1] + R[2, 2]],
        ]
    )
    i = jnp.argmax(jnp.array([tr, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[i]
    q = q / fnorm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_mul(a, b):
    """Hamilton product a ⊗ b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_integrate(q, omega_b_radps, dt_s):
    """q ⊗ (rotation by |ω|·dt about ω), normalised: MuJoCo's free-joint quaternion update for a
    body-frame angular velocity ω (rad/s) over dt (s)."""
    norm = fnorm(omega_b_radps)
    axis = omega_b_radps / (norm + 1e-15)  # MuJoCo's mjMINVAL guard
    half = 0.5 * dt_s * norm
    dq = jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * axis])
    out = quat_mul(q, dq)
    return out / fnorm(out)


def euler_zyx(R):
    """(roll, pitch, yaw) in rad, Z-Y-X intrinsic, of a body→world rotation matrix."""
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    pitch = -jnp.arcsin(jnp.clip(R[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return jnp.stack([roll, pitch, yaw])


def vee(S):
    """The vector ω of a skew-symmetric matrix S = [ω]×."""
    return jnp.array([S[2, 1], S[0, 2], S[1, 0]])


def rpy_to_matrix(rpy) -> np.ndarray:
    """Rotation matrix of fixed-axis roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), ROS convention."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def quat_to_matrix(q_wxyz) -> np.ndarray:
    """Host float64 (..., 3, 3) rotations of (..., 4) quaternions (w, x, y, z), renormalised: exactly
    orthonormal to float64, for data read back from float32 columns (quat_to_rot is the JAX one)."""
    q = np.asarray(q_wxyz, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """Rotation matrix (float64) of a rotation vector (rad), host side: Rodrigues' formula."""
    v = np.asarray(rotvec, np.float64)
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def rpy_to_quat_wxyz(roll, pitch, yaw) -> np.ndarray:
    """Quaternion (w, x, y, z) of the same fixed-axis roll-pitch-yaw; arrays broadcast, last axis 4."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(np.multiply(roll, 0.5)),
        np.sin(np.multiply(roll, 0.5)),
        np.cos(np.multiply(pitch, 0.5)),
        np.sin(np.multiply(pitch, 0.5)),
        np.cos(np.multiply(yaw, 0.5)),
        np.sin(np.multiply(yaw, 0.5)),
    )
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        -1,
    )


def skew(v):
    """[v]×, the matrix of the cross product v × ·."""
    return jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi):
    """Rotation matrix of the rotation vector φ (rad; Rodrigues), exact and smooth at φ = 0."""
    th2 = fdot(phi, phi)
    th = jnp.sqrt(th2 + 1e-30)
    small = th2 < 1e-8
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / (th2 + 1e-30))
    K = skew(phi)
    return jnp.eye(3) + a * K + b * matmul(K, K)


def quat_from_rotvec(phi):
    """Unit quaternion (w, x, y, z) of the rotation vector φ (rad)."""
    th2 = fdot(phi, phi)
    th = jnp.sqrt(th2 + 1e-30)
    s = jnp.where(th2 < 1e-8, 0.5 - th2 / 48.0, jnp.sin(0.5 * th) / th)
    return jnp.concatenate([jnp.cos(0.5 * th)[None], s * phi])
