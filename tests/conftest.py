"""Shared fixtures. Compiled JAX/MJX functions are shared per session: compilation is the cost."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("RFODG_SHARED_DATA", REPO.parent / "shared" / "data"))
TAIF_DEM = SHARED_DATA / "dem" / "taif1_srtm1_epsg4326.tif"
MISSIONS = SHARED_DATA / "missions"


@pytest.fixture(scope="session", autouse=True)
def _cache_dir(tmp_path_factory):
    """The default region is generated once per test session into a private cache, so tests
    exercise the generator and never touch the user's ~/.cache."""
    if "RFODG_TEST_CACHE_DIR" in os.environ:
        os.environ["RFODG_CACHE_DIR"] = os.environ["RFODG_TEST_CACHE_DIR"]
    else:
        os.environ["RFODG_CACHE_DIR"] = str(tmp_path_factory.mktemp("rfodg_cache"))
    yield


@pytest.fixture
def taif_dem():
    if not TAIF_DEM.exists():
        pytest.skip(f"real Taif SRTM DEM not found at {TAIF_DEM} (set RFODG_SHARED_DATA to the shared data folder)")
    return TAIF_DEM


def write_tif(path, data, crs="EPSG:4326", transform=None, nodata=None, dtype=None):
    """Write a small real GeoTIFF: data (H, W) or (bands, H, W)."""
    arr = np.asarray(data)
    if arr.ndim == 2:
        arr = arr[None]
    dtype = dtype or arr.dtype.name
    transform = transform or from_origin(40.0, 21.3, 1 / 3600, 1 / 3600)
    profile = dict(
        driver="GTiff",
        width=arr.shape[2],
        height=arr.shape[1],
        count=arr.shape[0],
        dtype=dtype,
        transform=transform,
        nodata=nodata,
    )
    if crs is not None:
        profile["crs"] = crs
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(arr.astype(dtype))
    return Path(path)


def hills(h, w, base=800.0, amp=120.0, seed=0):
    """Smooth synthetic hills (H, W) for small test DEMs."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(seed)
    z = np.full((h, w), base)
    for _ in range(6):
        cx, cy, s, a = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(4, 12), rng.uniform(-0.5, 1.0)
        z += amp * a * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    return z.astype(np.float32)


def rough_terrain(h, w, res_m, relief_m=400.0, beta=2.2, seed=0):
    """Realistic rough terrain (H, W) float32 m: a fractal (power-law spectrum ~ f^-beta, as DEMs of
    real relief have, beta ≈ 2–2.5) scaled to ``relief_m`` peak to peak, plus an escarpment, so slopes
    reach tens of degrees at ``res_m`` pixels."""
    rng = np.random.default_rng(seed)
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.rfftfreq(w)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    spec = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) * f ** (-beta / 2 - 0.5)
    spec[0, 0] = 0.0
    z = np.fft.irfft2(spec, s=(h, w))
    z = (z - z.min()) / np.ptp(z) * relief_m
    xx = np.arange(w)[None, :] * res_m
    z = z + 0.5 * relief_m / (1 + np.exp(-(xx - xx.mean()) / (8 * res_m)))  # an escarpment
    return (700.0 + z).astype(np.float32)


@pytest.fixture(scope="session")
def default_region():
    """(dem path, ortho path) of the embedded default region, generated once per session."""
    from rfodg_jax.terrain.default_region import ensure_default_region

    return ensure_default_region()


@pytest.fixture(scope="session")
def sim(tmp_path_factory):
    """A small hilly region (real GeoTIFF in UTM), its MJX model and controller, shared by the
    physics tests so the rollout compiles once."""
    from rfodg_jax.physics import controller
    from rfodg_jax.physics import vehicle as quadrotor
    from rfodg_jax.terrain import region as terrain

    d = tmp_path_factory.mktemp("sim_terrain")
    z = hills(80, 120, base=900.0, amp=150.0, seed=3)
    dem = write_tif(d / "hills_utm.tif", z, crs="EPSG:32637", transform=from_origin(500000.0, 2360000.0, 25.0, 25.0))
    region = terrain.load_region(dem)
    hf = region.heightfield()
    vp = quadrotor.QuadrotorParams()
    geo = quadrotor.HfieldGeometry.from_grid(
        np.asarray(hf.z_m), float(hf.x0_m), float(hf.y0_m), float(hf.dx_m), float(hf.dy_m)
    )
    mj, model = quadrotor.build_model(vp, geo, 0.005, False)
    cp = controller.make_params(vp, controller.ControllerConfig())
    return {
        "region": region,
        "hf": hf,
        "vehicle": vp,
        "geo": geo,
        "mj": mj,
        "model": model,
        "cp": cp,
        "dem": dem,
        "sensors": sensor_suite(),
    }


def sensor_config(**overrides):
    """The default sensor config (the sensors group's schema defaults) with dotted-key overrides."""

    from rfodg_jax.core import schema

    return schema.default("sensors", **overrides)


def sensor_suite(physics_rate_hz=200.0, row_rate_hz=200.0, **overrides):
    from rfodg_jax.sensors.suite import SuiteConfig

    return SuiteConfig.from_cfg(sensor_config(**overrides), physics_rate_hz, row_rate_hz)


def branches(fn, *args) -> int:
    """How many real branches (``lax.cond``) the traced ``fn(*args)`` takes, nested ones included;
    JAX's own per-platform choices (a cond with ``branches_platforms``, settled at lowering) are
    not counted. On a GPU each real branch copies its predicate to the host and waits for it."""
    import jax

    def count(jaxpr) -> int:
        n = 0
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "cond" and not eqn.params.get("branches_platforms"):
                n += 1
            for p in eqn.params.values():
                for sub in p if isinstance(p, (tuple, list)) else (p,):
                    inner = getattr(sub, "jaxpr", None)
                    if inner is not None:
                        n += count(getattr(inner, "jaxpr", inner))
        return n

    return count(jax.make_jaxpr(fn)(*args).jaxpr)


BATCH = 8
CHUNK = 400

# A tiny job: 6 flights of 3 s in shards of 4 (two shards), quiet.
TINY = [
    "trajectory.num_flights=6",
    "trajectory.duration_s=3",
    "output.flights_per_shard=4",
    "physics.batch_size=4",
    "physics.chunk_s=1",
    "output.progress=false",
    # The pipeline tests check paths, rows and files to decimetres and millimetres: they fly on the
    # truth, without the onboard estimator (its GPS-driven wander is metres; and its compile is the
    # suite's largest). The estimator in the job: tests/test_estimator.py, the Taif CLI test, the wheel.
    "estimator.enabled=false",
    "controller.feedback=truth",
    # the nominal vehicle: per-flight hardware costs compile time in every job; the frame dataset
    # (FRAMES) and tests/test_variability.py fly it
    "vehicle.variability.enabled=false",
]
# ... with frames, depth (at 2 mm, so the default heights fit 16 bits) and two appearance variations.
FRAMES = [
    *TINY,
    "render.depth=true",
    "render.depth_scale_m=0.002",
    "render.appearance.sun.enabled=true",
    "render.appearance.noise.enabled=true",
    "vehicle.variability.enabled=true",
]


def cfg(*overrides):
    """The job's Hydra config composed with overrides (real Hydra, the repository's conf/)."""
    from hydra import compose, initialize_config_dir

    from rfodg_jax.job.cli import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, default_region):
    """The TINY job's dataset (6 flights × 3 s with frames), generated once per session and shared
    by every module that reads a dataset (treat as read-only: copy it to change it)."""
    from rfodg_jax.job.generate import generate

    out = tmp_path_factory.mktemp("ds") / "tiny"
    generate(cfg(*TINY, f"output.dir={out}"))
    return out


