"""The rendering stage of the job: the frames of one simulated batch, from the spooled rows to PNGs.

Which rows carry a frame comes from the camera trigger (:mod:`rfodg_jax.sensors.camera`); rows from
the physics step a flight crashed on carry none (the camera lies on the ground). Frames are
rendered in fixed-size chunks (one compiled shape), the next chunk dispatched to the device before
the current one is copied back and handed to the PNG pool, so device and host work overlap. On a
CPU, where a call runs when it is made and one render leaves part of the cores idle, two chunks are
rendered at once from host threads and written in order.
"""

from __future__ import annotations

import collections
import os
from concurrent.futures import Future, ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from rfodg_jax.core import sharding
from rfodg_jax.core.transfer import start_host_copy
from rfodg_jax.render import appearance as app
from rfodg_jax.render.frames import FrameWriter
from rfodg_jax.render.raymarch import (
    Camera,
    RenderConfig,
    Scene,
    appearance_key,
    frame_key,
    misaligned_poses,
    render_frames,
)
from rfodg_jax.sensors.camera import CameraConfig, frame_rows, image_names


def default_vmap_frames(configured: int | None, n_frames: int) -> int:
    """Frames rendered side by side in one call (``render.vmap_frames``): by default one at a time
    under ``lax.map`` on the CPU (vmapped frames are slower there), all of them on an accelerator."""
    return configured or (1 if jax.default_backend() == "cpu" else n_frames)


