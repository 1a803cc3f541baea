import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

from rfodg_jax.core.errors import ConfigError, PlacementError
from rfodg_jax.core.heightfield import height_at
from rfodg_jax.flights.parametric import position
from rfodg_jax.flights.placement import PlacementConfig, place_flights

CFG = PlacementConfig(
    radius_m=(40.0, 120.0), speed_mps=(3.0, 7.0), clearance_m=(30.0, 50.0), margin_m=60.0, max_attempts=64
)


def test_placed_flights_keep_clearance_and_stay_inside(sim):
    hf = sim["hf"]
    trajs, info = place_flights(7, np.arange(24), hf, CFG)
    t = np.linspace(0, 1, 2000, dtype=np.float32)
    x0, y0, x1, y1 = hf.bounds_m()
    for i in range(24):
        tr = jax.tree_util.tree_map(lambda a: jnp.asarray(a[i]), trajs)
        p = np.asarray(jax.vmap(lambda s: position(tr, s))(jnp.asarray(t * 2 * np.pi / float(tr.omega_radps))))
        ground = np.asarray(height_at(hf, jnp.asarray(p[:, 0]), jnp.asarray(p[:, 1])))
        agl = p[:, 2] - ground
        # Dense check (2000 points, not the 256 used to place): within a metre of the drawn clearance.
        assert agl.min() >= info["clearance_m"][i] - 1.0
        assert CFG.clearance_m[0] - 1.0 <= agl.min()
        assert agl.mean() <= CFG.max_mean_agl_m + 1.0
        assert p[:, 0].min() >= x0 + CFG.margin_m - 1 and p[:, 0].max() <= x1 - CFG.margin_m + 1
        assert p[:, 1].min() >= y0 + CFG.margin_m - 1 and p[:, 1].max() <= y1 - CFG.margin_m + 1
        r, w = float(tr.radius_m), float(tr.omega_radps)
        assert CFG.radius_m[0] <= r <= CFG.radius_m[1] and CFG.speed_mps[0] - 1e-4 <= r * w <= CFG.speed_mps[1] + 1e-4
        np.testing.assert_allclose(p[0], np.asarray(tr.center_m) + r * np.asarray(tr.v1), atol=1e-2)  # c + r·v1


def test_flight_parameters_depend_on_seed_and_id_only(sim):
    a, _ = place_flights(3, np.arange(10), sim["hf"], CFG)
    b, _ = place_flights(3, np.array([5, 6, 7]), sim["hf"], CFG)
    c, _ = place_flights(4, np.array([5, 6, 7]), sim["hf"], CFG)
    np.testing.assert_array_equal(a.center_m[5:8], b.center_m)
    np.testing.assert_array_equal(a.radius_m[5:8], b.radius_m)
    assert not np.array_equal(b.radius_m, c.radius_m)


def test_region_too_small_for_radius_is_a_clear_error(sim):
    cfg = dataclasses.replace(CFG, radius_m=(2000.0, 3000.0), speed_mps=(5.0, 6.0))
    with pytest.raises(PlacementError) as e:
        place_flights(0, np.arange(4), sim["hf"], cfg)
    msg = str(e.value)
    assert "could not place 4 of 4 flights" in msg and "inside the region" in msg and "radius_m [2000.0, 3000.0]" in msg


@pytest.mark.parametrize(
    "key,value,expect",
    [
        ("radius_m", [0.0, 100.0], "must be > 0"),
        ("radius_m", [-5.0, 10.0], "must be > 0"),
        ("radius_m", [float("nan"), 10.0], "finite"),
        ("speed_mps", [0.0, 0.0], "must be > 0"),
        ("speed_mps", [5.0, float("nan")], "finite"),
        ("speed_mps", [8.0, 4.0], "above high"),
        ("tilt_deg", [0.0, 95.0], "below 90"),
        ("types", ["circle", "spiral"], "unknown type"),
    ],
)
def test_bad_trajectory_values_are_refused(key, value, expect):
    t = OmegaConf.create({key: value})
    with pytest.raises(ConfigError) as e:
        PlacementConfig.from_cfg(t)
    assert f"trajectory.{key}" in str(e.value) and expect in str(e.value)


def test_terrain_band_keeps_every_path_over_terrain_in_the_band(sim):
    """trajectory.terrain_elevation_m (e.g. the paper's valleys): the terrain under the whole
    placed path lies inside the band, and flights are still placed."""
    hf = sim["hf"]
    z = np.asarray(hf.z_m)
    lo, hi = float(np.percentile(z, 5)), float(np.percentile(z, 60))
    cfg = dataclasses.replace(CFG, terrain_elevation_m=(lo, hi), max_attempts=256)
    trajs, _ = place_flights(5, np.arange(6), hf, cfg)
    for i in range(6):
        tr = jax.tree_util.tree_map(lambda a: jnp.asarray(a[i]), trajs)
        t = jnp.linspace(0.0, 2 * np.pi / float(tr.omega_radps), 2000)
        p = np.asarray(jax.vmap(lambda s: position(tr, s))(t))
        ground = np.asarray(height_at(hf, jnp.asarray(p[:, 0]), jnp.asarray(p[:, 1])))
        assert ground.min() >= lo - 2.0 and ground.max() <= hi + 2.0  # 2000 points vs the 256 placed with


def test_distance_sets_each_flights_duration_to_cover_it():
    """trajectory.distance_m: the drawn path length is what the reference covers in the duration
    (arc length integrated densely), for circles and lemniscates alike."""
    from conftest import cfg

    from rfodg_jax.flights.parametric import Parametric, basis_from_normal
    from rfodg_jax.job.plan import flight_distances_m, flight_durations
    from rfodg_jax.job.settings import Settings

    s = Settings.from_cfg(cfg("trajectory.duration_s=null", "trajectory.distance_m=[3000,15000]"))
    ids = np.arange(4)
    d = flight_distances_m(s, ids)
    assert np.all((d >= 3000) & (d <= 15000)) and len(set(d)) == 4
    np.testing.assert_array_equal(d, flight_distances_m(s, ids))  # from (seed, flight_id) only
    n, v1, v2 = (np.asarray(v) for v in basis_from_normal(jnp.array([0.1, 0.0, 1.0]) / np.hypot(0.1, 1.0), 0.3))
    trajs = Parametric(
        kind=np.array([0, 1, 0, 1], np.int32),
        center_m=np.zeros((4, 3), np.float32),
        normal=np.tile(n, (4, 1)),
        v1=np.tile(v1, (4, 1)),
        v2=np.tile(v2, (4, 1)),
        radius_m=np.array([150.0, 200.0, 400.0, 120.0], np.float32),
        omega_radps=np.array([0.05, 0.03, 0.02, 0.06], np.float32),
    )
    T = flight_durations(s, trajs, d)
    for i in range(4):
        tr = jax.tree_util.tree_map(lambda a: jnp.asarray(a[i]), trajs)
        t = np.linspace(0.0, T[i], 20001)  # float32 time: denser sampling measures rounding jitter
        p = np.asarray(jax.vmap(lambda x: position(tr, x))(jnp.asarray(t)), np.float64)
        assert np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)) == pytest.approx(d[i], rel=2e-3)
    with pytest.raises(
        ConfigError, match=r"exactly one of trajectory\.duration_s, trajectory\.loops and trajectory\.distance_m"
    ):
        Settings.from_cfg(cfg("trajectory.distance_m=[3000,15000]"))
