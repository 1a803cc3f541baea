"""Random, terrain-aware placement of parametric flights.

Each flight's parameters are drawn from the configured ranges with a key derived from
(seed, flight_id) only, so flight k is the same flight whatever the batch size or number of
flights: candidate i of a flight uses ``attempt_key(domain_key(flight_key, PLACEMENT), i)``
(:mod:`rfodg_jax.core.prng`). A flight draws ``max_attempts`` candidates at once and keeps the first that

* stays inside the region by ``margin_m`` along its whole path,
* keeps at least ``clearance_m`` (drawn per flight from its range) above the terrain everywhere
  on the path — the centre height c_z is solved for this, not guessed,
* has a mean height above terrain ≤ ``max_mean_agl_m`` (so the 120 m LiDAR mostly reaches ground),
* and asks no more than ``max_speed_mps`` / ``max_accel_mps2`` of the vehicle.

Flights that find no valid candidate are reported with the constraint that failed most, never
dropped silently.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core import prng
from rfodg_jax.core.config import nonneg_float, positive_float, positive_int, read_range
from rfodg_jax.core.errors import ConfigError, PlacementError
from rfodg_jax.core.heightfield import Heightfield, height_at, inside
from rfodg_jax.flights.parametric import KIND_IDS, Parametric, basis_from_normal, derivatives

PATH_SAMPLES = 256  # points per loop used to check clearance and bounds


@dataclasses.dataclass(frozen=True)
class PlacementConfig:
    """Ranges are [low, high] and drawn uniformly per flight. Units in the names."""

    types: tuple = ("circle", "lemniscate")
    radius_m: tuple = (40.0, 150.0)
    speed_mps: tuple = (3.0, 6.0)  # r·ω
    tilt_deg: tuple = (0.0, 15.0)  # angle of n from vertical
    heading_deg: tuple = (0.0, 360.0)  # turn of v1 about n
    clearance_m: tuple = (40.0, 70.0)  # minimum height above terrain along the path
    margin_m: float = 100.0
    max_mean_agl_m: float = 110.0
    max_speed_mps: float = 12.0
    max_accel_mps2: float = 4.0
    max_attempts: int = 64
    terrain_elevation_m: tuple = (-1e9, 1e9)  # the terrain under the whole path stays in this band (m AMSL)

    @classmethod
    def from_cfg(cls, t) -> PlacementConfig:
        def rng(name, lo_ok, strict=True):
            return read_range(t, name, getattr(cls, name), "trajectory", lo_ok, strict)

        types = t.get("types", cls.types)
        types = (types,) if isinstance(types, str) else types
        if not hasattr(types, "__iter__"):
            raise ConfigError(f"trajectory.types must be a list of flight types from {sorted(KIND_IDS)}, got {types!r}")
        types = tuple(types)
        for k in types:
            if k not in KIND_IDS:
                raise ConfigError(f"trajectory.types: unknown type {k!r}; choose from {sorted(KIND_IDS)}")
        if not types:
            raise ConfigError("trajectory.types is empty")
        radius, speed, tilt = rng("radius_m", 0.0), rng("speed_mps", 0.0), rng("tilt_deg", 0.0, strict=False)
        if tilt[1] >= 90.0:
            raise ConfigError(f"trajectory.tilt_deg must stay below 90°, got {list(tilt)}")
        cfg = cls(
            types=types,
            radius_m=radius,
            speed_mps=speed,
            tilt_deg=tilt,
            heading_deg=rng("heading_deg", -1e9),
            clearance_m=rng("clearance_m", 0.0, strict=False),
            margin_m=nonneg_float(t.get("margin_m", cls.margin_m), "trajectory.margin_m"),
            max_mean_agl_m=positive_float(t.get("max_mean_agl_m", cls.max_mean_agl_m), "trajectory.max_mean_agl_m"),
            max_speed_mps=positive_float(t.get("max_speed_mps", cls.max_speed_mps), "trajectory.max_speed_mps"),
            max_accel_mps2=positive_float(t.get("max_accel_mps2", cls.max_accel_mps2), "trajectory.max_accel_mps2"),
            max_attempts=positive_int(t.get("max_attempts", cls.max_attempts), "trajectory.max_attempts"),
            terrain_elevation_m=cls.terrain_elevation_m
            if t.get("terrain_elevation_m") is None
            else read_range(t, "terrain_elevation_m", None, "trajectory"),
        )
        return cfg


def _uniform(key, lohi):
    return jax.random.uniform(key, (), jnp.float32, lohi[0], lohi[1])


def sample_candidate(key, hf: Heightfield, cfg: PlacementConfig):
    """One candidate flight and its constraint checks (pure; vmap over keys)."""
    ks = jax.random.split(key, 9)
    kinds = jnp.array([KIND_IDS[k] for k in cfg.types], jnp.int32)
    kind = kinds[jax.random.randint(ks[0], (), 0, len(cfg.types))]
    r = _uniform(ks[1], cfg.radius_m)
    speed = _uniform(ks[2], cfg.speed_mps)
    omega = speed / r
    tilt = jnp.deg2rad(_uniform(ks[3], cfg.tilt_deg))
    tilt_az = jax.random.uniform(ks[4], (), jnp.float32, 0.0, 2 * jnp.pi)
    heading = jnp.deg2rad(_uniform(ks[5], cfg.heading_deg))
    clearance = _uniform(ks[6], cfg.clearance_m)
    n = jnp.array([jnp.sin(tilt) * jnp.cos(tilt_az), jnp.sin(tilt) * jnp.sin(tilt_az), jnp.cos(tilt)])
    n, v1, v2 = basis_from_normal(n, heading)

    x0, y0, x1, y1 = _node_bounds(hf)
    cx = x0 + (x1 - x0) * jax.random.uniform(ks[7], ())
    cy = y0 + (y1 - y0) * jax.random.uniform(ks[8], ())
    traj = Parametric(kind, jnp.array([cx, cy, 0.0]), n, v1, v2, r, omega)

    t = jnp.linspace(0.0, 2 * jnp.pi / omega, PATH_SAMPLES, endpoint=False)
    p, v, a, _ = jax.vmap(lambda s: derivatives(traj, s))(t)
    ground = height_at(hf, p[:, 0], p[:, 1])
    cz = jnp.max(ground - p[:, 2]) + clearance  # lowest c_z keeping the clearance everywhere
    agl = p[:, 2] + cz - ground
    checks = {
        "inside the region with margin": jnp.all(inside(hf, p[:, 0], p[:, 1], cfg.margin_m)),
        "mean height above terrain within max_mean_agl_m": jnp.mean(agl) <= cfg.max_mean_agl_m,
        "speed within max_speed_mps": jnp.max(jnp.linalg.norm(v, axis=-1)) <= cfg.max_speed_mps,
        "acceleration within max_accel_mps2": jnp.max(jnp.linalg.norm(a, axis=-1)) <= cfg.max_accel_mps2,
        "terrain under the path within terrain_elevation_m": jnp.all(
            (ground >= cfg.terrain_elevation_m[0]) & (ground <= cfg.terrain_elevation_m[1])
        ),
    }
    traj = dataclasses.replace(traj, center_m=jnp.array([cx, cy, cz]))
    return (
        traj,
        checks,
        {
            "clearance_m": clearance,
            "tilt_rad": tilt,
            "heading_rad": heading,
            "speed_mps": speed,
            "min_agl_m": jnp.min(agl),
            "mean_agl_m": jnp.mean(agl),
        },
    )


def _node_bounds(hf):
    ny, nx = hf.z_m.shape
    return hf.x0_m, hf.y0_m, hf.x0_m + (nx - 1) * hf.dx_m, hf.y0_m + (ny - 1) * hf.dy_m


def _place_one(flight_key, hf, cfg):
    # Candidates below their own sub-domain: never split the flight key (split(k, n)[i] == fold_in(k, i),
    # so candidate i would be the key of domain i).
    keys = prng.attempt_keys(prng.domain_key(flight_key, prng.PLACEMENT), cfg.max_attempts)
    trajs, checks, info = jax.vmap(lambda k: sample_candidate(k, hf, cfg))(keys)
    ok = jnp.all(jnp.stack(list(checks.values())), axis=0)
    best = jnp.argmax(ok)  # first valid candidate
    pick = lambda x: x[best]
    return jax.tree_util.tree_map(pick, trajs), jnp.any(ok), checks, jax.tree_util.tree_map(pick, info)


flight_key = prng.flight_key  # the PRNG key of one flight: fold_in(PRNGKey(seed), flight_id)


def flight_keys(seed: int, flight_ids) -> jnp.ndarray:
    """(n, 2) PRNG keys of the flights, as :func:`~rfodg_jax.core.prng.flight_key` (seed checked)."""
    seed = prng.check_seed(seed)
    return jax.vmap(lambda f: flight_key(seed, f))(jnp.asarray(np.asarray(flight_ids), jnp.uint32))


@functools.lru_cache(maxsize=8)
def _placer(cfg: PlacementConfig):
    """The jitted batch placer for one config (compiled once per config and terrain shape)."""
    return jax.jit(jax.vmap(lambda seed, fid, hf: _place_one(flight_key(seed, fid), hf, cfg), in_axes=(None, 0, None)))


def place_flights(seed: int, flight_ids, hf: Heightfield, cfg: PlacementConfig, chunk: int = 1024):
    """Place flights; returns (Parametric batch as NumPy, info dict of NumPy arrays).

    Raises PlacementError naming how many flights failed and the constraint that failed most."""
    seed = prng.check_seed(seed)
    flight_ids = np.asarray(flight_ids, np.int64)
    fn = _placer(cfg)
    outs = []
    for s in range(0, len(flight_ids), chunk):
        ids = flight_ids[s : s + chunk]
        pad = chunk - len(ids) if len(flight_ids) > chunk else 0
        res = fn(jnp.uint32(seed), jnp.asarray(np.concatenate([ids, np.repeat(ids[-1:], pad)]), jnp.uint32), hf)
        outs.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[: len(ids)], res))
    trajs, ok, checks, info = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)
    if not ok.all():
        failed = np.flatnonzero(~ok)
        rates = {name: float(1.0 - c[failed].mean()) for name, c in checks.items()}
        worst = max(rates, key=rates.get)
        x0, y0, x1, y1 = (float(v) for v in _node_bounds(hf))
        raise PlacementError(
            f"could not place {len(failed)} of {len(flight_ids)} flights (e.g. flight {int(flight_ids[failed[0]])}) "
            f"in {cfg.max_attempts} attempts each: '{worst}' failed in {rates[worst]:.0%} of their attempts "
            f"(all failure rates: {', '.join(f'{k}: {v:.0%}' for k, v in rates.items())}). "
            f"Region is {x1 - x0:.0f} × {y1 - y0:.0f} m with margin {cfg.margin_m:.0f} m; requested radius_m "
            f"{list(cfg.radius_m)}, speed_mps {list(cfg.speed_mps)}, clearance_m {list(cfg.clearance_m)}. "
            "Reduce the radius or margin, relax the limits, or raise trajectory.max_attempts."
        )
    return trajs, info