def chunk_frames(rcfg: RenderConfig, cam_cfg: CameraConfig, planned_frames: int) -> int:
    """Frames per render call: ``render.batch_frames``, or 64 (CPU) / 1024 (GPU) frames of 320×240,
    fewer for larger images (device memory goes with pixels: 1024 frames of 640×480 do not fit an
    80 GB GPU); never more than the job plans, rounded up to a power of two (few compiled shapes)."""
    px = cam_cfg.width * cam_cfg.height
    cap = rcfg.batch_frames or max(1, (64 if jax.default_backend() == "cpu" else 1024) * 320 * 240 // px)
    return max(1, min(cap, 1 << max(planned_frames - 1, 0).bit_length()))


@jax.jit
def frame_keys(flight_keys, k):
    """Each frame's noise key from its flight's key and its frame number (batched)."""
    return jax.vmap(frame_key)(flight_keys, k)


def draw_appearances(cfg: app.AppearanceConfig, flight_keys) -> tuple[list, app.Appearance]:
    """Per-flight drawn values: ([{name: float}] for the manifest, batched internal Appearance)."""
    keys = jax.vmap(appearance_key)(flight_keys)
    values = jax.vmap(lambda k: app.draw(cfg, k))(keys)
    internal = jax.vmap(app.to_internal, axis_size=len(flight_keys))(values)
    host = {k: np.asarray(v, np.float64) for k, v in values.items()}
    records = [{k: round(float(v[i]), 6) for k, v in host.items()} for i in range(len(flight_keys))]
    return records, internal


def depth_names(names: list) -> list:
    return [n.replace("/frame_", "/depth_") for n in names]


class RenderStage:
    def __init__(
        self,
        rcfg: RenderConfig,
        cam_cfg: CameraConfig,
        scene: Scene | Future,
        cam: Camera,
        writer: FrameWriter,
        chunk_frames: int,
        vmap_frames: int,
        mesh=None,
        scene_spec: Scene | None = None,
    ):
        """``scene``: the scene, or a future of it (the texture still being made on a host thread:
        the first frame waits for it, not the set-up); ``scene_spec``, then, a scene of the same
        shapes (its texels a ``jax.ShapeDtypeStruct``: :func:`rfodg_jax.render.texture.abstract_texture`)."""
        self.rcfg, self.cam_cfg, self.writer = rcfg, cam_cfg, writer
        self.chunk, self.vmap = chunk_frames, vmap_frames
        # Frames side by side (vmap) split over the devices like flights; a lax.map over frames
        # (vmap_frames < chunk, the CPU's choice) stays on one device.
        self.mesh = mesh if vmap_frames == chunk_frames and chunk_frames % sharding.device_count(mesh) == 0 else None
        self.cam = sharding.replicate(cam, self.mesh)
        # chunks rendered at once from host threads: on the CPU two (1.6x the frames/s of one on
        # 2 cores, the same frames); an accelerator queues its calls and takes them one by one
        self.cpu_calls = min(2, os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
        if isinstance(scene, Future) and scene_spec is None:
            raise ValueError("a scene still being made needs its scene_spec (the shapes it will have)")
        self.scene_spec = scene if scene_spec is None else scene_spec
        self._scene = scene if isinstance(scene, Future) else sharding.replicate(scene, self.mesh)

    @property
    def scene(self) -> Scene | None:
        """The scene the frames are drawn on (waits for it while it is still being made)."""
        if isinstance(self._scene, Future):
            self._scene = sharding.replicate(self._scene.result(), self.mesh)
        return self._scene

    def set_scene(self, scene: Scene | None) -> None:
        """Render on another scene of the same shapes (a tiled job's next tile: the compiled
        renderer serves it); None drops the current one (its device memory) first."""
        if scene is not None:
            self.scene_spec = scene
        self._scene = None if scene is None else sharding.replicate(scene, self.mesh)

    def plan(self, spool, n_local: int, n_rows) -> dict:
        """{local flight index: row indices with a frame} for the batch's real flights."""
        out = {}
        for j in range(n_local):
            n = int(n_rows[j])
            rows = frame_rows(self.cam_cfg, n)
            crashed = spool.flight("crashed", j, n)
            out[j] = rows[~crashed[rows]]
        return out

    def render_batch(self, spool, ids, plan: dict, flight_keys, looks: app.Appearance, camera_rotvec=None) -> int:
        """Render and write every planned frame of the batch; returns the number of frames.
        ``camera_rotvec`` (flights, 3): each flight's camera mount error (None: nominal mounts)."""
        local = np.concatenate([np.full(len(r), j, np.int64) for j, r in plan.items()] or [np.zeros(0, np.int64)])
        rows = np.concatenate([r for r in plan.values()] or [np.zeros(0, np.int64)])
        if len(rows) == 0:
            return 0
        every = self.cam_cfg.every_n_rows
        names = []
        for j, r in plan.items():
            names += image_names(int(ids[j]), r // every)
        dnames = depth_names(names) if self.rcfg.depth else None
        pos = np.stack([spool.arrays[c][local, rows] for c in ("tx", "ty", "tz")], -1).astype(np.float32)
        quat = np.stack([spool.arrays[c][local, rows] for c in ("qw", "qx", "qy", "qz")], -1).astype(np.float32)
        if camera_rotvec is not None:
            pos, quat = (np.asarray(a) for a in misaligned_poses(self.cam, pos, quat, np.asarray(camera_rotvec)[local]))
        keys = frame_keys(jnp.asarray(np.asarray(flight_keys)[local]), jnp.asarray(rows // every, jnp.int32))
        looks_f = jax.tree_util.tree_map(lambda v: v[jnp.asarray(local)], looks)
        n = len(rows)
        C = self.chunk
        scene = self.scene  # here, once: the texture may still be in the making

        def dispatch(c0):
            sl = np.minimum(np.arange(c0, c0 + C), n - 1)  # pad the last chunk by repeating a frame
            p, q, lk, k = sharding.shard_flights(
                (
                    jnp.asarray(pos[sl]),
                    jnp.asarray(quat[sl]),
                    jax.tree_util.tree_map(lambda v: v[sl], looks_f),
                    keys[sl],
                ),
                self.mesh,
            )
            out = render_frames(self.rcfg, scene, self.cam, p, q, lk, k, vmap_frames=self.vmap)
            # on its way to the host (pinned) as soon as it is drawn, beside the next chunk's rendering
            return {name: start_host_copy(v) for name, v in out.items() if name == "rgb" or self.rcfg.depth}

        def write(c0, out):
            rgb = np.asarray(out["rgb"])
            depth = np.asarray(out["depth"]) if self.rcfg.depth else None
            for f in range(min(C, n - c0)):
                self.writer.submit(names[c0 + f], rgb[f])
                if depth is not None:
                    self.writer.submit(dnames[c0 + f], depth[f])

        starts = list(range(0, n, C))
        if self.cpu_calls > 1:
            # On the CPU a device call runs when it is made and one render keeps about 1.4 of 2
            # cores busy: chunks are rendered side by side on threads, written in order.
            with ThreadPoolExecutor(self.cpu_calls, thread_name_prefix="rfodg-render") as pool:
                running = collections.deque()
                for c0 in starts:
                    running.append((c0, pool.submit(lambda c0: jax.block_until_ready(dispatch(c0)), c0)))
                    if len(running) >= self.cpu_calls:
                        write(running[0][0], running.popleft()[1].result())
                while running:
                    write(running[0][0], running.popleft()[1].result())
            return n
        nxt = dispatch(starts[0])
        for ci, c0 in enumerate(starts):
            cur = nxt
            if ci + 1 < len(starts):
                nxt = dispatch(starts[ci + 1])  # the device renders on while this chunk is written
            write(c0, cur)
        return n
