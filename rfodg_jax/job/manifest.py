"""Stage 4 of the job: the dataset's identity (its fingerprint) and its manifest, built from the
settings and the plan before the first flight is simulated (the manifest is also the journal a
rerun resumes from). The manifest's keys are listed in docs/dataset.md.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import jax
import numpy as np

from rfodg_jax.dataset import manifest as mf
from rfodg_jax.dataset.shards import sha256_of
from rfodg_jax.job.plan import JobPlan
from rfodg_jax.job.settings import Settings
from rfodg_jax.physics import engines, rollout, variability
from rfodg_jax.physics import wind as wind_mod
from rfodg_jax.terrain import region as terrain

log = logging.getLogger("rfodg_jax")


def job_fingerprint(s: Settings, cfg_dict: dict) -> str:
    """The dataset's identity: the content-defining config and, for missions, the plans' content
    (not just their paths: an edited plan is a new dataset)."""
    fp_input = cfg_dict
    if s.mission is not None:
        files = [Path(f).expanduser() for f in s.mission.files]
        fp_input = {**cfg_dict, "mission_sha256": [sha256_of(f) if f.is_file() else None for f in files]}
    return mf.fingerprint(fp_input)


def build_manifest(
    s: Settings, cfg_dict: dict, fp: str, job: JobPlan, flight_keys, looks_rec: list, sweep: dict | None
) -> dict:
    """The manifest of a job that has not simulated anything yet (``complete: false``, no shards)."""
    sensors_manifest, tf = s.sensors.manifest(s.row_rate_hz)
    sensors_manifest["camera"]["frames_rendered"] = s.rendering
    _warn_depth_range(s, job)
    manifest = {
        "format_version": mf.FORMAT_VERSION,
        "complete": False,
        "fingerprint": fp,
        "engine": mf.engine_info(),
        "config": cfg_dict,
        "seed": s.seed,
        "world_frame": job.region.frame.to_dict(),
        "region": region_record(job.region),
        "environment": {"wind": s.wind.manifest()},
        "physics": physics_record(s),
        "rows": {"rate_hz": s.row_rate_hz, "sorted_by": ["flight_id", "timestamp"]},
        "sensors": sensors_manifest,
        "tf": tf,
        "render": {**s.render.manifest(), "enabled": s.rendering, "terrain_surface": hf_surface(s)},
        "flights": [
            {
                "flight_id": int(job.ids[i]),
                **{k: v for k, v in job.records[i].items() if k != "flight_id"},
                "duration": float(job.durations[i]),
            }
            for i in range(len(job.ids))
        ],
        "shards": [],
    }
    if job.mission_block is not None:
        manifest["mission"] = job.mission_block
    if sweep is not None:
        manifest["sweep"] = sweep
    if s.render.appearance.any:
        for f, rec in zip(manifest["flights"], looks_rec):
            f["appearance"] = rec
    # each flight's own hardware (the same draw init_flight makes), and its calibration if asked for
    hws = jax.tree_util.tree_map(np.asarray, rollout.draw_hardware(s.variability, flight_keys))
    for j, f in enumerate(manifest["flights"]):
        hw = jax.tree_util.tree_map(lambda x: x[j], hws)
        f["hardware"] = variability.record(hw)
        if s.variability.enabled and s.variability.calibration == "drawn":
            f["calibration"] = drawn_calibration(s, hw)
    if s.wind.enabled:  # each flight's drawn wind (the same draw init_flight makes)
        winds = jax.tree_util.tree_map(np.asarray, rollout.draw_winds(s.wind, flight_keys))
        for j, f in enumerate(manifest["flights"]):
            f["wind"] = wind_mod.record(jax.tree_util.tree_map(lambda x: x[j], winds), float(job.durations[j]))
    return manifest


def region_record(region: terrain.Region) -> dict:
    """The manifest's ``region``: the files written, bounds, resolutions, sources and how they were read."""
    rec = {
        **terrain.REGION_FILES,
        "overview": "region/overview.png",
        "bounds_world": list(region.grid.bounds_m),
        "bounds_wgs84": region.bounds_wgs84(),
        "resolution_m": region.grid.res_m,
        "ortho_resolution_m": region.ortho_grid.res_m,
        "size_px": [region.grid.nx, region.grid.ny],
        "elevation_range_m": [float(region.dem_m.min()), float(region.dem_m.max())],
        "source_dem": region.source_dem,
        "source_ortho": region.source_ortho,
        "ortho_is_shaded_relief": region.source_ortho is None,
        "ortho_coverage": region.ortho_coverage,
        "nodata_filled": region.nodata_filled,
        "resampling": region.resampling,
        # what the vehicle, LiDAR and camera see; terrain_elevation is always the DEM
        "surface": "dsm" if region.dsm_m is not None else "dem",
    }
    if region.ortho_record is not None:
        rec["ortho_source"] = region.ortho_record
    if region.dsm_m is not None:
        rec.update(
            dsm=terrain.DSM_FILE,
            source_dsm=region.source_dsm,
            dsm_nodata_filled=region.dsm_nodata_filled,
            surface_elevation_range_m=[float(region.dsm_m.min()), float(region.dsm_m.max())],
        )
    return rec