@pytest.fixture(scope="session")
def rendered(tmp_path_factory, default_region):
    """A tiny dataset with frames and depth, generated once per session (treat as read-only)."""
    from rfodg_jax.job.generate import generate

    out = tmp_path_factory.mktemp("ds") / "frames"
    generate(cfg(*FRAMES, f"output.dir={out}"))
    return out


def run_flights(
    sim,
    trajs,
    seconds: float,
    terrain_contact=False,
    model=None,
    sensors=None,
    seed=0,
    wind_cfg=None,
    engine="mjx",
    feedback="truth",
    variability=None,
    estimator=None,
):
    """Fly a batch of BATCH trajectories for ``seconds`` at 200 Hz; returns rows as NumPy (T, B, ...).
    The controller flies on the truth, with no onboard filter, unless ``feedback="estimate"`` (the
    job's default), so the physics tests see the vehicle's dynamics, not the estimator's errors; the
    nominal vehicle unless
    ``variability`` (a VariabilityConfig) is given."""
    import jax
    import jax.numpy as jnp

    from rfodg_jax.estimation.ekf import EstimatorConfig
    from rfodg_jax.flights.placement import flight_keys
    from rfodg_jax.physics import rollout
    from rfodg_jax.physics.variability import VariabilityConfig
    from rfodg_jax.physics.wind import WindConfig

    model = sim["model"] if model is None else model
    sc = rollout.StepConfig(
        sensors=sim["sensors"] if sensors is None else sensors,
        collision_radius_m=sim["vehicle"].collision_radius_m,
        touch_tolerance_m=0.05 if terrain_contact else 0.0,
        engine=engine,
        terrain_contact=terrain_contact,
        wind=WindConfig() if wind_cfg is None else wind_cfg,
        aero=sim["vehicle"].aero_params(),
        feedback=feedback,
        variability=VariabilityConfig() if variability is None else variability,
        # the filter runs only where the controller flies on it (it is compiled and run per step)
        estimator=(
            EstimatorConfig.from_cfg({}, sim["sensors"] if sensors is None else sensors)
            if feedback == "estimate"
            else None
        )
        if estimator is None
        else estimator,
    )
    trajs = jax.tree_util.tree_map(jnp.asarray, trajs)
    states = rollout.init_flights(model, sim["cp"], sc, trajs, flight_keys(seed, np.arange(BATCH)))
    n = int(round(seconds * 200)) + 1
    out = []
    for r0 in range(0, n, CHUNK):
        states, rows = rollout.simulate_chunk(
            model, sim["hf"], sim["cp"], trajs, states, jnp.int32(r0), sc, n_rows=CHUNK
        )
        out.append(jax.tree_util.tree_map(np.asarray, rows))
    rows = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *out)
    return rows, jax.tree_util.tree_map(np.asarray, states)
