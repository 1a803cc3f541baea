"""In-memory generation for training pipelines: the job's flights simulated (and their frames
rendered) batch by batch and yielded as device arrays, with no disk round trip.

    from rfodg_jax.job.stream import stream
    for chunk in stream(cfg):               # cfg: the job's Hydra config (e.g. conftest.cfg(...))
        x = chunk.columns["linear_acc_x"]   # jax.Array (rows, flights), on the device
        rgb = chunk.frames                   # (frames, flights, H, W, 3) uint8, or None

It flies exactly what ``rfodg-generate`` would write for the same config: the same placement,
seeds, physics, sensors and renderer. The rows match the written shards bit for bit at the same
batch size. The chunk k+1 is dispatched before chunk k is yielded, so the device keeps working
while the consumer uses a chunk. Columns carry the dataset's names where they exist on the device:
GPS is still world metres (``gps_x``, ``gps_y``); latitude and longitude need pyproj on the host.
With a DSM, ``surface_elevation`` and ``terrain_elevation`` are split as in the shards.
Sensor samples are their indices ``*_k`` (stamp = k / rate_hz).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core import sharding
from rfodg_jax.core.heightfield import height_at
from rfodg_jax.dataset.columns import rows_to_columns
from rfodg_jax.flights import placement
from rfodg_jax.job.batches import batch_chunks, batch_slice, batches, physics_of
from rfodg_jax.job.plan import plan_job
from rfodg_jax.job.settings import Settings
from rfodg_jax.physics import rollout
from rfodg_jax.render import raymarch, stage, texture
from rfodg_jax.sensors.camera import frame_rows


@dataclasses.dataclass
class Chunk:
    flight_ids: np.ndarray  # (B,) the batch's flights; padding repeats the last one
    valid: np.ndarray  # (B,) bool: a real flight, not padding
    row0: int  # the chunk's first row (t = row / rows.rate_hz)
    n_rows: np.ndarray  # (B,) rows each flight has in all (rows past it are padding)
    columns: dict  # {column: jax.Array (rows, B)}
    frame_rows: np.ndarray  # (F,) rows of this chunk that carry a frame
    frames: jax.Array | None  # (F, B, H, W, 3) uint8; frames of padding or crashed rows are rendered too
    depth: jax.Array | None  # (F, B, H, W) uint16 z-depth in render.depth_scale_m (0: none), with render.depth


def stream(cfg, frames: bool | None = None) -> Iterator[Chunk]:
    """Yield the job's rows (and frames, unless ``frames`` is False or rendering is off) chunk by
    chunk, batch by batch, as device arrays."""
    s = Settings.from_cfg(cfg)
    job = plan_job(s)
    model, cp = physics_of(s, job.hf)
    mesh = sharding.flight_mesh() if s.shard else None
    model, hf, cp = sharding.replicate((model, job.hf, cp), mesh)
    keys_all = placement.flight_keys(s.seed, job.ids)
    dem_hf = sharding.replicate(job.region.dem_heightfield(), mesh) if job.region.dsm_m is not None else None
    render = s.rendering if frames is None else (frames and s.rendering)
    if render:
        scene, cam = sharding.replicate(
            (raymarch.make_scene(job.hf, texture.texture_of(job.region)), raymarch.camera_for(s.sensors.camera)), mesh
        )
        _, looks_all = stage.draw_appearances(s.render.appearance, keys_all)
        cam_err = (
            rollout.draw_hardware(s.variability, keys_all).camera_misalignment_rad if s.variability.enabled else None
        )
    every = s.sensors.camera.every_n_rows
    job_batches = batches(s)
    B_dev = sharding.round_batch(job_batches[0][1] - job_batches[0][0], mesh)
    for b0, b1 in job_batches:
        sl = batch_slice(b0, b1, B_dev)
        keys = sharding.shard_flights(jnp.asarray(keys_all)[sl], mesh)
        T = int(job.n_rows[b0:b1].max())
        for r0, n, rows, _ in batch_chunks(s, model, hf, cp, job.trajs, keys_all, b0, b1, B_dev, T, mesh):
            cols = {c: v[:n] for c, v in rows_to_columns(rows, to_host=False).items()}
            if dem_hf is not None:  # as the shards hold them: the DSM under the vehicle, and the DEM
                cols["surface_elevation"] = cols["terrain_elevation"]
                cols["terrain_elevation"] = height_at(dem_hf, cols["tx"], cols["ty"])
            f_rows = frame_rows(s.sensors.camera, r0 + n, row0=r0) if render else np.zeros(0, np.int64)
            rgb = depth = None
            if len(f_rows):
                loc = jnp.asarray(f_rows - r0)
                p = rows["pos_m"][loc].reshape(-1, 3)
                q = rows["quat_wxyz"][loc].reshape(-1, 4)
                if cam_err is not None:
                    p, q = raymarch.misaligned_poses(cam, p, q, jnp.tile(cam_err[jnp.asarray(sl)], (len(f_rows), 1)))
                fk = stage.frame_keys(
                    jnp.tile(keys, (len(f_rows), 1)), jnp.repeat(jnp.asarray(f_rows // every, jnp.int32), B_dev)
                )
                lk = jax.tree_util.tree_map(lambda v: jnp.tile(v[jnp.asarray(sl)], len(f_rows)), looks_all)
                out = raymarch.render_frames(
                    s.render, scene, cam, p, q, lk, fk, vmap_frames=stage.default_vmap_frames(s.vmap_frames, p.shape[0])
                )
                rgb = out["rgb"].reshape(len(f_rows), B_dev, *out["rgb"].shape[1:])
                if s.render.depth:
                    depth = out["depth"].reshape(len(f_rows), B_dev, *rgb.shape[2:4])
            yield Chunk(
                flight_ids=job.ids[sl],
                valid=np.arange(B_dev) < b1 - b0,
                row0=r0,
                n_rows=job.n_rows[sl],
                columns=cols,
                frame_rows=f_rows,
                frames=rgb,
                depth=depth,
            )
