"""The terrain surface MuJoCo collides with (the heightfield's triangles), checked against C MuJoCo:
``height_at``/``ray_cast`` with ``surface="triangles"`` against ``mj_ray``, and the sphere touch
checks of rfodg_jax.physics.touch against ``mj_forward``'s contacts, over a steep random grid."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from rfodg_jax.core.heightfield import height_at, make_heightfield, ray_cast, with_surface
from rfodg_jax.physics import touch
from rfodg_jax.physics import vehicle as V
from rfodg_jax.physics._mjx import mjx

NX, NY, DX, DY, X0, Y0 = 8, 6, 30.0, 25.0, 1200.0, -700.0
LO, HI = 800.0, 1100.0
R = 0.3
RIDGE = (1, 1)  # cell (j, i): nodes (j,i), (j+1,i+1) high, the other two low: a ridge along the diagonal
VALLEY = (3, 5)  # ... and the reverse: a valley


def cell_centre(j, i):
    return X0 + (i + 0.5) * DX, Y0 + (j + 0.5) * DY


@pytest.fixture(scope="module")
def terrain():
    rng = np.random.default_rng(7)
    z = rng.uniform(LO, HI, (NY, NX))  # slopes up to 300 m over one 25–30 m cell
    for (j, i), (diag, off) in ((RIDGE, (HI, LO)), (VALLEY, (LO, HI))):
        z[j, i] = z[j + 1, i + 1] = diag
        z[j, i + 1] = z[j + 1, i] = off
    z = z.astype(np.float32)
    geo = V.HfieldGeometry.from_grid(z, X0, Y0, DX, DY)
    mj, m = V.build_model(V.QuadrotorParams(collision_radius_m=R), geo, 0.005, True)
    hf = make_heightfield(z, X0, Y0, DX, DY)
    return {"z": z, "mj": mj, "m": m, "hf": hf, "tri": with_surface(hf, "triangles"), "rng": rng}


def c_ray_down(mj, x, y, top):
    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    gid = np.zeros(1, np.int32)
    body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "base_link")
    return np.array([top - mujoco.mj_ray(mj, d, [a, b, top], [0, 0, -1.0], None, 1, body, gid) for a, b in zip(x, y)])


def test_surface_field_default_and_validation(terrain):
    hf = terrain["hf"]
    assert hf.surface == "bilinear"
    assert jax.tree_util.tree_structure(hf) != jax.tree_util.tree_structure(terrain["tri"])  # static: recompiles
    assert len(jax.tree_util.tree_leaves(terrain["tri"])) == len(jax.tree_util.tree_leaves(hf))
    with pytest.raises(ValueError, match="surface"):
        with_surface(hf, "bicubic")
    # both surfaces pass through the nodes
    jj, ii = np.mgrid[0:NY, 0:NX]
    for s in (hf, terrain["tri"]):
        np.testing.assert_allclose(np.asarray(height_at(s, X0 + ii * DX, Y0 + jj * DY)), terrain["z"], atol=1e-3)


def test_triangles_match_mj_ray(terrain):
    """height_at(surface="triangles") is MuJoCo's surface: vertical mj_ray hits to 1e-4 of the span."""
    rng = np.random.default_rng(1)
    n = 2000
    x = rng.uniform(X0, X0 + (NX - 1) * DX, n)
    y = rng.uniform(Y0, Y0 + (NY - 1) * DY, n)
    c = c_ray_down(terrain["mj"], x, y, HI + 500.0)
    span = float(terrain["z"].max() - terrain["z"].min())
    tri = np.asarray(height_at(terrain["tri"], jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)))
    bil = np.asarray(height_at(terrain["hf"], jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)))
    assert np.abs(tri - c).max() < 1e-4 * span
    assert np.abs(bil - c).max() > 0.1 * span  # the bilinear surface is another surface
    # at the ridge and valley cells' centres: triangles on the diagonal, bilinear half-way (150 m off)
    (xr, yr), (xv, yv) = cell_centre(*RIDGE), cell_centre(*VALLEY)
    np.testing.assert_allclose(c_ray_down(terrain["mj"], [xr, xv], [yr, yv], HI + 500.0), [HI, LO], atol=1e-3)
    np.testing.assert_allclose(np.asarray(height_at(terrain["hf"], jnp.array([xr, xv]), jnp.array([yr, yv]))), 950.0)


