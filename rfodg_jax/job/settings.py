"""Stage 1 of the job: the composed Hydra config → one validated, typed :class:`Settings`.

Every number the job uses is checked here, before anything is read or written, and a bad value is
a :class:`~rfodg_jax.core.errors.ConfigError` that names its key.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

from omegaconf import DictConfig

from rfodg_jax.core import prng
from rfodg_jax.core.config import positive_float, positive_int, read_range
from rfodg_jax.core.errors import ConfigError
from rfodg_jax.estimation.ekf import FEEDBACKS, EstimatorConfig
from rfodg_jax.flights import placement
from rfodg_jax.flights.missions.plan import MissionConfig
from rfodg_jax.physics import controller as ctl
from rfodg_jax.physics import engines
from rfodg_jax.physics import vehicle as quadrotor
from rfodg_jax.physics.rollout import StepConfig
from rfodg_jax.physics.variability import VariabilityConfig
from rfodg_jax.physics.wind import WindConfig
from rfodg_jax.render import raymarch
from rfodg_jax.sensors import suite
from rfodg_jax.terrain.imagery import OrthoSource


@dataclasses.dataclass(frozen=True)
class TerrainSource:
    """Where the terrain comes from (the ``terrain`` group): a DEM, optional DSM and orthophoto, or the
    default region."""

    dem: str | None  # None: the embedded default region
    ortho: OrthoSource | None  # None: shaded relief of the surface
    resolution_m: float | None
    ortho_resolution_m: float
    relief_resolution_m: float | None
    cache_dir: str | None
    dsm: str | None = None
    oversample: int = 4

    @classmethod
    def from_cfg(cls, tc) -> TerrainSource:
        if tc.dem is None and tc.ortho is not None:
            raise ConfigError("terrain.ortho is set but terrain.dem is not; give the DEM the orthophoto belongs to")
        if tc.dem is None and tc.get("dsm") is not None:
            raise ConfigError("terrain.dsm is set but terrain.dem is not; give the bare-earth DEM the DSM stands on")
        oversample = tc.get("oversample", 4)
        if isinstance(oversample, bool) or not isinstance(oversample, int) or oversample < 1:
            raise ConfigError(f"terrain.oversample must be an integer >= 1, got {oversample!r}")
        if tc.resolution_m is not None and not (math.isfinite(float(tc.resolution_m)) and float(tc.resolution_m) > 0):
            raise ConfigError(f"terrain.resolution_m must be a positive number or null, got {tc.resolution_m!r}")
        return cls(
            dem=tc.dem,
            ortho=OrthoSource.from_cfg(tc),
            resolution_m=tc.resolution_m,
            ortho_resolution_m=float(tc.ortho_resolution_m),
            relief_resolution_m=tc.relief_resolution_m,
            cache_dir=tc.cache_dir,
            dsm=tc.get("dsm"),
            oversample=int(oversample),
        )


@dataclasses.dataclass(frozen=True)
class Settings:
    """The validated, typed view of the Hydra config that the job needs."""

    seed: int
    terrain: TerrainSource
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
    estimator: EstimatorConfig | None = EstimatorConfig()  # None: estimator.enabled=false
    feedback: str = "estimate"  # controller.feedback
    variability: VariabilityConfig = VariabilityConfig()
    shard: bool = True  # spread each batch over all local devices (physics.shard)
    engine: str = "mjx"  # physics.engine: a key of rfodg_jax.physics.engines.ENGINES

    @property
    def rendering(self) -> bool:
        return self.render.enabled and self.sensors.camera.enabled

    @property
    def substeps(self) -> int:
        return int(round(self.physics_rate_hz / self.row_rate_hz))

    def step_config(self) -> StepConfig:
        """The rollout's static step configuration for this job."""
        return StepConfig(
            sensors=self.sensors,
            collision_radius_m=self.vehicle.collision_radius_m,
            touch_tolerance_m=self.touch_tolerance_m,
            engine=self.engine,
            substeps=self.substeps,
            terrain_contact=self.terrain_contact,
            wind=self.wind,
            aero=self.vehicle.aero_params(),
            estimator=self.estimator,
            feedback=self.feedback,
            variability=self.variability,
            physics_rate_hz=self.physics_rate_hz,
        )

    @classmethod
    def from_cfg(cls, cfg: DictConfig) -> Settings:
        is_mission = cfg.trajectory.get("name") == "mission"
        rate, row_rate = _rates(cfg)
        rc = cfg.get("render")
        output = _output(cfg.output)
        physics = _physics(cfg.physics, row_rate)
        sensors = suite.SuiteConfig.from_cfg(cfg.sensors, rate, row_rate)
        fps = output["flights_per_shard"]
        physics["batch_size"] = max(fps, physics["batch_size"] // fps * fps)  # whole shards per batch
        out = cls(
            seed=prng.check_seed(cfg.seed),  # 0 ≤ seed < 2**32: the PRNG seed is a uint32
            terrain=TerrainSource.from_cfg(cfg.terrain),
            **_length(cfg.trajectory, is_mission),
            **physics,
            **output,
            num_flights=positive_int(cfg.trajectory.num_flights, "trajectory.num_flights"),
            first_flight_id=_first_flight_id(cfg.trajectory),
            placement=None if is_mission else placement.PlacementConfig.from_cfg(cfg.trajectory),
            mission=MissionConfig.from_cfg(cfg.get("mission")) if is_mission else None,
            vehicle=quadrotor.QuadrotorParams.from_cfg(cfg.vehicle),
            controller=ctl.ControllerConfig.from_cfg(cfg.controller),
            physics_rate_hz=rate,
            row_rate_hz=row_rate,
            sensors=sensors,
            render=raymarch.RenderConfig.from_cfg(rc),
            vmap_frames=_optional_positive_int(rc.get("vmap_frames") if rc is not None else None, "render.vmap_frames"),
            wind=WindConfig.from_cfg((cfg.get("environment") or {}).get("wind")),
            estimator=_estimator(cfg, sensors),
            feedback=_feedback(cfg.controller),
            variability=VariabilityConfig.from_cfg(cfg.vehicle.get("variability")),
        )
        last = out.first_flight_id + out.num_flights - 1
        if last >= prng.SEED_MAX:  # flight ids are folded into the PRNG as uint32: larger ones would alias
            raise ConfigError(
                f"trajectory.first_flight_id + num_flights must stay below 2**32 (flight ids are uint32 in the "
                f"PRNG); the last flight id would be {last}"
            )
        return out


def _estimator(cfg, sensors) -> EstimatorConfig | None:
    e = cfg.get("estimator") or {}
    if bool(e.get("enabled", True)):
        return EstimatorConfig.from_cfg(e, sensors)
    if str(cfg.controller.get("feedback", "estimate")) == "estimate":
        raise ConfigError(
            "estimator.enabled=false leaves nothing for controller.feedback=estimate to fly on; "
            "set controller.feedback=truth as well"
        )
    return None


def _feedback(c) -> str:
    fb = str(c.get("feedback", "estimate"))
    if fb not in FEEDBACKS:
        raise ConfigError(f"controller.feedback must be one of {', '.join(FEEDBACKS)}, got {fb!r}")
    return fb


def _optional_positive_int(v, name: str) -> int | None:
    return None if v is None else positive_int(v, name)


def _length(t, is_mission: bool) -> dict:
    """How long each flight is: exactly one of duration_s, loops, distance_m (a mission: its own
    length, optionally cut by duration_s)."""
    duration = positive_float(t.get("duration_s"), "trajectory.duration_s", allow_none=True)
    loops = positive_float(t.get("loops"), "trajectory.loops", allow_none=True)
    distance = None if t.get("distance_m") is None else read_range(t, "distance_m", None, "trajectory", low=0.0)
    if is_mission:
        if loops is not None or distance is not None:
            raise ConfigError(
                "trajectory.loops and trajectory.distance_m have no meaning for a mission; use "
                "trajectory.duration_s to cut it"
            )
    elif sum(v is not None for v in (duration, loops, distance)) != 1:
        raise ConfigError(
            "set exactly one of trajectory.duration_s, trajectory.loops and trajectory.distance_m (the others to null)"
        )
    return {"duration_s": duration, "loops": loops, "distance_m": distance}


def _first_flight_id(t) -> int:
    first = t.get("first_flight_id", 0)
    if not isinstance(first, int) or first < 0:
        raise ConfigError(f"trajectory.first_flight_id must be an integer ≥ 0, got {first!r}")
    return first


def _rates(cfg) -> tuple[float, float]:
    rate = positive_float(cfg.physics.rate_hz, "physics.rate_hz")
    row_rate = positive_float(cfg.output.row_rate_hz, "output.row_rate_hz")
    sub = rate / row_rate
    if abs(sub - round(sub)) > 1e-9 or round(sub) < 1:
        raise ConfigError(f"physics.rate_hz ({rate}) must be an integer multiple of output.row_rate_hz ({row_rate})")
    return rate, row_rate


def _physics(ph, row_rate: float) -> dict:
    contact = bool(ph.terrain_contact)
    touch_tol = ph.get("touch_tolerance_m")
    if touch_tol is None:
        # Every crash check now tests the surface the physics has (MuJoCo's triangles with contact),
        # so no slack is needed: a sphere resting on the terrain is in contact (dist < 0).
        touch_tol = 0.0
    touch_tol = float(touch_tol)
    if not (math.isfinite(touch_tol) and touch_tol >= 0):
        raise ConfigError(f"physics.touch_tolerance_m must be ≥ 0, got {touch_tol}")
    engine = str(ph.get("engine", "mjx"))
    if not engines.get(engine).HAS_TERRAIN_CONTACT and contact:
        raise ConfigError(
            f"physics.engine={engine} has no terrain contact (it is MJX's); set "
            "physics.terrain_contact=false (the height-query crash check) or physics.engine=mjx"
        )
    return {
        "terrain_contact": contact,
        "touch_tolerance_m": touch_tol,
        "engine": engine,
        "batch_size": positive_int(ph.batch_size, "physics.batch_size"),
        "chunk_rows": max(1, int(round(positive_float(ph.chunk_s, "physics.chunk_s") * row_rate))),
        "shard": bool(ph.get("shard", True)),
    }


def _output(out) -> dict:
    fps = positive_int(out.flights_per_shard, "output.flights_per_shard")
    workers = out.get("shard_workers", 0)
    workers = positive_int(workers, "output.shard_workers") if workers else max(1, min(8, (os.cpu_count() or 1) // 4))
    if out.dir is None or str(out.dir).strip() == "":
        raise ConfigError("output.dir must name a folder")
    return {
        "flights_per_shard": fps,
        "shard_workers": workers,
        "out_dir": Path(str(out.dir)).expanduser().resolve(),
        "overwrite": bool(out.overwrite),
        "progress": bool(out.get("progress", True)),
        "compression": str(out.compression),
    }
