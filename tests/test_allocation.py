"""Thrust allocation with priorities (controller.allocate), checked against numpy / linear programs
built from the vehicle's allocation matrix A ([f, Mx, My, Mz] = A @ u), not from the implementation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

from rfodg_jax.core.constants import GRAVITY_MPS2
from rfodg_jax.physics import controller as ctl
from rfodg_jax.physics.vehicle import QuadrotorParams

VP = QuadrotorParams()
A = VP.allocation()
UMAX = VP.max_thrust_per_rotor_n
CP = ctl.make_params(VP, ctl.ControllerConfig())
HOVER_N = VP.mass_kg * GRAVITY_MPS2
BOUNDS = [(0.0, UMAX)] * 4
_allocate = jax.jit(jax.vmap(lambda f, m: ctl.allocate(CP, f, m)))


def allocate(cmd):
    """Rotor thrusts (n, 4) for commands (n, 4) = [f, Mx, My, Mz]."""
    cmd = jnp.asarray(np.atleast_2d(cmd), jnp.float32)
    return np.asarray(_allocate(cmd[:, 0], cmd[:, 1:]), np.float64)


def fits(u, tol=0.0):
    return bool(np.all((u >= -tol) & (u <= UMAX + tol)))


def max_yaw(f, mx, my, sign):
    """Largest sign·Mz over rotor thrusts in [0, UMAX] with thrust f and roll/pitch (mx, my)."""
    res = linprog(-sign * A[3], A_eq=A[:3], b_eq=[f, mx, my], bounds=BOUNDS, method="highs")
    assert res.status == 0, res.message
    return sign * A[3] @ res.x


def thrust_range(mx, my, mz):
    """(min, max) thrust with roll/pitch (mx, my) and a yaw moment between 0 and mz, or None where
    none exists."""
    a_ub = np.vstack([A[3], -A[3]])
    b_ub = [max(mz, 0.0), -min(mz, 0.0)]
    out = []
    for sign in (1.0, -1.0):
        res = linprog(sign * A[0], A_ub=a_ub, b_ub=b_ub, A_eq=A[1:3], b_eq=[mx, my], bounds=BOUNDS, method="highs")
        if res.status == 2:
            return None
        assert res.status == 0, res.message
        out.append(A[0] @ res.x)
    return tuple(out)


def max_tilt_moment(d):
    """Largest t with (Mx, My) = t·d for any thrust and yaw (variables u0..u3, t)."""
    a_eq = np.hstack([A[1:3], -np.asarray(d, np.float64)[:, None]])
    res = linprog([0, 0, 0, 0, -1.0], A_eq=a_eq, b_eq=[0, 0], bounds=[*BOUNDS, (0, None)], method="highs")
    assert res.status == 0, res.message
    return res.x[-1]


def old_clip_all(cmd):
    """The allocation before priorities: the inverse, every rotor clipped alike."""
    return np.clip(np.linalg.solve(A, cmd), 0.0, UMAX)


def expected(cmd):
    """[f, Mx, My, Mz] the priorities call for, by LPs: roll/pitch whole if some collective holds
    them, else along their direction at the largest magnitude any rotor thrusts give; then the
    thrust nearest the command at which they fit with some part of the yaw command; then the most
    yaw of the commanded sign, at most the command."""
    f, mx, my, mz = cmd
    if thrust_range(mx, my, 0.0) is None:
        d = np.array([mx, my]) / np.hypot(mx, my)
        mx, my = max_tilt_moment(d) * (1 - 1e-9) * d  # just inside, for the LPs below
    lo, hi = thrust_range(mx, my, mz)
    f = float(np.clip(f, lo, hi))
    sign = 1.0 if mz >= 0 else -1.0
    return np.array([f, mx, my, sign * min(abs(mz), max_yaw(f, mx, my, sign))])


def test_unsaturated_is_the_exact_inverse():
    rng = np.random.default_rng(1)
    cmd = np.column_stack(
        [rng.uniform(8, 24, 400), rng.normal(0, 0.2, 400), rng.normal(0, 0.2, 400), rng.normal(0, 0.05, 400)]
    )
    inv = np.linalg.solve(A, cmd.T).T
    cmd = cmd[[fits(x, -0.01) for x in inv]]
    assert len(cmd) > 300
    u = allocate(cmd)
    np.testing.assert_allclose(u, np.linalg.solve(A, cmd.T).T, rtol=0, atol=1e-5)
    # and the float32 product the controller used before, to float32 rounding ...
    u32 = cmd.astype(np.float32) @ np.asarray(CP.alloc_inv).T
    np.testing.assert_allclose(u, u32, rtol=2e-7, atol=2e-6)
    # ... in fact bit for bit the plain mixer's result, alloc_inv · [f, M] (summed in math3d.matmul's fixed
    # order), so unsaturated flights do not change
    from rfodg_jax.core.math3d import matmul

    old = jax.jit(
        jax.vmap(lambda f, m: jnp.clip(matmul(CP.alloc_inv, jnp.concatenate([f[None], m])), 0.0, CP.max_thrust_n))
    )
    c32 = jnp.asarray(cmd, jnp.float32)
    np.testing.assert_array_equal(u, np.asarray(old(c32[:, 0], c32[:, 1:]), np.float64))


def test_huge_yaw_gives_way_to_thrust_and_roll_pitch():
    rng = np.random.default_rng(2)
    for _ in range(10):
        mx, my = rng.uniform(-0.5, 0.5, 2)
        mz = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 20.0)  # far beyond the ~0.2 N·m the rotors have
        cmd = np.array([HOVER_N, mx, my, mz])
        assert fits(np.linalg.solve(A, [HOVER_N, mx, my, 0.0]))  # roll/pitch fit: only yaw saturates
        u = allocate(cmd)[0]
        assert fits(u)
        got = A @ u
        np.testing.assert_allclose(got[:3], cmd[:3], rtol=0, atol=2e-5)
        assert 0 < np.sign(mz) * got[3] < abs(mz)
        best = max_yaw(*cmd[:3], np.sign(mz))
        assert best > 0.01  # a real yaw moment is left to give
        np.testing.assert_allclose(np.sign(mz) * got[3], best, rtol=1e-5, atol=1e-6)
        # the old clip of every rotor loses roll/pitch (or thrust) here
        old = A @ old_clip_all(cmd)
        assert np.max(np.abs(old[:3] - cmd[:3])) > 0.05


@pytest.mark.parametrize("direction_deg", [0.0, 45.0, 90.0, 200.0, 313.0])
def test_roll_pitch_beyond_reach_keep_direction_at_the_largest_magnitude(direction_deg):
    """Documented: Mx:My kept, scaled to the most the rotors can give; one rotor pair then sits at 0
    and max, which ties thrust to yaw: with no yaw command the collective is 2·max; a yaw command
    moves it toward the commanded thrust as far as that yaw allows."""
    d = np.array([np.cos(np.radians(direction_deg)), np.sin(np.radians(direction_deg))])
    tmax = max_tilt_moment(d)
    for f, mag, mz in [(HOVER_N, 3.0, 0.0), (0.0, 50.0, 0.0), (5.0, 4.0, 0.1), (30.0, 10.0, -0.1), (HOVER_N, 3.5, 1.0)]:
        assert mag > tmax
        cmd = np.array([f, *(mag * d), mz])
        u = allocate(cmd)[0]
        assert fits(u)
        got = A @ u
        np.testing.assert_allclose(got[1:3], tmax * d, rtol=0, atol=1e-5 * max(1.0, tmax))
        np.testing.assert_allclose(got, expected(cmd), atol=1e-4)
        if mz == 0:
            np.testing.assert_allclose(got[0], 2 * UMAX, atol=1e-4)
            np.testing.assert_allclose(got[3], 0.0, atol=1e-6)
        else:
            assert np.sign(mz) * got[3] >= -1e-6  # never yaw against the command


def test_random_commands_follow_the_priorities():
    """Wide random commands, each against the priorities computed by independent LPs (`expected`)."""
    rng = np.random.default_rng(3)
    n = 160
    cmd = np.column_stack([rng.uniform(-5, 40, n), rng.normal(0, 1.2, n), rng.normal(0, 1.2, n), rng.normal(0, 0.3, n)])
    u = allocate(cmd)
    assert np.all(np.isfinite(u)) and fits(u)
    cases = {"exact": 0, "f shifted": 0, "rp scaled": 0, "yaw cut": 0, "yaw keeps f": 0}
    for c, ui in zip(cmd, u):
        got, want = A @ ui, expected(c)
        np.testing.assert_allclose(got[0], want[0], atol=2e-5)
        np.testing.assert_allclose(got[1:3], want[1:3], atol=5e-6)
        np.testing.assert_allclose(got[3], want[3], atol=5e-7)
        cases["exact"] += bool(np.allclose(want, c, rtol=0, atol=1e-9))
        # thrust kept only thanks to the yaw command: [f, Mx, My, 0] alone leaves the rotor range
        cases["yaw keeps f"] += abs(want[0] - c[0]) < 1e-9 and not fits(np.linalg.solve(A, [*c[:3], 0.0]))
        cases["f shifted"] += abs(want[0] - c[0]) > 1e-3
        cases["rp scaled"] += bool(np.any(np.abs(want[1:3] - c[1:3]) > 1e-3))
        cases["yaw cut"] += abs(want[3]) < abs(c[3]) - 1e-3
    assert min(cases.values()) >= 5, cases  # every regime was exercised


def test_old_clip_loses_roll_where_the_priorities_keep_it():
    # near full collective with a roll step: the high rotors clip
    cmd = np.array([31.0, 0.5, 0.0, 0.0])
    old, new = A @ old_clip_all(cmd), A @ allocate(cmd)[0]
    assert old[1] < 0.8 * cmd[1]  # the old mixer lost more than 20 % of the roll moment
    np.testing.assert_allclose(new[1:], cmd[1:], atol=1e-5)  # the new one keeps it all ...
    assert cmd[0] - 2.0 < new[0] < cmd[0]  # ... for a little collective
    # hover with a yaw demand beyond reach plus some roll: the old mixer trades roll for yaw
    cmd = np.array([HOVER_N, 0.3, 0.0, 0.5])
    old, new = A @ old_clip_all(cmd), A @ allocate(cmd)[0]
    assert abs(old[1] - cmd[1]) > 0.1
    np.testing.assert_allclose(new[:3], cmd[:3], atol=2e-5)
    assert 0 < new[3] < cmd[3]


def test_allocation_is_continuous():
    """No jumps along fine sweeps of the command, across every switch between regimes; in particular
    where the yaw command itself brings the rotors back into range (the collective must not jump
    between shifting for roll/pitch alone and the exact inverse)."""
    # this command fits only thanks to its yaw moment: with less yaw the thrust has to rise
    base = np.array([11.84, -0.705, 1.74, 0.0])
    assert not fits(np.linalg.solve(A, base)) and fits(np.linalg.solve(A, base + [0, 0, 0, 0.04]))
    rng = np.random.default_rng(4)
    lines = [(base, base + [0, 0, 0, 0.06])]
    lines += [
        (rng.normal([15, 0, 0, 0], [12, 1.5, 1.5, 0.3]), rng.normal([15, 0, 0, 0], [12, 1.5, 1.5, 0.3]))
        for _ in range(8)
    ]
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    for a, b in lines:
        cmd = a + t * (b - a)
        step = np.abs(np.diff(allocate(cmd), axis=0)).max()
        # piecewise linear in the command: a step of at most 1/(4·0.016) ≈ 16 N per N·m of yaw (×2
        # where thrust and yaw trade), far below any jump (the old select's was 2 N)
        assert step < 40 * np.abs(np.diff(cmd, axis=0)).max() + 1e-5, (a, b, step)