def physics_record(s: Settings) -> dict:
    """The manifest's ``physics``: engine, rate, contact mode, vehicle and controller."""
    return {
        "engine": engines.get(s.engine).DESCRIPTION,
        "rate_hz": s.physics_rate_hz,
        "integrator": "Euler",
        "terrain_contact": s.terrain_contact,
        "crash_check": "MJX sphere-heightfield contact, or the sphere within touch_tolerance_m of its triangles"
        if s.terrain_contact
        else "height query h(x, y) under the collision sphere",
        "terrain_surface": hf_surface(s),
        "vehicle": dataclasses.asdict(s.vehicle),
        "aerodynamics": "body drag -(c_lin + c_quad |v_b|) v_b and rotor drag -k_d omega_i v_in-plane per rotor on the "
        "air-relative velocity, always on (docs/physics.md)",
        "variability": s.variability.manifest(),
        "controller": {**dataclasses.asdict(s.controller), "feedback": s.feedback},
        "estimator": s.estimator.manifest() if s.estimator is not None else {"enabled": False},
    }


def hf_surface(s: Settings) -> str:
    """The terrain surface every query (crash check, LiDAR, camera; terrain_elevation without a DSM) uses."""
    return "triangles (MuJoCo's heightfield triangulation)" if s.terrain_contact else "bilinear"


def drawn_calibration(s: Settings, hw) -> dict:
    """A flight's true sensor extrinsics (``vehicle.variability.calibration: drawn``): T_base_sensor
    (4×4 row-major) of the IMU, GPS antenna and camera optical frame with the drawn mount errors."""
    from rfodg_jax.core.math3d import rotvec_to_matrix as rotvec
    from rfodg_jax.core.math3d import rpy_to_matrix

    def T(R, t):
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, t
        return M.ravel().tolist()

    imu, gps = s.sensors.imu.mount, s.sensors.gps.mount
    cam = np.asarray(s.sensors.camera.T_base_optical(), np.float64)
    return {
        "imu": T(rpy_to_matrix(imu.rpy_rad) @ rotvec(hw.imu_misalignment_rad), imu.translation_m),
        "gps": T(gps.rotation, np.asarray(gps.translation_m) + np.asarray(hw.gps_lever_offset_m)),
        "camera": T(rotvec(hw.camera_misalignment_rad) @ cam[:3, :3], cam[:3, 3]),
        "T_base_sensor_is": "base_link → sensor frame (camera: camera_optical_frame), 4x4 row-major, "
        "with the drawn mount errors",
    }


def _warn_depth_range(s: Settings, job: JobPlan) -> None:
    if s.rendering and s.render.depth and float(np.max(job.info["mean_agl_m"])) > 0.8 * s.render.depth_limit_m:
        log.warning(
            "depth PNGs hold at most %.3f m at render.depth_scale_m=%g; flights here are up to %.0f m above "
            "the terrain, so deeper pixels are written as 0 (no measurement); raise render.depth_scale_m "
            "(e.g. 0.002 for 131 m) to keep them",
            s.render.depth_limit_m,
            s.render.depth_scale_m,
            float(np.max(job.info["mean_agl_m"])),
        )