def test_ray_cast_follows_surface(terrain):
    """Oblique rays (the LiDAR's and the camera's ray_cast) hit the triangles where mj_ray does."""
    rng = np.random.default_rng(2)
    n = 300
    mj = terrain["mj"]
    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "base_link")
    o = np.stack(
        [rng.uniform(X0, X0 + (NX - 1) * DX, n), rng.uniform(Y0, Y0 + (NY - 1) * DY, n), np.full(n, HI + 20)], 1
    )
    el, az = rng.uniform(np.radians(50), np.radians(85), n), rng.uniform(0, 2 * np.pi, n)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], 1)
    gid = np.zeros(1, np.int32)
    t_c = np.array([mujoco.mj_ray(mj, d, o[k], dirs[k], None, 1, body, gid) for k in range(n)])
    cast = jax.jit(jax.vmap(lambda hf, o, d: ray_cast(hf, o, d, 0.0, 1500.0, n_steps=256)[0], in_axes=(None, 0, 0)))
    t_tri = np.asarray(cast(terrain["tri"], jnp.asarray(o, jnp.float32), jnp.asarray(dirs, jnp.float32)))
    t_bil = np.asarray(cast(terrain["hf"], jnp.asarray(o, jnp.float32), jnp.asarray(dirs, jnp.float32)))
    ok = np.isfinite(t_tri) & (t_c > 0)  # both hit, inside the grid
    assert ok.sum() > 0.5 * n
    err = np.abs(t_tri[ok] - t_c[ok])
    assert np.median(err) < 1e-3 and np.mean(err < 0.01) > 0.98  # a sliver thinner than a step can be missed
    okb = ok & np.isfinite(t_bil)
    assert np.abs(t_bil[okb] - t_c[okb]).max() > 1.0


@pytest.fixture(scope="module")
def contacts(terrain):
    """MJX (one mjx.step, jit once, vmap over positions) and C MuJoCo (mj_forward) at random sphere
    positions near the triangle surface, plus the ridge and valley cases (last two)."""
    rng, mj, m = terrain["rng"], terrain["mj"], terrain["m"]
    n = 600
    x = rng.uniform(X0 + 1, X0 + (NX - 1) * DX - 1, n)
    y = rng.uniform(Y0 + 1, Y0 + (NY - 1) * DY - 1, n)
    h = np.asarray(height_at(terrain["tri"], jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)), np.float64)
    zc = h + rng.uniform(-0.3, 3.0, n)  # steep slopes: a sphere touches them up to r / cos(slope) above
    (xr, yr), (xv, yv) = cell_centre(*RIDGE), cell_centre(*VALLEY)
    x, y = np.r_[x, xr, xv], np.r_[y, yr, yv]
    zc = np.r_[zc, HI + 0.2, LO + 50.0]  # 0.1 m into the ridge; 50 m above the valley floor
    qpos = np.tile(mj.qpos0, (len(x), 1))
    qpos[:, :3] = np.stack([x, y, zc], 1)
    d0 = mjx.make_data(m)
    geoms = touch.touch_geoms(mj)

    @jax.jit
    def run(qpos):
        def one(q):
            # mjx.step, as the rollout has it: its contacts are those of the positions it started from
            s = mjx.step(m, d0.replace(qpos=q))
            return {
                "touch": touch.contact_touch(s, 0.0, geoms),
                "touch_any": touch.contact_touch(s),
                "touch_5cm": touch.contact_touch(s, 0.05, geoms),
                "dist": touch.contact_dist_m(s, geoms),
                "moved": s.qpos[:3] - q[:3],
            }

        return jax.vmap(one)(qpos)

    out = {k: np.asarray(v) for k, v in run(jnp.asarray(qpos)).items()}
    gap = jax.jit(jax.vmap(lambda c, r: touch.sphere_gap_m(terrain["hf"], c, r, r + 1.0), in_axes=(0, None)))
    out["gap"] = np.asarray(gap(jnp.asarray(qpos[:, :3], jnp.float32), R))
    hit = jax.jit(jax.vmap(lambda c, tol: touch.sphere_touch(terrain["tri"], c, R, tol), in_axes=(0, None)))
    out["sphere_touch"] = np.asarray(hit(jnp.asarray(qpos[:, :3], jnp.float32), 0.0))
    out["sphere_touch_5cm"] = np.asarray(hit(jnp.asarray(qpos[:, :3], jnp.float32), 0.05))

    # C MuJoCo (float64): contacts as mj_forward finds them, and with a 1.5 m margin the distances
    md = mujoco.MjData(mj)
    c_touch, c_dist = np.zeros(len(x), bool), np.full(len(x), np.inf)
    for k in range(len(x)):
        md.qpos[:] = qpos[k]
        mujoco.mj_forward(mj, md)
        c_touch[k] = md.ncon > 0
    mj.geom_margin[geoms[1]] = 1.5
    for k in range(len(x)):
        md.qpos[:] = qpos[k]
        mujoco.mj_forward(mj, md)
        if md.ncon:
            c_dist[k] = min(md.contact[q].dist for q in range(md.ncon))
    mj.geom_margin[geoms[1]] = 0.0
    out.update(c_touch=c_touch, c_dist=c_dist, x=x, y=y, z=zc)
    out["bilinear_touch"] = zc - R <= np.asarray(height_at(terrain["hf"], jnp.asarray(x), jnp.asarray(y)))
    out["vertical_tri_touch"] = zc - R <= np.asarray(height_at(terrain["tri"], jnp.asarray(x), jnp.asarray(y)))
    return out


