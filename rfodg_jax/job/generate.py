"""The generation job, end to end: config → terrain → placed flights → batched simulation →
Parquet shards + region files + manifest. This is the I/O edge; the JAX core it calls is pure.

Order matters for "bad input loses nothing": every check that can fail on the user's input (config
values, terrain files, placement, the output folder) runs before the first byte is written.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from rfodg_jax.physics import controller as ctl
from rfodg_jax.dataset import manifest as mf
from rfodg_jax.terrain import default_region
from rfodg_jax.flights import placement
from rfodg_jax.physics import vehicle as quadrotor
from rfodg_jax.physics.engines import rigid_body
from rfodg_jax.physics import rollout
from rfodg_jax.core import sharding
from rfodg_jax.terrain import region as terrain
from rfodg_jax.core.config import read_range
from rfodg_jax.core.errors import ConfigError, OutputError
from rfodg_jax.flights.missions.plan import MissionConfig, plan_flights
from rfodg_jax.physics.wind import WindConfig
from rfodg_jax.physics import wind as wind_mod
from rfodg_jax.job.overview import draw_overview
from rfodg_jax.sensors import suite
from rfodg_jax.sensors.camera import frame_rows, image_names
from rfodg_jax.render import frames as frames_io
from rfodg_jax.render import raymarch, stage, texture
from rfodg_jax.flights.parametric import phase_for_length, position
from rfodg_jax.dataset.shards import BatchSpool, sha256_of, write_json_atomic, write_shard

log = logging.getLogger("rfodg_jax")

# How the rollout's row fields (T, B[, k]) become spool columns (T, B): one table, so a column is
# added in one place. A vector field lists one column per component; all are float32 unless said.
_ROW_FIELDS = [
    ("pos_m", ("tx", "ty", "tz"), np.float32),
    ("vel_mps", ("vel_x", "vel_y", "vel_z"), np.float32),
    ("rpy_rad", ("orientation_x", "orientation_y", "orientation_z"), np.float32),
    ("quat_wxyz", ("qw", "qx", "qy", "qz"), np.float32),
    ("omega_radps", ("gt_angular_vel_x", "gt_angular_vel_y", "gt_angular_vel_z"), np.float32),
    ("terrain_m", ("terrain_elevation",), np.float32),
    ("crashed", ("crashed",), np.bool_),
    ("gt_specific_force_mps2", ("gt_linear_acc_x", "gt_linear_acc_y", "gt_linear_acc_z"), np.float32),
    ("imu_meas", ("linear_acc_x", "linear_acc_y", "linear_acc_z", "angular_vel_x", "angular_vel_y", "angular_vel_z"),
     np.float32),
    ("baro_meas", ("baro_pressure", "AMSL"), np.float32),
    ("lidar_meas", ("lidar_range",), np.float32),
    ("gps_meas", ("gps_x", "gps_y", "gps_altitude"), np.float32),
    ("wind_mps", ("wind_x", "wind_y", "wind_z"), np.float32),
    # internal: become other columns on the host
    ("ref_pos_m", ("ref_x", "ref_y", "ref_z"), np.float32),  # → tracking error in the manifest
    *((f"{n}_k", (f"{n}_k",), np.int32) for n in ("imu", "gps", "baro", "lidar")),  # → *_stamp
]
_SPOOL = {name: dt for _, names, dt in _ROW_FIELDS for name in names}
# gps_x / gps_y → latitude / longitude (float64, pyproj)
_INTERNAL = {"ref_x", "ref_y", "ref_z", "gps_x", "gps_y", "imu_k", "gps_k", "baro_k", "lidar_k"}


ENGINES = ("mjx", "rigid_body")  # physics.engine


def rows_to_columns(rows: dict, to_host: bool = True) -> dict:
    """Rollout rows {name: (T, B[, k])} → columns {name: (T, B)}: NumPy on the host (the spool's),
    or, with ``to_host=False``, views of the device arrays (the in-memory stream's)."""
    out = {}
    for key, names, _ in _ROW_FIELDS:
        arr = np.asarray(rows[key]) if to_host else rows[key]
        if len(names) == 1 and arr.ndim == 2:
            out[names[0]] = arr
        else:
            for j, n in enumerate(names):
                out[n] = arr[..., j]
    return out


@dataclasses.dataclass(frozen=True)
class Settings:
    """The validated, typed view of the Hydra config that the job needs."""

    seed: int
    num_flights: int
    first_flight_id: int
    duration_s: float | None
    loops: float | None
    distance_m: tuple | None  # [low, high] path length per flight, drawn per flight (parametric flights)
    placement: placement.PlacementConfig | None  # parametric flights
    mission: MissionConfig | None  # trajectory=mission
    vehicle: quadrotor.QuadrotorParams
    controller: ctl.ControllerConfig
    physics_rate_hz: float
    row_rate_hz: float
    terrain_contact: bool
    touch_tolerance_m: float
    batch_size: int
    chunk_rows: int
    flights_per_shard: int
    out_dir: Path
    overwrite: bool
    progress: bool
    compression: str
    shard_workers: int
    sensors: suite.SuiteConfig
    render: raymarch.RenderConfig
    vmap_frames: int | None
    wind: WindConfig
    shard: bool = True  # spread each batch over all local devices (physics.shard)
    engine: str = "mjx"  # physics.engine: "mjx" or "rigid_body" (rfodg_jax.physics.engines.rigid_body)

    @property
    def rendering(self) -> bool:
        return self.render.enabled and self.sensors.camera.enabled

    @property
    def substeps(self) -> int:
        return int(round(self.physics_rate_hz / self.row_rate_hz))

    @classmethod
    def from_cfg(cls, cfg: DictConfig) -> "Settings":
        t, ph, out = cfg.trajectory, cfg.physics, cfg.output

        def pos_int(v, name):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
            return v

        def pos_float(v, name, allow_none=False):
            if v is None and allow_none:
                return None
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"{name} must be a number, got {v!r}") from None
            if not (math.isfinite(f) and f > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {v!r}")
            return f

        duration = pos_float(t.get("duration_s"), "trajectory.duration_s", allow_none=True)
        loops = pos_float(t.get("loops"), "trajectory.loops", allow_none=True)
        distance = None if t.get("distance_m") is None else read_range(t, "distance_m", None, "trajectory", low=0.0)
        is_mission = t.get("name") == "mission"
        if is_mission:
            if loops is not None or distance is not None:
                raise ConfigError("trajectory.loops and trajectory.distance_m have no meaning for a mission; use "
                                  "trajectory.duration_s to cut it")
        elif sum(v is not None for v in (duration, loops, distance)) != 1:
            raise ConfigError("set exactly one of trajectory.duration_s, trajectory.loops and trajectory.distance_m "
                              "(the others to null)")
        rate = pos_float(ph.rate_hz, "physics.rate_hz")
        row_rate = pos_float(out.row_rate_hz, "output.row_rate_hz")
        sub = rate / row_rate
        if abs(sub - round(sub)) > 1e-9 or round(sub) < 1:
            raise ConfigError(f"physics.rate_hz ({rate}) must be an integer multiple of output.row_rate_hz ({row_rate})")
        fps = pos_int(out.flights_per_shard, "output.flights_per_shard")
        bs = pos_int(ph.batch_size, "physics.batch_size")
        bs = max(fps, bs // fps * fps)  # whole shards per batch
        chunk_rows = max(1, int(round(pos_float(ph.chunk_s, "physics.chunk_s") * row_rate)))
        first = t.get("first_flight_id", 0)
        if not isinstance(first, int) or first < 0:
            raise ConfigError(f"trajectory.first_flight_id must be an integer ≥ 0, got {first!r}")
        touch_tol = ph.get("touch_tolerance_m")
        if touch_tol is None:
            # With MJX contact the sphere rests on MuJoCo's triangulated surface, which can sit a few
            # cm off the bilinear h(x, y) inside a cell; the height query needs that much slack.
            touch_tol = 0.05 if bool(ph.terrain_contact) else 0.0
        touch_tol = float(touch_tol)
        if not (math.isfinite(touch_tol) and touch_tol >= 0):
            raise ConfigError(f"physics.touch_tolerance_m must be ≥ 0, got {touch_tol}")
        shard_workers = out.get("shard_workers", 0)
        shard_workers = (pos_int(shard_workers, "output.shard_workers") if shard_workers
                         else max(1, min(8, (os.cpu_count() or 1) // 4)))
        engine = str(ph.get("engine", "mjx"))
        if engine not in ENGINES:
            raise ConfigError(f"physics.engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        if engine == "rigid_body" and bool(ph.terrain_contact):
            raise ConfigError("physics.engine=rigid_body has no terrain contact (it is MJX's); set "
                              "physics.terrain_contact=false (the height-query crash check) or physics.engine=mjx")
        seed = cfg.seed
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ConfigError(f"seed must be an integer, got {seed!r}")
        if out.dir is None or str(out.dir).strip() == "":
            raise ConfigError("output.dir must name a folder")
        rc = cfg.get("render")
        vmap_frames = rc.get("vmap_frames") if rc is not None else None
        if vmap_frames is not None:
            vmap_frames = pos_int(vmap_frames, "render.vmap_frames")
        return cls(
            seed=seed, num_flights=pos_int(t.num_flights, "trajectory.num_flights"), first_flight_id=first,
            duration_s=duration, loops=loops, distance_m=distance,
            placement=None if is_mission else placement.PlacementConfig.from_cfg(t),
            mission=MissionConfig.from_cfg(cfg.get("mission")) if is_mission else None,
            vehicle=quadrotor.QuadrotorParams.from_cfg(cfg.vehicle), controller=ctl.ControllerConfig.from_cfg(cfg.controller),
            physics_rate_hz=rate, row_rate_hz=row_rate, terrain_contact=bool(ph.terrain_contact),
            touch_tolerance_m=touch_tol, batch_size=bs, chunk_rows=chunk_rows,
            flights_per_shard=fps, out_dir=Path(str(out.dir)).expanduser().resolve(), overwrite=bool(out.overwrite),
            progress=bool(out.get("progress", True)), compression=str(out.compression),
            shard_workers=shard_workers,
            sensors=suite.SuiteConfig.from_cfg(cfg.sensors, rate, row_rate),
            render=raymarch.RenderConfig.from_cfg(rc), vmap_frames=vmap_frames,
            wind=WindConfig.from_cfg((cfg.get("environment") or {}).get("wind")),
            shard=bool(ph.get("shard", True)), engine=engine,
        )


# ----------------------------------------------------------------------------------------------
# Output folder


def inspect_output(out: Path, fp: str, overwrite: bool) -> tuple[dict, bool]:
    """Check ``out`` before any work, writing nothing.

    Returns ({shard path: record} of shards an earlier run with the same fingerprint completed and
    that still check out, whether the old dataset there must be replaced)."""
    p = out
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise OutputError(f"output.dir {out}: {p} exists and is not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"output.dir {out}: no permission to write in {p}")
    if p != out:
        return {}, False
    man_path = out / "manifest.json"
    if not man_path.exists():
        stray = [q.name for q in out.iterdir() if not q.name.startswith(".")]
        if stray and not overwrite:
            raise OutputError(f"output.dir {out} is not empty and holds no rfodg dataset ({', '.join(stray[:5])}); "
                              "choose a new folder or set output.overwrite=true")
        return {}, False
    try:
        old = json.loads(man_path.read_text())
    except (OSError, ValueError) as e:
        raise OutputError(f"{man_path} is unreadable ({e}); remove it or set output.overwrite=true") from None
    if old.get("fingerprint") != fp:
        if not overwrite:
            raise OutputError(f"output.dir {out} holds a dataset made with a different config or engine version; "
                              "choose another output.dir or set output.overwrite=true to replace it")
        return {}, True
    done = {}
    for rec in old.get("shards", []):
        q = out / rec["path"]
        if q.exists() and sha256_of(q) == rec["sha256"] and _frames_present(out, q):
            done[rec["path"]] = rec
    if old.get("complete") and len(done) == len(old.get("shards", [])) and all(
            (out / old["region"][k]).exists() for k in ("dem", "ortho", "overview")):
        raise _AlreadyComplete()
    return done, False


def _frames_present(out: Path, shard: Path) -> bool:
    """Every frame a shard names is on disk (the journal lists a shard only once its frames are)."""
    names = [n for n in pq.read_schema(shard).names if n in ("image_name", "depth_name")]
    table = pq.read_table(shard, columns=names)
    return all((out / f).exists() for n in names for f in table.column(n).drop_null().to_pylist())


class _AlreadyComplete(Exception):
    """The dataset in output.dir is complete, every shard checks out: nothing to do."""


def claim_output(out: Path, replace: bool) -> None:
    """Create ``out`` (or clear the dataset being replaced in it) once all checks have passed."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".rfodg-write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"output.dir {out} cannot be written: {e.strerror or e}") from None
    if replace:  # only what a dataset consists of: never a blanket delete of the user's folder
        (out / "manifest.json").unlink(missing_ok=True)
        for name in ("shards", "region", "data_recordings"):
            shutil.rmtree(out / name, ignore_errors=True)
    (out / "shards").mkdir(exist_ok=True)


# ----------------------------------------------------------------------------------------------
# The job


def load_terrain(cfg: DictConfig) -> terrain.Region:
    tc = cfg.terrain
    dem, ortho = tc.get("dem"), tc.get("ortho")
    if dem is None:
        if ortho is not None:
            raise ConfigError("terrain.ortho is set but terrain.dem is not; give the DEM the orthophoto belongs to")
        dem, ortho = default_region.ensure_default_region(tc.get("cache_dir"))
    return terrain.load_region(dem, ortho, resolution_m=tc.get("resolution_m"),
                               ortho_resolution_m=float(tc.get("ortho_resolution_m", 1.0)),
                               relief_resolution_m=tc.get("relief_resolution_m"))


def flight_distances_m(s: Settings, ids) -> np.ndarray | None:
    """Each flight's planned path length, drawn uniformly in trajectory.distance_m from (seed, flight_id)."""
    if s.distance_m is None:
        return None
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 0xD157))(placement.flight_keys(s.seed, ids))
    u = np.asarray(jax.vmap(jax.random.uniform)(keys), np.float64)
    lo, hi = s.distance_m
    return lo + u * (hi - lo)


def flight_durations(s: Settings, trajs, distances_m=None) -> np.ndarray:
    """Seconds per flight: trajectory.duration_s, or whole loops (2π/ω each), or the time the
    reference takes to cover the flight's drawn distance along its path."""
    if s.duration_s is not None:
        return np.full(len(trajs.radius_m), s.duration_s)
    omega = np.asarray(trajs.omega_radps, np.float64)
    if distances_m is not None:
        r = np.asarray(trajs.radius_m, np.float64)
        phase = [phase_for_length(k, d / ri) for k, d, ri in zip(np.asarray(trajs.kind), distances_m, r)]
        return np.asarray(phase) / omega
    return s.loops * 2 * np.pi / omega


@dataclasses.dataclass
class JobPlan:
    """What the job flies, before anything is simulated: the terrain and every flight's reference."""

    region: terrain.Region
    hf: object  # Heightfield
    ids: np.ndarray  # (n,) int64 flight ids
    trajs: object  # Parametric or WaypointPath batch (NumPy)
    info: dict  # placement / mission numbers (mean_agl_m, min_agl_m, ...)
    durations: np.ndarray  # (n,) s
    records: list  # manifest flight records
    mission_block: dict | None
    n_rows: np.ndarray  # (n,) rows per flight


def plan_job(s: Settings, cfg: DictConfig) -> JobPlan:
    """Load the terrain and place (or plan) every flight of the job."""
    region = load_terrain(cfg)
    hf = region.heightfield()
    g = region.grid
    log.info("terrain: %s → world grid %d × %d px at %.1f m (%.0f × %.0f m), %.0f-%.0f m AMSL, %d nodata filled; ortho %s",
             region.source_dem, g.nx, g.ny, g.res_m, g.nx * g.res_m, g.ny * g.res_m, region.dem_m.min(),
             region.dem_m.max(), region.nodata_filled, region.source_ortho or "shaded relief")
    ids = s.first_flight_id + np.arange(s.num_flights, dtype=np.int64)
    mission_block = None
    if s.mission is not None:
        trajs, info, durations, records, mission_block = plan_flights(s.mission, region, s.seed, ids)
        if s.duration_s is not None:
            durations = np.minimum(durations, s.duration_s)
        for w in mission_block["warnings"]:
            log.warning("%s", w)
        low = int((info["min_agl_m"] < 0).sum())
        if low:
            log.warning("%d of %d mission flights dip below the terrain along their reference (lowest %.1f m above "
                        "it): they will crash; raise their altitudes or use terrain-relative ones", low, len(ids),
                        float(info["min_agl_m"].min()))
        log.info("mission %s: %d flight(s) of %.0f-%.0f s", mission_block["file"], len(ids), durations.min(), durations.max())
    else:
        trajs, info = placement.place_flights(s.seed, ids, hf, s.placement)
        distances = flight_distances_m(s, ids)
        durations = flight_durations(s, trajs, distances)
        records = [mf.flight_record(i, ids[i], s.seed, trajs, info, durations[i]) for i in range(len(ids))]
        if distances is not None:
            for r, d in zip(records, distances):
                r["planned_distance_m"] = float(d)
        log.info("placed %d flights (seed %d): radius %.0f-%.0f m, mean height above terrain %.0f m",
                 s.num_flights, s.seed, trajs.radius_m.min(), trajs.radius_m.max(), float(np.mean(info["mean_agl_m"])))
    n_rows = np.floor(durations * s.row_rate_hz + 1e-6).astype(np.int64) + 1

    return JobPlan(region, hf, ids, trajs, info, durations, records, mission_block, n_rows)


def physics_of(s: Settings, hf):
    """(physics model, controller parameters) for the job's vehicle: the MJX model over the
    heightfield, or the closed-form rigid body of the same MJCF (physics.engine=rigid_body)."""
    if s.engine == "rigid_body":
        return rigid_body.build_model(s.vehicle, 1.0 / s.physics_rate_hz), ctl.make_params(s.vehicle, s.controller)
    geo = quadrotor.HfieldGeometry.from_grid(np.asarray(hf.z_m), float(hf.x0_m), float(hf.y0_m),
                                             float(hf.dx_m), float(hf.dy_m))
    _, model = quadrotor.build_model(s.vehicle, geo, 1.0 / s.physics_rate_hz, s.terrain_contact)
    return model, ctl.make_params(s.vehicle, s.controller)


def batch_slice(b0: int, b1: int, B_dev: int) -> np.ndarray:
    """Indices of batch [b0, b1) padded to the compiled batch size by repeating its last flight."""
    return np.r_[b0:b1, np.full(B_dev - (b1 - b0), b1 - 1)]


def batch_chunks(s: Settings, model, hf, cp, trajs, flight_keys, b0: int, b1: int, B_dev: int, T: int, mesh=None):
    """Simulate flights [b0, b1) (padded to B_dev, split over the mesh) for T rows; yields
    (row0, valid rows, rows {name: (chunk rows, B_dev, ...)} on the device, states after the chunk).
    Chunk k+1 is dispatched before chunk k is yielded, so the device works while the caller copies."""
    sl = batch_slice(b0, b1, B_dev)
    batch_trajs = sharding.shard_flights(jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[sl]), trajs), mesh)
    batch_keys = sharding.shard_flights(jnp.asarray(flight_keys)[sl], mesh)
    states = rollout.init_flights(model, cp, s.sensors, batch_trajs, batch_keys, wind_cfg=s.wind)

    def dispatch(states, r0):
        return rollout.simulate_chunk(
            model, hf, cp, batch_trajs, states, jnp.int32(r0), n_rows=s.chunk_rows, substeps=s.substeps,
            terrain_contact=s.terrain_contact, sensors_cfg=s.sensors, wind_cfg=s.wind,
            collision_radius_m=s.vehicle.collision_radius_m, touch_tolerance_m=s.touch_tolerance_m)

    starts = list(range(0, T, s.chunk_rows))
    nxt = dispatch(states, starts[0])
    for k, r0 in enumerate(starts):
        states, rows = nxt
        if k + 1 < len(starts):
            nxt = dispatch(states, starts[k + 1])
        yield r0, min(s.chunk_rows, T - r0), rows, states


def generate(cfg: DictConfig, sweep: dict | None = None) -> Path:
    """Run the job for a composed Hydra config; returns the dataset folder. ``sweep``: the job's
    record in a Hydra multirun (:mod:`rfodg_jax.job.sweep`), stored in the manifest."""
    t_start = time.time()
    s = Settings.from_cfg(cfg)
    cfg_dict = OmegaConf.to_container(cfg, resolve=True)
    fp_input = cfg_dict
    if s.mission is not None:
        # the plans' content, not just their paths, makes the dataset: an edited plan is a new dataset
        files = [Path(f).expanduser() for f in s.mission.files]
        fp_input = {**cfg_dict, "mission_sha256": [sha256_of(f) if f.is_file() else None for f in files]}
    fp = mf.fingerprint(fp_input)
    try:
        done, replace = inspect_output(s.out_dir, fp, s.overwrite)
    except _AlreadyComplete:
        log.info("%s already holds this dataset, complete and checked (sha256): nothing to do", s.out_dir)
        return s.out_dir

    job = plan_job(s, cfg)
    region, hf, ids, trajs, info, durations = job.region, job.hf, job.ids, job.trajs, job.info, job.durations
    records, mission_block, n_rows = job.records, job.mission_block, job.n_rows
    flight_keys = placement.flight_keys(s.seed, ids)
    looks_rec, looks = stage.draw_appearances(s.render.appearance, flight_keys)

    claim_output(s.out_dir, replace)
    out = s.out_dir
    tmp_root = out / f".tmp-{os.getpid()}"

    region_files = terrain.REGION_FILES
    sensors_manifest, tf = s.sensors.manifest(s.row_rate_hz)
    sensors_manifest["camera"]["frames_rendered"] = s.rendering
    if s.rendering and s.render.depth and float(np.max(info["mean_agl_m"])) > 0.8 * s.render.depth_limit_m:
        log.warning("depth PNGs hold at most %.3f m at render.depth_scale_m=%g; flights here are up to %.0f m above "
                    "the terrain, so deeper pixels are written as 0 (no measurement); raise render.depth_scale_m "
                    "(e.g. 0.002 for 131 m) to keep them", s.render.depth_limit_m, s.render.depth_scale_m,
                    float(np.max(info["mean_agl_m"])))
    manifest = {
        "format_version": mf.FORMAT_VERSION, "complete": False, "fingerprint": fp, "engine": mf.engine_info(),
        "config": cfg_dict, "seed": s.seed,
        "world_frame": region.frame.to_dict(),
        "region": {
            **region_files, "overview": "region/overview.png",
            "bounds_world": list(region.grid.bounds_m), "bounds_wgs84": region.bounds_wgs84(),
            "resolution_m": region.grid.res_m, "ortho_resolution_m": region.ortho_grid.res_m,
            "size_px": [region.grid.nx, region.grid.ny],
            "elevation_range_m": [float(region.dem_m.min()), float(region.dem_m.max())],
            "source_dem": region.source_dem, "source_ortho": region.source_ortho,
            "ortho_is_shaded_relief": region.source_ortho is None, "ortho_coverage": region.ortho_coverage,
            "nodata_filled": region.nodata_filled,
        },
        "environment": {"wind": s.wind.manifest()},
        "physics": {
            "engine": "mujoco-mjx" if s.engine == "mjx" else "rigid_body (closed-form MuJoCo dynamics of the vehicle MJCF)",
            "rate_hz": s.physics_rate_hz, "integrator": "Euler",
            "terrain_contact": s.terrain_contact,
            "crash_check": "MJX sphere-heightfield contact" if s.terrain_contact else "height query h(x, y) under the collision sphere",
            "vehicle": dataclasses.asdict(s.vehicle), "controller": dataclasses.asdict(s.controller),
        },
        "rows": {"rate_hz": s.row_rate_hz, "sorted_by": ["flight_id", "timestamp"]},
        "sensors": sensors_manifest, "tf": tf,
        "render": {**s.render.manifest(), "enabled": s.rendering},
        "flights": [{"flight_id": int(ids[i]), **{k: v for k, v in records[i].items() if k != "flight_id"},
                     "duration": float(durations[i])} for i in range(len(ids))],
        "shards": [],
    }
    if mission_block is not None:
        manifest["mission"] = mission_block
    if sweep is not None:
        manifest["sweep"] = sweep
    if s.render.appearance.any:
        for f, rec in zip(manifest["flights"], looks_rec):
            f["appearance"] = rec
    if s.wind.enabled:  # each flight's drawn wind (the same draw init_flight makes)
        winds = jax.tree_util.tree_map(np.asarray, rollout.draw_winds(s.wind, flight_keys))
        for j, f in enumerate(manifest["flights"]):
            f["wind"] = wind_mod.record(jax.tree_util.tree_map(lambda x: x[j], winds), float(durations[j]))
    # The journal first: a run killed from here on leaves a folder that a rerun can take up.
    write_json_atomic(out / "manifest.json", manifest)
    terrain.write_region(region, out / "region")

    model, cp = physics_of(s, hf)
    # One batch spreads over every local device (flights split, terrain and model replicated);
    # the compiled batch is padded to a multiple of the device count.
    mesh = sharding.flight_mesh() if s.shard else None
    render_stage = writer = None
    if s.rendering:
        planned = int(sum(len(frame_rows(s.sensors.camera, int(n))) for n in n_rows))
        # Device memory goes with pixels: the default is 64 (CPU) or 1024 (GPU) frames of
        # 320×240 per call, fewer for larger images (1024 frames of 640×480 do not fit an 80 GB GPU).
        px = s.sensors.camera.width * s.sensors.camera.height
        cap = s.render.batch_frames or max(1, (64 if jax.default_backend() == "cpu" else 1024) * 320 * 240 // px)
        chunk = max(1, min(cap, 1 << max(planned - 1, 0).bit_length()))  # few compiled shapes
        vmap_frames = s.vmap_frames or (1 if jax.default_backend() == "cpu" else chunk)
        fbar = tqdm(total=planned, unit="frame", desc="frames", disable=not s.progress, dynamic_ncols=True, position=1)
        writer = frames_io.FrameWriter(out, s.render.png_workers, s.render.png_compression, max_pending=2 * chunk,
                                       on_done=fbar.update)
        scene = raymarch.make_scene(hf, texture.texture_of(region))
        render_stage = stage.RenderStage(s.render, s.sensors.camera, scene, raymarch.camera_for(s.sensors.camera),
                                         writer, chunk, vmap_frames, mesh)

    B = min(s.batch_size, s.num_flights)  # batch_size is whole shards, so batches never split a shard
    batches = [(b0, min(b0 + B, s.num_flights)) for b0 in range(0, s.num_flights, B)]
    B_dev = sharding.round_batch(B, mesh)
    model, hf_dev, cp = sharding.replicate((model, hf, cp), mesh)
    total_rows = int(n_rows.sum())
    log.info("simulating %d flights in %d batch(es) of %d on %s%s, %s, %s", s.num_flights, len(batches), B,
             jax.default_backend(), f" × {sharding.device_count(mesh)} devices" if mesh is not None else "",
             "MJX" if s.engine == "mjx" else "closed-form rigid body",
             "MJX terrain contact" if s.terrain_contact else "height-query crash check")
    bar = tqdm(total=total_rows, unit="row", unit_scale=True, desc="flights 0/%d" % s.num_flights,
               disable=not s.progress, dynamic_ncols=True)
    shard_recs = {}
    flights_done = 0
    # Seconds spent per stage (the simulate and the writer stages overlap: batch k is written while
    # k+1 simulates), for the summary: where a job's time goes, to size a cluster job by.
    stage_s = {"setup": time.time() - t_start, "simulate": 0.0, "render": 0.0, "frames_wait": 0.0, "shards_wait": 0.0}

    def simulate(b0, b1) -> tuple:
        """The batch's rows into a spool on disk."""
        T = int(n_rows[b0:b1].max())
        t0 = time.time()
        spool = BatchSpool(tmp_root / f"batch-{b0:08d}", b1 - b0, T, _SPOOL)
        try:
            states = None
            for r0, n_valid, rows, states in batch_chunks(s, model, hf_dev, cp, trajs, flight_keys, b0, b1, B_dev, T,
                                                          mesh):
                spool.put(r0, rows_to_columns(rows), n_valid)
                bar.update(int(np.clip(n_rows[b0:b1] - r0, 0, n_valid).sum()))
            crash_t = np.asarray(states.crash_time_s)
            stage_s["simulate"] += time.time() - t0
            return spool, crash_t
        except BaseException:
            spool.close()
            raise

    def finish(b0, b1, shard_ranges, names, spool, crash_t):
        """Frames and shards of one simulated batch side by side, then the journal (on the writer thread)."""
        nonlocal flights_done
        try:
            # Which rows get a frame is known before any is drawn, so the shards (their image_name
            # column) are written by the shard pool while the batch renders and the PNG pool
            # encodes. The journal lists them only once both are on disk: a killed run never trusts
            # a shard whose frames are missing.
            t0 = time.time()
            plan = render_stage.plan(spool, b1 - b0, n_rows[b0:b1]) if render_stage is not None else {}
            jobs = {name: shard_pool.submit(_write_shard, out, name, spool, f0 - b0, f1 - b0, ids[f0:f1], n_rows[f0:f1],
                                            s, region, manifest["flights"][f0:f1], crash_t[f0 - b0:f1 - b0],
                                            {j - (f0 - b0): plan[j] for j in range(f0 - b0, f1 - b0) if j in plan})
                    for (f0, f1), name in zip(shard_ranges, names)}
            try:
                if render_stage is not None:
                    render_stage.render_batch(spool, ids[b0:b1], plan, flight_keys[b0:b1],
                                              jax.tree_util.tree_map(lambda v: v[b0:b1], looks))
                    stage_s["render"] += time.time() - t0
                    t1 = time.time()
                    writer.drain()
                    stage_s["frames_wait"] += time.time() - t1
                t1 = time.time()
                recs = {name: job.result() for name, job in jobs.items()}
                stage_s["shards_wait"] += time.time() - t1
            finally:
                for job in jobs.values():  # the spool must outlive every shard writer
                    job.cancel()
                    if not job.cancelled():
                        job.exception()
            shard_recs.update(recs)
        finally:
            spool.close()
        flights_done += b1 - b0
        bar.set_description(f"flights {flights_done}/{s.num_flights}")
        manifest["shards"] = [shard_recs[k] for k in sorted(shard_recs)]
        write_json_atomic(out / "manifest.json", manifest)  # journal: a rerun resumes from here

    # Streaming: batch k is rendered and written on one writer thread while the device simulates
    # batch k+1; at most two batches are in flight (one simulating, one being written).
    finisher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rfodg-writer")
    shard_pool = ThreadPoolExecutor(max_workers=s.shard_workers, thread_name_prefix="rfodg-shard")
    pending = None
    try:
        for b0, b1 in batches:
            shard_ranges = [(f0, min(f0 + s.flights_per_shard, b1)) for f0 in range(b0, b1, s.flights_per_shard)]
            names = [f"shards/part-{f0 // s.flights_per_shard:05d}.parquet" for f0, _ in shard_ranges]
            if all(n in done for n in names):
                if pending is not None:  # the manifest is the writer thread's while it writes
                    pending.result()
                    pending = None
                for n in names:
                    shard_recs[n] = done[n]
                _restore_flight_results(manifest, done, names, b0, b1)
                flights_done += b1 - b0
                bar.update(int(n_rows[b0:b1].sum()))
                bar.set_description(f"flights {flights_done}/{s.num_flights}")
                continue
            spool, crash_t = simulate(b0, b1)
            if pending is not None:
                try:
                    pending.result()
                except BaseException:
                    spool.close()
                    raise
            pending = finisher.submit(finish, b0, b1, shard_ranges, names, spool, crash_t)
        if pending is not None:
            pending.result()
    finally:
        finisher.shutdown(wait=True)
        shard_pool.shutdown(wait=True)
        bar.close()
        if writer is not None:
            writer.close()
            fbar.close()
        shutil.rmtree(tmp_root, ignore_errors=True)

    _overview(out, region, trajs, manifest["flights"])
    crashed = sum(f["crashed"] for f in manifest["flights"])
    manifest["summary"] = {
        "flights": s.num_flights, "rows": total_rows, "crashed_flights": crashed,
        "frames": int(sum(f.get("frames", 0) for f in manifest["flights"])),
        "tracking_rms_m_median": float(np.median([f["tracking_rms_m"] for f in manifest["flights"]])),
        "wall_time_s": round(time.time() - t_start, 2), "jax_backend": jax.default_backend(),
        "devices": sharding.device_count(mesh), "device_memory_peak_mb": _device_peak_mb(),
        "stage_s": {k: round(v, 2) for k, v in stage_s.items()},
    }
    manifest["shards"] = [shard_recs[k] for k in sorted(shard_recs)]
    manifest["complete"] = True
    write_json_atomic(out / "manifest.json", manifest)
    return out


def _device_peak_mb():
    """Peak bytes in use on the busiest local device, MB (None where the backend does not say, e.g. CPU)."""
    peaks = [(d.memory_stats() or {}).get("peak_bytes_in_use") for d in jax.local_devices()]
    peaks = [p for p in peaks if p is not None]
    return round(max(peaks) / 2**20, 1) if peaks else None


def _restore_flight_results(manifest, done, names, b0, b1):
    """Per-flight results of shards an earlier run completed (kept in their shard records)."""
    by_id = {}
    for n in names:
        for fr in done[n].get("flight_results", []):
            by_id[fr["flight_id"]] = fr
    for f in manifest["flights"][b0:b1]:
        f.update({k: v for k, v in by_id[f["flight_id"]].items() if k != "flight_id"})


def _write_shard(out, name, spool, i0, i1, ids, n_rows, s: Settings, region, flight_recs, crash_t, frames: dict):
    """Write one shard; ``frames`` maps a flight's index in the shard to its rows with a written frame."""
    parts = {k: [] for k in _SPOOL if k not in _INTERNAL}
    extra = {"timestamp": [], "flight_id": [], "imu_stamp": [], "gps_stamp": [], "baro_stamp": [], "lidar_stamp": [],
             "gps_x": [], "gps_y": []}
    names_col, depth_col = [], []
    clocks = dict(zip(suite.NAMES, s.sensors.clocks))
    results = []
    for j, i in enumerate(range(i0, i1)):
        n = int(n_rows[j])
        for k in parts:
            parts[k].append(spool.flight(k, i, n))
        extra["timestamp"].append(np.arange(n, dtype=np.float64) / s.row_rate_hz)
        extra["flight_id"].append(np.full(n, ids[j], np.int64))
        for sensor in suite.NAMES:  # stamps exactly on each sensor's own grid, float64
            k = spool.flight(f"{sensor}_k", i, n).astype(np.float64)
            extra[f"{sensor}_stamp"].append(np.where(k >= 0, k / clocks[sensor].rate_hz, np.nan))
        extra["gps_x"].append(spool.flight("gps_x", i, n))
        extra["gps_y"].append(spool.flight("gps_y", i, n))
        names = np.full(n, None, object)
        rows_with_frames = frames.get(j, np.zeros(0, np.int64))
        names[rows_with_frames] = image_names(int(ids[j]), rows_with_frames // s.sensors.camera.every_n_rows)
        names_col.append(names)
        if s.rendering and s.render.depth:
            depth = np.full(n, None, object)
            depth[rows_with_frames] = stage.depth_names(list(names[rows_with_frames]))
            depth_col.append(depth)
        crashed = parts["crashed"][-1]
        ok = ~crashed
        pos = [parts[a][-1] for a in ("tx", "ty", "tz")]
        err = np.sqrt(sum((p - spool.flight(r, i, n)) ** 2 for p, r in zip(pos, ("ref_x", "ref_y", "ref_z"))))
        res = {
            "flight_id": int(ids[j]), "rows": n, "crashed": bool(crashed.any()),
            "crash_time_s": float(crash_t[j]) if crashed.any() and np.isfinite(crash_t[j]) else None,
            "crash_position": [float(p[np.argmax(crashed)]) for p in pos] if crashed.any() else None,
            "tracking_rms_m": float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else None,
            "tracking_max_m": float(err[ok].max()) if ok.any() else None,
            "frames": int(len(rows_with_frames)),
            "shard": name,
        }
        flight_recs[j].update({k: v for k, v in res.items() if k != "flight_id"})
        results.append(res)
    columns = {k: np.concatenate(v) for k, v in {**parts, **extra}.items()}
    lon, lat = region.frame.to_wgs84(columns["tx"], columns["ty"])
    columns["gt_latitude"], columns["gt_longitude"] = lat, lon
    columns["gt_amsl"] = columns["tz"]
    gx, gy = columns.pop("gps_x"), columns.pop("gps_y")
    ok = np.isfinite(gx) & np.isfinite(gy)
    glon, glat = region.frame.to_wgs84(np.where(ok, gx, 0.0), np.where(ok, gy, 0.0))
    columns["longitude"], columns["latitude"] = np.where(ok, glon, np.nan), np.where(ok, glat, np.nan)
    columns["image_name"] = np.concatenate(names_col)
    if depth_col:
        columns["depth_name"] = np.concatenate(depth_col)
    rec = write_shard(out / name, columns, {"seed": s.seed, "flight_ids": [int(x) for x in ids]}, s.compression)
    return {"path": name, "rows": rec["rows"], "sha256": rec["sha256"], "seed": s.seed,
            "flight_ids": [int(x) for x in ids], "flight_results": results}


def _overview(out, region, trajs, flights):
    paths, kinds, crashed = [], [], []
    pos = jax.jit(jax.vmap(jax.vmap(position, in_axes=(None, 0)), in_axes=(0, 0)))
    t = np.stack([np.linspace(0, f["duration"] if not f["crashed"] else (f["crash_time_s"] or f["duration"]), 400)
                  for f in flights]).astype(np.float32)
    p = np.asarray(pos(jax.tree_util.tree_map(jnp.asarray, trajs), jnp.asarray(t)))
    for i, f in enumerate(flights):
        paths.append((p[i, :, 0], p[i, :, 1]))
        kinds.append(f["type"])
        crashed.append(f["crashed"])
    draw_overview(out / "region" / "overview.png", region.ortho_rgb, region.ortho_grid, paths, kinds, crashed)