def _geo(terrain):
    return V.HfieldGeometry.from_grid(terrain["z"], X0, Y0, DX, DY)


def test_contact_touch_matches_c_mujoco(contacts):
    c = contacts
    assert 0.2 < c["c_touch"].mean() < 0.8  # a real mix of touching and clear
    np.testing.assert_array_equal(c["touch"], c["c_touch"])
    np.testing.assert_array_equal(c["touch_any"], c["touch"])  # the vehicle model has only this pair
    act = c["c_touch"]
    np.testing.assert_allclose(c["dist"][act], c["c_dist"][act], atol=1e-3)  # penetration depths
    # a positive tolerance: never a false near miss, but most are not seen (MJX reads 1.0)
    near = c["c_dist"] <= 0.05
    assert not (c["touch_5cm"] & ~near).any()
    assert (near & ~c["touch_5cm"]).sum() > 0
    assert np.abs(c["moved"]).max() > 0  # (the step did move the touching spheres: a step behind)


def test_sphere_touch_matches_c_mujoco(contacts):
    c = contacts
    clear_of_edge = np.abs(c["c_dist"]) > 1e-4  # float32 against float64 at the boundary
    np.testing.assert_array_equal(c["sphere_touch"][clear_of_edge], c["c_touch"][clear_of_edge])
    # (centre above the surface: under it C reports the depth into one prism, which may be a side wall)
    seen = (c["c_dist"] < 0.95) & (
        c["gap"] > -R
    )  # distances C reports within its 1.5 m margin, and sphere_gap_m's reach
    assert seen.sum() > 0.5 * len(seen)
    np.testing.assert_allclose(c["gap"][seen], c["c_dist"][seen], atol=5e-4)
    near = c["c_dist"] <= 0.05
    np.testing.assert_array_equal(
        c["sphere_touch_5cm"][np.abs(c["c_dist"] - 0.05) > 1e-4], near[np.abs(c["c_dist"] - 0.05) > 1e-4]
    )


def test_bilinear_check_disagrees_with_physics(contacts):
    """The rollout's z − r ≤ height_at(bilinear) misses contacts and invents others in steep cells."""
    c = contacts
    ridge, valley = -2, -1
    assert c["c_touch"][ridge] and c["touch"][ridge] and c["sphere_touch"][ridge]
    assert not c["bilinear_touch"][ridge]  # skimming the ridge 0.1 m deep, 150 m above the bilinear surface
    assert not c["c_touch"][valley] and not c["touch"][valley] and not c["sphere_touch"][valley]
    assert c["bilinear_touch"][valley]  # 50 m above the valley floor, 100 m under the bilinear surface
    rnd = slice(0, -2)
    assert (c["c_touch"][rnd] & ~c["bilinear_touch"][rnd]).sum() > 0
    assert (~c["c_touch"][rnd] & c["bilinear_touch"][rnd]).sum() > 0
    # even on the triangles a vertical test flags only a subset: a slope is touched from r / cos(slope) above
    assert not (c["vertical_tri_touch"] & ~c["c_touch"]).any()
    assert (c["c_touch"] & ~c["vertical_tri_touch"]).sum() > 0


def test_contact_touch_inactive_slots(terrain):
    m = terrain["m"]
    d0 = mjx.make_data(m)  # slots at dist 0, geom −1: no contact
    assert np.asarray(d0._impl.contact.dist).tolist() == [0.0] * 4
    assert not bool(touch.contact_touch(d0))
    assert np.isinf(float(touch.contact_dist_m(d0)))
    _, m_free = V.build_model(V.QuadrotorParams(), _geo(terrain), 0.005, False)
    with pytest.raises(ValueError, match="no contact slots"):
        touch.contact_touch(mjx.make_data(m_free))


@pytest.mark.slow  # CI budget: a compile of its own (runs with pytest -m slow)
def test_contact_mode_rollout_flags_what_mujoco_touches(terrain):
    """In contact mode the rollout's crash flag follows MuJoCo: a vehicle hovering 0.1 m into the
    ridge cell's triangles (150 m above its bilinear surface) is crashed at once, one hovering 50 m
    above the valley floor (100 m under the bilinear surface) is not — as C MuJoCo's mj_forward
    says for both positions, and the reverse of what the bilinear height query would say."""
    from conftest import sensor_suite

    from rfodg_jax.flights.parametric import CIRCLE, Parametric
    from rfodg_jax.flights.placement import flight_keys
    from rfodg_jax.physics import controller, rollout

    vp = V.QuadrotorParams(collision_radius_m=R)
    (xr, yr), (xv, yv) = cell_centre(*RIDGE), cell_centre(*VALLEY)
    centres = np.array([[xr, yr, HI + 0.2], [xv, yv, LO + 50.0]], np.float32)
    n = len(centres)
    rep = lambda a: jnp.asarray(np.repeat(np.asarray(a, np.float32)[None], n, 0))
    hover = Parametric(  # a circle of 1 mm at ω = 0: hovering at its start
        kind=jnp.full(n, CIRCLE, jnp.int32),
        center_m=jnp.asarray(centres),
        normal=rep([0, 0, 1]),
        v1=rep([1, 0, 0]),
        v2=rep([0, 1, 0]),
        radius_m=jnp.full(n, 1e-3, jnp.float32),
        omega_radps=jnp.zeros(n, jnp.float32),
    )
    sc = rollout.StepConfig(
        sensors=sensor_suite(),
        collision_radius_m=R,
        terrain_contact=True,
        aero=vp.aero_params(),
        feedback="truth",
        estimator=None,
    )
    cp = controller.make_params(vp, controller.ControllerConfig())
    states = rollout.init_flights(terrain["m"], cp, sc, hover, flight_keys(0, np.arange(n)))
    states, _ = rollout.simulate_chunk(terrain["m"], terrain["tri"], cp, hover, states, jnp.int32(0), sc, n_rows=2)
    crashed = np.asarray(states.crashed)

    mj, md = terrain["mj"], mujoco.MjData(terrain["mj"])
    c_touch = []
    for c in centres.astype(np.float64) + [[1e-3, 0, 0]]:
        md.qpos[:3] = c
        mujoco.mj_forward(mj, md)
        c_touch.append(md.ncon > 0)
    bilinear = centres[:, 2] - R <= np.asarray(
        height_at(terrain["hf"], jnp.asarray(centres[:, 0]), jnp.asarray(centres[:, 1]))
    )
    assert c_touch == [True, False]
    np.testing.assert_array_equal(crashed, c_touch)
    np.testing.assert_array_equal(bilinear, [False, True])  # what the old check would have flagged
