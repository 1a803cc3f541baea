#!/usr/bin/env python
"""Throughput benchmarks (not tests): prints a table and writes JSON.

    python scripts/bench.py                              # CPU-sized defaults
    python scripts/bench.py --batches 1024 16384 65536 --seconds 10 --json bench_results/h100.json

Measures, on the default region, for each batch size:
  * the physics + sensors rollout (MJX, controller, crash check, IMU/GPS/baro/LiDAR models) with
    terrain contact off (the default)
    and on: physics steps/s and rows/s, compile time apart, and the real-time factor
    (simulated flight-seconds per wall second, summed over flights);
  * the renderer alone (--render-batches): 320×240 frames/s of the JAX ray-march, device time only,
    for each form (--render-march: early_exit, unrolled, soa) and texture filter (--texture-filter),
    with how far each form's frames are from unrolled's (or the first form's) on the same poses;
    and render + PNG writing through the job's worker pool (frames/s on disk);
  * optionally (--e2e) the whole job to disk: rows/s and frames/s written and peak host memory;
  * optionally (--evaluate DATASET ...) rfodg-evaluate on existing datasets, with and without the
    SIFT check: flights/s and rows/s, and the projected time for 1,000 such flights;
  * optionally (--tile-switch PX ...) the cost of a terrain tile switch (regions larger than the
    device, docs/terrain.md): a PX × PX-pixel orthophoto window of a synthesized VRT mosaic of 100
    GeoTIFFs (UTM DEM 2 m, orthophoto 0.5 m) read, warped, made into the heightfield, texture and
    renderer scene and put on the device (tiles.bench_tile_switch), plus the tile's MJX model.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from rfodg_jax.core import schema, sharding
from rfodg_jax.core.heightfield import height_at
from rfodg_jax.core.math3d import rpy_to_quat_wxyz
from rfodg_jax.estimation.ekf import EstimatorConfig
from rfodg_jax.flights import placement
from rfodg_jax.flights.parametric import reference
from rfodg_jax.physics import controller, engines, rollout
from rfodg_jax.physics import vehicle as quadrotor
from rfodg_jax.physics.variability import VariabilityConfig
from rfodg_jax.sensors import suite


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}".strip(":") + f" x{jax.device_count()}"


class _SavedRegion:
    """The part of a Region the benches use, from a heightfield saved with --save-heightfield: its
    grid, and for the renderer a random texture of the default orthophoto's size and grid (the
    renderer's cost does not depend on the texture's content, and the orthophoto is too large to carry)."""

    def __init__(self, path: Path):
        from rfodg_jax.core.heightfield import make_heightfield

        z = np.load(path)
        self._hf = make_heightfield(*(z[k] for k in ("z_m", "x0_m", "y0_m", "dx_m", "dy_m")))
        if "ortho_grid" in z.files:
            x_left, y_top, res, h, w = (float(v) for v in z["ortho_grid"])
            self.ortho_grid = dataclasses.make_dataclass("G", ["x_left_m", "y_top_m", "res_m"])(x_left, y_top, res)
            self._ortho_shape = (int(h), int(w), 3)

    @functools.cached_property
    def ortho_rgb(self):
        return np.random.default_rng(0).integers(0, 256, self._ortho_shape, dtype=np.uint8)

    def heightfield(self):
        return self._hf


def _vehicle(region, engine: str, contact: bool):
    hf = region.heightfield()
    vp = quadrotor.QuadrotorParams()
    return hf, vp, engines.get(engine).build(vp, hf, 0.005, contact)


def _flights(hf, batch: int):
    trajs, _ = placement.place_flights(0, np.arange(batch), hf, placement.PlacementConfig())
    return jax.tree_util.tree_map(jnp.asarray, trajs), placement.flight_keys(0, np.arange(batch))


def _sensors():
    return suite.SuiteConfig.from_cfg(schema.default("sensors"), 200.0, 200.0)


# What the rollout flies, to split its cost: the default (onboard EKF in the loop, per-flight
# hardware variability), without the estimator (the controller on the truth), without the
# variability (the nominal vehicle), and without either.
ROLLOUT_VARIANTS = ("default", "no_estimator", "no_variability", "bare")


def bench_rollout(
    region,
    batch: int,
    seconds: float,
    contact: bool,
    chunk_s: float,
    repeats: int,
    engine: str = "mjx",
    variant: str = "default",
) -> dict:
    hf, vp, model = _vehicle(region, engine, contact)
    cp = controller.make_params(vp, controller.ControllerConfig())
    trajs, keys = _flights(hf, batch)
    n_rows = int(round(chunk_s * 200))
    sensors = _sensors()
    sc = rollout.StepConfig(
        sensors=sensors,
        collision_radius_m=vp.collision_radius_m,
        engine=engine,
        terrain_contact=contact,
        aero=vp.aero_params(),
        estimator=None if variant in ("no_estimator", "bare") else EstimatorConfig.from_cfg({}, sensors),
        feedback="truth" if variant in ("no_estimator", "bare") else "estimate",
        variability=VariabilityConfig.from_cfg(
            {"enabled": False} if variant in ("no_variability", "bare") else schema.default("vehicle").variability
        ),
    )
    kw = dict(n_rows=n_rows)
    states = rollout.init_flights(model, cp, sc, trajs, keys)
    t0 = time.perf_counter()
    states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(0), sc, **kw)
    jax.block_until_ready(rows)
    compile_s = time.perf_counter() - t0
    n_chunks = max(1, int(round(seconds / chunk_s)))
    times, dev_times = [], []
    r0 = n_rows  # the clock runs on across repeats: the flights stay on their references
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_chunks):
            states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(r0), sc, **kw)
            host = jax.tree_util.tree_map(np.asarray, rows)  # include the device→host copy
            r0 += n_rows
        times.append(time.perf_counter() - t0)
    from rfodg_jax.core.transfer import start_host_copy
    from rfodg_jax.job.batches import pack_row

    pk = dict(kw, pack=pack_row)
    # compile, and allocate the pinned buffers once (page-locking gigabytes takes seconds the first
    # time; the allocator keeps them for later copies, as in a job's later chunks)
    for _ in range(2):
        np.asarray(start_host_copy(rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(r0), sc, **pk)[1]))
    packed_times, packed_dev_times = [], []
    for _ in range(repeats):  # as the job copies: packed in the scan, into pinned memory, overlapped
        t0 = time.perf_counter()
        pending = None
        for _ in range(n_chunks):
            states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(r0), sc, **pk)
            nxt = start_host_copy(rows)
            if pending is not None:
                np.asarray(pending)
            pending = nxt
            r0 += n_rows
        packed_host = np.asarray(pending)
        packed_times.append(time.perf_counter() - t0)
    for _ in range(repeats):  # packed, the device alone
        t0 = time.perf_counter()
        for _ in range(n_chunks):
            states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(r0), sc, **pk)
            r0 += n_rows
        jax.block_until_ready(rows)
        packed_dev_times.append(time.perf_counter() - t0)
    for _ in range(repeats):  # the device alone: rows stay on it
        t0 = time.perf_counter()
        for _ in range(n_chunks):
            states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(r0), sc, **kw)
            r0 += n_rows
        jax.block_until_ready(rows)
        dev_times.append(time.perf_counter() - t0)
    crashed = int(np.asarray(states.crashed).sum())
    wall, dev = float(np.median(times)), float(np.median(dev_times))
    steps = batch * n_chunks * n_rows
    return {
        "bench": "rollout",
        "engine": engine,
        "variant": variant,
        "batch": batch,
        "terrain_contact": contact,
        "sim_seconds": n_chunks * chunk_s,
        "compile_s": round(compile_s, 2),
        "wall_s": round(wall, 3),
        "steps_per_s": steps / wall,
        "rows_per_s": steps / wall,
        "rows_per_s_on_device": steps / dev,
        "rows_per_s_packed_on_device": steps / float(np.median(packed_dev_times)),
        "rows_per_s_packed_pinned": steps / float(np.median(packed_times)),
        "packed_row_bytes": int(packed_host.nbytes / (packed_host.shape[1] * packed_host.shape[2])),
        "real_time_factor": batch * n_chunks * chunk_s / wall,
        "row_bytes_to_host": int(sum(x.nbytes for x in jax.tree_util.tree_leaves(host)) / (batch * n_rows)),
        "crashed": crashed,
    }


FREE_BODY_MJCF = """<mujoco><option timestep="0.005" integrator="Euler"/><worldbody><body pos="0 0 100">
<freejoint/><inertial pos="0 0 0" mass="1.5" diaginertia="0.029 0.029 0.055"/></body></worldbody></mujoco>"""


def bench_breakdown(region, batch: int, steps: int, repeats: int, engine: str) -> list[dict]:
    """Where a physics step's time goes: device-only steps/s of ever larger parts of the rollout,
    each a jitted fori_loop of ``steps`` steps over ``batch`` vmapped flights (nothing leaves the
    device; parts not feeding the loop state are left out by XLA). The first line, bare MJX on a
    free body with no actuator and no contact, is the probe the targets are set against."""
    hf, vp, model = _vehicle(region, engine, False)
    cp = controller.make_params(vp, controller.ControllerConfig())
    trajs, keys = _flights(hf, batch)
    sensors = _sensors()
    # the crash-check row flies the bare rollout (no drag, no variability, no estimator, truth feedback);
    # each later row adds one of them, the last is the job's default step
    sc = rollout.StepConfig(
        sensors=sensors, collision_radius_m=vp.collision_radius_m, engine=engine, estimator=None, feedback="truth"
    )
    sc_drag = dataclasses.replace(sc, aero=vp.aero_params())
    sc_var = dataclasses.replace(sc_drag, variability=VariabilityConfig.from_cfg(schema.default("vehicle").variability))
    sc_est = dataclasses.replace(sc_var, estimator=EstimatorConfig.from_cfg({}, sensors), feedback="estimate")
    states = rollout.init_flights(model, cp, sc, trajs, keys)
    states_est = rollout.init_flights(model, cp, sc_est, trajs, keys)
    step = engines.get(engine).step
    dt = 0.005

    def physics(c, i):
        return jax.vmap(lambda d: step(model, d))(c)

    def with_controller(c, i):
        def one(tr, d):
            ref = reference(tr, i.astype(jnp.float32) * dt)
            u = controller.control(cp, ref, d.qpos[0:3], d.qpos[3:7], d.qvel[0:3], d.qvel[3:6])
            return step(model, d.replace(ctrl=u))

        return jax.vmap(one)(trajs, c)

    def with_sensors(c, i):
        def one(tr, d, st):
            ref = reference(tr, i.astype(jnp.float32) * dt)
            u = controller.control(cp, ref, d.qpos[0:3], d.qpos[3:7], d.qvel[0:3], d.qvel[3:6])
            new = step(model, d.replace(ctrl=u))
            return new, suite.step(sensors, hf, st, i, d.qpos, d.qvel, new.qpos, new.qvel, new.qacc)

        return jax.vmap(one)(trajs, *c)

    def flight_step(c, i, sc=sc):  # + crash check and the row's height queries (the row itself is dropped)
        fs = functools.partial(rollout.flight_step, model, hf, cp, sc)
        return jax.vmap(lambda tr, st: fs(tr, st, i)[0])(trajs, c)

    parts = [
        ("physics", physics, states.data),
        ("+controller", with_controller, states.data),
        ("+sensors", with_sensors, (states.data, states.sensors)),
        ("+crash check", flight_step, states),
        ("+drag", functools.partial(flight_step, sc=sc_drag), states),
        ("+variability", functools.partial(flight_step, sc=sc_var), states),
        ("+estimator", functools.partial(flight_step, sc=sc_est), states_est),
    ]
    if engine == "mjx":
        import mujoco

        from rfodg_jax.physics._mjx import mjx

        m0 = mjx.put_model(mujoco.MjModel.from_xml_string(FREE_BODY_MJCF))
        d0 = jax.vmap(lambda _: mjx.make_data(m0))(jnp.arange(batch))
        parts.insert(0, ("bare MJX free body", lambda c, i: jax.vmap(lambda d: mjx.step(m0, d))(c), d0))
    out = []
    for name, fn, carry in parts:
        run = jax.jit(lambda c, fn=fn: jax.lax.fori_loop(0, steps, lambda i, c: fn(c, i), c))
        t0 = time.perf_counter()
        jax.block_until_ready(run(carry))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(carry))
            times.append(time.perf_counter() - t0)
        wall = float(np.median(times))
        out.append(
            {
                "bench": "breakdown",
                "engine": engine,
                "part": name,
                "batch": batch,
                "steps": steps,
                "compile_s": round(compile_s, 2),
                "wall_s": round(wall, 4),
                "steps_per_s": batch * steps / wall,
            }
        )
    return out


def bench_render(
    region,
    n_frames: int,
    vmap_frames: int,
    repeats: int,
    write: bool,
    march: str = "auto",
    texture_filter: str = "trilinear",
    agl_m: float | None = None,
    keep_frames: int = 0,
) -> dict:
    """Frames at random poses 40-110 m above the default region (level ± a few degrees, any yaw), or
    all ``agl_m`` above it, kept far enough inside the region (0.8·agl_m) that every ray meets terrain.
    The poses depend on n_frames and agl_m alone, so every form renders the same frames; the first
    ``keep_frames`` of them come back on the host under "frames" (for :func:`frame_agreement`)."""
    from rfodg_jax.render import appearance, frames, raymarch, texture  # GDAL/OpenCV only where frames are made

    hf = region.heightfield()
    scene = raymarch.make_scene(hf, texture.texture_of(region))
    cam_cfg = suite.SuiteConfig.from_cfg(schema.default("sensors"), 200.0, 200.0).camera
    cam = raymarch.camera_for(cam_cfg)
    cfg = raymarch.RenderConfig.from_cfg(schema.default("render", march=march, texture_filter=texture_filter))
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = hf.bounds_m()
    m = 300.0 if agl_m is None else max(300.0, 0.8 * agl_m)
    x, y = rng.uniform(x0 + m, x1 - m, n_frames), rng.uniform(y0 + m, y1 - m, n_frames)
    agl = rng.uniform(40, 110, n_frames) if agl_m is None else np.full(n_frames, agl_m)
    z = np.asarray(height_at(hf, jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))) + agl
    r, pch, yaw = rng.normal(0, 0.05, n_frames), rng.normal(0, 0.05, n_frames), rng.uniform(0, 2 * np.pi, n_frames)
    q = rpy_to_quat_wxyz(r, pch, yaw)
    p = jnp.asarray(np.c_[x, y, z], jnp.float32)
    q = jnp.asarray(q, jnp.float32)
    looks = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n_frames,)), appearance.to_internal({}))
    keys = jax.random.split(jax.random.PRNGKey(0), n_frames)
    call = lambda: raymarch.render_frames(cfg, scene, cam, p, q, looks, keys, vmap_frames=vmap_frames)
    t0 = time.perf_counter()
    jax.block_until_ready(call())
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        last = jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    render_s = float(np.median(times))
    kept = np.asarray(last["rgb"][:keep_frames]) if keep_frames else None
    del last  # device memory back before the PNG run
    out = {
        "bench": "render",
        "batch": n_frames,
        "vmap_frames": vmap_frames,
        "march": march,
        "texture_filter": texture_filter,
        "agl_m": "40-110" if agl_m is None else agl_m,
        "compile_s": round(compile_s, 2),
        "wall_s": round(render_s, 3),
        "frames_per_s": n_frames / render_s,
    }
    if kept is not None:
        out["frames"] = kept
    if write:  # device → host copy, then PNG encoding in the job's worker pool, to a temporary folder
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            rgb = np.asarray(call()["rgb"])
            with frames.FrameWriter(d, cfg.png_workers, cfg.png_compression, max_pending=4 * n_frames) as w:
                for i in range(n_frames):
                    w.submit(f"f/frame_{i:06d}.png", rgb[i])
                w.drain()
            wall = time.perf_counter() - t0
            size = sum(f.stat().st_size for f in Path(d, "f").iterdir())
        out.update(
            {
                "render_png_wall_s": round(wall, 3),
                "render_png_frames_per_s": n_frames / wall,
                "png_kb_per_frame": size / n_frames / 1024,
                "png_workers": cfg.png_workers or os.cpu_count(),
            }
        )
    return out


def frame_agreement(ref, rgb) -> dict:
    """How far frames ``rgb`` are from ``ref`` (the same poses, another form): the largest channel
    difference in levels of 255 and the fractions of pixels within one level and identical (the
    renderer's forms are to agree within one level; docs/rendering.md)."""
    d = np.abs(ref.astype(np.int16) - rgb.astype(np.int16)).max(-1)
    return {
        "frames_compared": int(len(d)),
        "max_abs_dn": int(d.max()),
        "frac_within_1_dn": float((d <= 1).mean()),
        "frac_identical": float((d == 0).mean()),
    }


class _RssSampler:
    """Peak resident memory of a running process, sampled from /proc every 0.2 s (Linux)."""

    def __init__(self, pid: int):
        import threading

        self.pid, self.peak_mb, self._stop = pid, 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        self.peak_mb = max(self.peak_mb, int(line.split()[1]) / 1024)
            except (OSError, ValueError):
                pass
            self._stop.wait(0.2)

    def stop(self):
        self._stop.set()
        self._thread.join()


def bench_e2e(flights: int, seconds: float, overrides=(), code: Path | None = None) -> dict:
    """One ``generate.py`` job to disk in a child process. ``code``: the root of another tree (e.g.
    an earlier commit's ``rfodg_jax`` and ``scripts``) whose job to run instead, for a baseline on
    the same machine in the same run."""
    env = None
    if code is not None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")])}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "ds"
        cmd = [
            sys.executable,
            str((code / "scripts" if code is not None else Path(__file__).parent) / "generate.py"),
            f"trajectory.num_flights={flights}",
            f"trajectory.duration_s={seconds}",
            f"output.dir={out}",
            "output.progress=false",
            *overrides,
        ]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
        sampled = _RssSampler(proc.pid)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak memory, not every child's
        sampled.stop()
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            raise RuntimeError(f"generate.py failed: {proc.stderr.read().decode()[-2000:]}")
        m = json.loads((out / "manifest.json").read_text())
        size = sum(p.stat().st_size for p in (out / "shards").glob("*.parquet"))
        total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    peak_kb = usage.ru_maxrss  # includes short spikes at start-up (XLA, CUDA); the sampled figure is the working set
    rows = m["summary"]["rows"]
    cfg = m["config"]
    return {
        "bench": "e2e",
        "code": str(code) if code is not None else "this tree",
        "engine": cfg["physics"].get("engine", "mjx"),
        "overrides": list(overrides),
        "png_compression": cfg["render"]["png_compression"],
        "frames_layout": cfg["output"].get("frames", "png"),
        "frame_codec": cfg["output"].get("frame_codec"),
        "stage_s": m["summary"]["stage_s"],
        "batch": flights,
        "sim_seconds": seconds,
        "wall_s": round(wall, 2),
        "job_s": m["summary"]["wall_time_s"],
        "rows_per_s": rows / wall,
        "rows": rows,
        "frames": m["summary"]["frames"],
        "frames_per_s": m["summary"]["frames"] / wall,
        # the same over the job's time after its set-up (start-up, region, plan and compile-ahead left out)
        "rows_per_s_after_setup": rows / (m["summary"]["wall_time_s"] - m["summary"]["stage_s"]["setup"]),
        "frames_per_s_after_setup": m["summary"]["frames"]
        / (m["summary"]["wall_time_s"] - m["summary"]["stage_s"]["setup"]),
        "shard_bytes_per_row": size / rows,
        "dataset_mb": total / 2**20,
        "peak_host_mb": sampled.peak_mb,
        "ru_maxrss_mb": peak_kb / 1024,
        "peak_device_mb": m["summary"].get("device_memory_peak_mb"),
        "real_time_factor": flights * seconds / wall,
    }


def bench_stream(flights: int, seconds: float, overrides=()) -> dict:
    """The in-memory stream (``rfodg_jax.stream``, no frames) against the job's own rollout on the
    device, the same config in the same process: rows/s from the first chunk to the last (set-up
    and compilation left out), the stream's chunks consumed on the device by a jitted reduction of
    every column."""
    from hydra import compose, initialize_config_dir

    import rfodg_jax
    from rfodg_jax.job.batches import batch_chunks, physics_of
    from rfodg_jax.job.plan import plan_job
    from rfodg_jax.job.settings import Settings
    from rfodg_jax.job.stream import stream

    over = [
        f"trajectory.num_flights={flights}",
        f"trajectory.duration_s={seconds}",
        f"physics.batch_size={flights}",
        f"physics.chunk_s={seconds / 4}",  # four chunks: the first compiles and warms, three are timed
        "render.enabled=false",
        "output.progress=false",
        *overrides,
    ]
    with initialize_config_dir(config_dir=str(Path(rfodg_jax.__file__).parent / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=over)
    s = Settings.from_cfg(cfg)
    job = plan_job(s)
    model, cp = physics_of(s, job.hf)
    keys = placement.flight_keys(s.seed, job.ids)
    T = int(job.n_rows.max())
    B = sharding.round_batch(flights, None)

    def timed(chunks, use):
        t_first, n_after, last = None, 0, None
        for rows_in_chunk, item in chunks:
            last = use(item)
            if t_first is None:
                jax.block_until_ready(last)
                t_first = time.perf_counter()
            else:
                n_after += rows_in_chunk * flights
        jax.block_until_ready(last)
        return n_after / (time.perf_counter() - t_first)

    consume = jax.jit(lambda c: sum(jnp.sum(v.astype(jnp.float32)) for v in c.values()))
    roll = lambda: (
        (n, rows) for _, n, rows, _ in batch_chunks(s, model, job.hf, cp, job.trajs, keys, 0, flights, B, T)
    )
    strm = lambda: ((int(ch.columns["tx"].shape[0]), ch.columns) for ch in stream(cfg, frames=False))
    timed(roll(), lambda r: r)  # compile both
    timed(strm(), consume)
    rollout_rate = timed(roll(), lambda r: r)
    stream_rate = timed(strm(), consume)
    return {
        "bench": "stream",
        "batch": flights,
        "sim_seconds": seconds,
        "engine": s.engine,
        "overrides": list(overrides),
        "rollout_rows_per_s_on_device": rollout_rate,
        "stream_rows_per_s": stream_rate,
        "stream_fraction_of_rollout": stream_rate / rollout_rate,
    }


def scaling_grid(flights: int, seconds: float) -> list[tuple[str, float, list]]:
    """One factor at a time around a base job (flights × seconds, 1 Hz camera, 320×240):
    (factor, value, overrides) for flights, flight duration, frame rate and image size."""
    runs = [("flights", n, [f"trajectory.num_flights={n}"]) for n in (flights // 4, flights, flights * 4)]
    runs += [("duration_s", d, [f"trajectory.duration_s={d}"]) for d in (seconds / 2, seconds * 2)]
    runs += [("camera_hz", hz, [f"sensors.camera.rate_hz={hz}"]) for hz in (0.5, 2.0)]
    for w in (160, 640):
        h, f = w * 3 // 4, 277.19 * w / 320
        runs.append(
            (
                "image_px",
                w * h,
                [
                    f"sensors.camera.width={w}",
                    f"sensors.camera.height={h}",
                    f"sensors.camera.fx={f}",
                    f"sensors.camera.fy={f}",
                    f"sensors.camera.cx={w / 2}",
                    f"sensors.camera.cy={h / 2}",
                ],
            )
        )
    return runs


def _ceiling(what: str, value: float, **extra) -> dict:
    return {"bench": "ceiling", "what": what, "value": float(value), **extra}


def _shard_table(n_rows: int):
    """A table of the default shard's columns (paper's + ours, without depth and DSM columns), rows
    of 12,000-row flights with a frame name every 40th row, values shaped like real ones (smooth)."""
    import pyarrow as pa

    from rfodg_jax.dataset.columns import COLUMNS, schema

    rng = np.random.default_rng(0)
    sch = schema([c.name for c in COLUMNS if c.name not in ("depth_name", "surface_elevation")])
    cols = {}
    for f in sch:
        if f.name == "image_name":
            v = np.full(n_rows, None, object)
            idx = np.arange(0, n_rows, 40)
            v[idx] = [f"flight_{i // 12000:06d}/frame_{i % 12000 // 40:06d}.png" for i in idx]
        elif f.name == "flight_id":
            v = np.arange(n_rows) // 12000
        elif pa.types.is_boolean(f.type):
            v = np.zeros(n_rows, bool)
        elif f.name == "timestamp" or f.name.endswith("_stamp"):
            v = (np.arange(n_rows) % 12000) / 200.0
        else:
            v = np.cumsum(rng.standard_normal(n_rows) * 0.01).astype(f.type.to_pandas_dtype())
        cols[f.name] = v
    return pa.Table.from_pydict(cols, schema=sch)


def bench_ceilings(region, n_rows: int = 400_000, n_frames: int = 512) -> list[dict]:
    """What the host allows, measured here, for the end-to-end figures to be read against:
    - Parquet: one writer with each codec (and today's default dictionary encoding against plain
      numeric columns), then 1..all cores writing shards side by side (threads: pyarrow releases the GIL);
    - frames: OpenCV PNG encoding at levels 0/1/3/6 on one core and all cores, and the frame
      container's codecs (:mod:`rfodg_jax.dataset.frame_store`, when present) on all cores;
    - the raw disk: 2 GB written and fsync'ed;
    - device→host: plain ``np.asarray``, after ``copy_to_host_async``, and through a pinned host buffer."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    import pyarrow.parquet as pq

    out = []
    cores = len(os.sched_getaffinity(0))
    table = _shard_table(n_rows)
    out.append(_ceiling("shard_row_bytes_in_memory", table.nbytes / n_rows, columns=table.num_columns))
    codecs = {
        "zstd_dict": dict(compression="zstd"),  # pyarrow's defaults (dictionary on every column)
        "zstd": dict(compression="zstd", use_dictionary=["image_name"]),
        "zstd1": dict(compression="zstd", compression_level=1, use_dictionary=["image_name"]),
        "lz4": dict(compression="lz4", use_dictionary=["image_name"]),
        "none": dict(compression="none", use_dictionary=["image_name"]),
    }
    with tempfile.TemporaryDirectory() as d:
        for name, kw in codecs.items():
            p = Path(d) / f"{name}.parquet"
            t0 = time.perf_counter()
            pq.write_table(table, p, row_group_size=1 << 17, **kw)
            wall = time.perf_counter() - t0
            out.append(
                _ceiling(
                    f"parquet_{name}_rows_per_s_one_writer", n_rows / wall, bytes_per_row=p.stat().st_size / n_rows
                )
            )
            p.unlink()
        for k in sorted({1, 2, 4, 8, cores // 2, cores} - {0}):
            if k > cores:
                continue

            def one(i, kw=codecs["zstd1"]):
                pq.write_table(table, Path(d) / f"w{i}.parquet", row_group_size=1 << 17, **kw)

            with ThreadPoolExecutor(k) as pool:
                t0 = time.perf_counter()
                list(pool.map(one, range(2 * k)))
                wall = time.perf_counter() - t0
            out.append(_ceiling(f"parquet_zstd1_rows_per_s_{k}_writers", 2 * k * n_rows / wall, writers=k))
            for f in Path(d).glob("w*.parquet"):
                f.unlink()
    # real frames: crops of the default region's orthophoto, as textured as the rendered ones
    rng = np.random.default_rng(0)
    img = region.ortho_rgb
    ys = rng.integers(0, img.shape[0] - 240, n_frames)
    xs = rng.integers(0, img.shape[1] - 320, n_frames)
    frames_ = [np.ascontiguousarray(img[y : y + 240, x : x + 320]) for y, x in zip(ys, xs)]
    t0 = time.perf_counter()
    for f in frames_[:64]:
        cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    out.append(_ceiling("png_encode_frames_per_s_one_core", 64 / (time.perf_counter() - t0)))
    encoders = {
        f"png{lv}": (lambda f, lv=lv: cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, lv])[1].size)
        for lv in (0, 1, 3, 6)
    }
    try:
        from rfodg_jax.dataset import frame_store

        for codec in frame_store.CODECS:
            encoders[f"container_{codec}"] = lambda f, codec=codec: len(frame_store.encode(f, codec))
    except (ImportError, AttributeError):
        pass
    for name, enc in encoders.items():
        with ThreadPoolExecutor(cores) as pool:
            t0 = time.perf_counter()
            sizes = list(pool.map(enc, frames_))
            wall = time.perf_counter() - t0
        out.append(
            _ceiling(
                f"{name}_frames_per_s_all_cores",
                n_frames / wall,
                cores=cores,
                kb_per_frame=float(np.mean(sizes)) / 1024,
            )
        )
    with tempfile.TemporaryDirectory() as d:  # the disk itself: 2 GB in 64 MB writes, then fsync
        block = np.random.default_rng(1).integers(0, 255, 64 << 20, np.uint8).tobytes()
        t0 = time.perf_counter()
        with open(Path(d) / "raw.bin", "wb") as f:
            for _ in range(32):
                f.write(block)
            f.flush()
            os.fsync(f.fileno())
        out.append(_ceiling("disk_write_GB_per_s", 32 * len(block) / 1e9 / (time.perf_counter() - t0)))
    if jax.default_backend() != "cpu":  # on the CPU the "copy" is a view
        out += bench_device_to_host()
    return out


def bench_device_to_host(mb=(256, 2048)) -> list[dict]:
    """Device→host copy rates, GB/s: plain ``np.asarray`` (pageable memory), ``copy_to_host_async``
    then ``np.asarray``, and ``jax.device_put`` to a ``pinned_host`` buffer (then into NumPy)."""
    out = []
    for size in mb:
        x = jax.random.uniform(jax.random.PRNGKey(size), (size << 18,), jnp.float32)  # size MB
        x.block_until_ready()
        gb = x.nbytes / 1e9

        def timed(fn, reps=3):
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
            return gb / float(np.median(ts))

        out.append(_ceiling(f"device_to_host_GB_per_s_{size}MB", timed(lambda: np.asarray(x + 0)), how="np.asarray"))

        def async_copy():
            y = x + 0
            y.copy_to_host_async()
            np.asarray(y)

        out.append(_ceiling(f"device_to_host_async_GB_per_s_{size}MB", timed(async_copy), how="copy_to_host_async"))
        try:
            pinned = x.sharding.with_memory_kind("pinned_host")
            jax.block_until_ready(jax.device_put(x, pinned))
            out.append(
                _ceiling(
                    f"device_to_pinned_GB_per_s_{size}MB",
                    timed(lambda: jax.block_until_ready(jax.device_put(x, pinned))),
                    how="device_put(pinned_host)",
                )
            )
            out.append(
                _ceiling(
                    f"device_to_pinned_to_numpy_GB_per_s_{size}MB",
                    timed(lambda: np.asarray(jax.device_put(x, pinned))),
                    how="device_put(pinned_host) then np.asarray",
                )
            )
        except Exception as e:  # a backend without host memory kinds
            out.append(_ceiling(f"device_to_pinned_GB_per_s_{size}MB", float("nan"), error=str(e)[:200]))
    return out


def bench_evaluate(dataset: Path, sift_frames: int) -> dict:
    from rfodg_jax.evaluation.config import EvalConfig
    from rfodg_jax.evaluation.run import evaluate

    with tempfile.TemporaryDirectory() as d:
        cfg = EvalConfig.from_cfg(
            OmegaConf.create({"out": d, "progress": False, "sift": {"frames_per_flight": sift_frames}})
        )
        t0 = time.perf_counter()
        res = evaluate(dataset, cfg)
        wall = time.perf_counter() - t0
    m = res["metrics"]
    n = m["aggregate"]["flights"]
    rows = sum(f["alignment"]["rows_compared"] for f in m["flights"])
    i2m = m["aggregate"]["image_to_map"] or {}
    return {
        "bench": "evaluate",
        "batch": n,
        "dataset": str(dataset),
        "sift_frames_per_flight": sift_frames,
        "frames_registered": i2m.get("registered", 0),
        "frames_tried": i2m.get("frames", 0),
        "wall_s": round(wall, 2),
        "flights_per_s": n / wall,
        "rows_per_s": rows / wall,
        "projected_1000_flights_s": round(1000 * wall / n, 1),
    }


def bench_tile_switch(window_px: int, repeats: int, exact: bool = True) -> dict:
    """One terrain tile switch on a synthesized mosaic (see the module docstring)."""
    from rfodg_jax.job import tiling
    from rfodg_jax.terrain import tiles

    f, res = 4, 2.0  # 0.5 m orthophoto on a 2 m DEM
    nodes = -(-int(window_px) // f)
    side = -(-int(1.25 * nodes) // 10) * 10  # the region: 10 × 10 source tiles, a quarter wider than the window
    with tempfile.TemporaryDirectory(prefix="rfodg-tiles-") as d:
        e0, n0 = 400000.0, 2360000.0
        dem = tiles.synthesize_mosaic(d, "dem", "dem", "EPSG:32637", e0, n0, res, side, side, side // 10)
        ortho = tiles.synthesize_mosaic(
            d, "ortho", "rgb", "EPSG:32637", e0, n0, res / f, side * f, side * f, side * f // 10
        )
        layout = tiles.open_region(dem["vrt"], ortho["vrt"], ortho_resolution_m=res / f)
        window = (0, nodes, 0, nodes)
        r = tiles.bench_tile_switch(layout, window, repeats=repeats, exact=exact)
        heights = tiles.load_tile(layout, window, ortho=False)
        t0 = time.perf_counter()
        hf = tiling.window_heightfield(layout.grid, heights.surface_m, window)
        model = engines.get("mjx").build(quadrotor.QuadrotorParams(), hf, 0.005, False, z_range=(0.0, 2000.0))
        jax.block_until_ready(model)
        r["mjx_model_s"] = time.perf_counter() - t0
    r.update(bench="tile_switch", window_px=int(window_px), region_px=side * f, sources=100)
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="*", default=[64, 256, 1024])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per timing")
    ap.add_argument("--chunk-s", type=float, default=5.0)
    ap.add_argument("--contact", choices=["off", "on", "both"], default="both")
    ap.add_argument("--contact-max-batch", type=int, default=1 << 30, help="skip contact runs above this batch")
    ap.add_argument(
        "--engines",
        nargs="*",
        default=["mjx", "rigid_body"],
        choices=["mjx", "rigid_body"],
        help="physics engines for the rollout (terrain contact is MJX's only)",
    )
    ap.add_argument(
        "--rollout-variants",
        nargs="*",
        default=["default"],
        choices=ROLLOUT_VARIANTS,
        help="what the rollout flies: default (EKF + variability), no_estimator, no_variability, bare",
    )
    ap.add_argument("--breakdown", type=int, nargs="*", default=[], help="batch sizes for the per-part step costs")
    ap.add_argument("--breakdown-steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--render-batches", type=int, nargs="*", default=[64, 256], help="frame counts for the renderer")
    ap.add_argument(
        "--render-vmap", type=int, default=None, help="frames side by side (default: 1 on CPU, min(batch, 1024) on GPU)"
    )
    ap.add_argument("--no-png", action="store_true", help="renderer alone, without the PNG writing run")
    ap.add_argument(
        "--render-compare-frames", type=int, default=64, help="frames per run kept to compare the forms (0: none)"
    )
    ap.add_argument(
        "--render-march",
        nargs="*",
        default=["auto"],
        choices=["auto", "early_exit", "unrolled", "soa"],
        help="renderer forms to time (render.march): the loop forms early_exit and unrolled, soa (structure of "
        "arrays); several in one run are compared frame by frame with unrolled (or the first one)",
    )
    ap.add_argument(
        "--texture-filter",
        nargs="*",
        default=["trilinear"],
        choices=["trilinear", "bilinear"],
        help="texture filters to time (render.texture_filter)",
    )
    ap.add_argument(
        "--render-agl",
        type=float,
        nargs="*",
        default=[],
        help="heights above the terrain (m) for the renderer's frames, each its own row (default: random 40-110 m)",
    )
    ap.add_argument("--e2e", type=int, nargs="*", default=[], help="flight counts for end-to-end runs to disk")
    ap.add_argument("--e2e-seconds", type=float, default=60.0)
    ap.add_argument(
        "--e2e-set",
        nargs="*",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="extra overrides for the end-to-end runs, e.g. physics.engine=rigid_body; given several times, "
        "every flight count runs once with each group (and the ceilings are measured once for all)",
    )
    ap.add_argument(
        "--e2e-baseline",
        type=Path,
        default=None,
        metavar="DIR",
        help="also run the end-to-end jobs of another tree (DIR/rfodg_jax, DIR/scripts/generate.py, e.g. an "
        "earlier commit's `git archive`), for a baseline in the same run",
    )
    ap.add_argument(
        "--e2e-baseline-set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="overrides for the baseline's runs (keys the other tree knows)",
    )
    ap.add_argument(
        "--e2e-baseline-flights",
        type=int,
        nargs="*",
        default=None,
        help="flight counts for the baseline (default: --e2e)",
    )
    ap.add_argument(
        "--scaling",
        type=float,
        nargs=2,
        default=None,
        metavar=("FLIGHTS", "SECONDS"),
        help="end-to-end runs varying flights, duration, frame rate and image size one at a time "
        "around this base job (for scripts/plot_scaling.py)",
    )
    ap.add_argument("--stream", type=int, nargs="*", default=[], help="flight counts for the in-memory stream")
    ap.add_argument("--stream-seconds", type=float, default=20.0)
    ap.add_argument("--evaluate", type=Path, nargs="*", default=[], help="datasets to time rfodg-evaluate on")
    ap.add_argument(
        "--tile-switch",
        type=int,
        nargs="*",
        default=[],
        help="orthophoto window sides (px) for the cost of a terrain tile switch (regions larger than the device)",
    )
    ap.add_argument(
        "--tile-switch-loose", action="store_true", help="the tile switch with terrain.tile_exact=false too"
    )
    ap.add_argument("--no-ceilings", action="store_true", help="skip the host ceilings (Parquet, PNG, device→host)")
    ap.add_argument("--json", type=Path, default=Path("bench_results") / f"bench-{platform.node()}.json")
    ap.add_argument("--heightfield", type=Path, help="rollout / breakdown on a heightfield saved by --save-heightfield")
    ap.add_argument("--save-heightfield", type=Path, help="save the default region's heightfield (.npz) and exit")
    a = ap.parse_args()
    a.e2e_set = a.e2e_set or [[]]

    if a.heightfield is not None:  # a saved heightfield: no GDAL needed (a bare accelerator machine)
        region = _SavedRegion(a.heightfield)
    else:
        from rfodg_jax.terrain import default_region
        from rfodg_jax.terrain import region as terrain

        dem, ortho = default_region.ensure_default_region()
        region = terrain.load_region(dem, ortho)
    if a.save_heightfield is not None:
        hf = region.heightfield()
        leaves = {f.name: np.asarray(getattr(hf, f.name)) for f in dataclasses.fields(hf) if f.name != "surface"}
        g = region.ortho_grid
        leaves["ortho_grid"] = np.array([g.x_left_m, g.y_top_m, g.res_m, g.ny, g.nx], np.float64)
        np.savez_compressed(a.save_heightfield, **{k: v for k, v in leaves.items() if k != "cells_m"})
        return
    a.json.parent.mkdir(parents=True, exist_ok=True)

    class Results(list):  # every result is on disk as soon as it is measured (a run cut short keeps them)
        def append(self, r):
            super().append(r)
            self.save()

        def save(self):
            a.json.write_text(
                json.dumps(
                    {"device": device_name(), "jax": jax.__version__, "partial": True, "results": list(self)}, indent=1
                )
            )

    results = Results()
    modes = {"off": [False], "on": [True], "both": [False, True]}[a.contact]
    for b in a.breakdown:
        for engine in a.engines:
            for r in bench_breakdown(region, b, a.breakdown_steps, a.repeats, engine):
                results.append(r)
                print(f"  breakdown {engine} batch={b} {r['part']:20} {r['steps_per_s']:.3g} steps/s", flush=True)
    for b in a.batches:
        for engine in a.engines:
            for contact in modes:
                if contact and (b > a.contact_max_batch or engine != "mjx"):
                    continue
                for variant in a.rollout_variants:
                    r = bench_rollout(region, b, a.seconds, contact, a.chunk_s, a.repeats, engine, variant)
                    results.append(r)
                    print(
                        f"  rollout {engine} {variant} batch={b:>6} contact={contact!s:5} {r['steps_per_s']:.3g} steps/s "
                        f"({r['rows_per_s_on_device']:.3g} on the device; packed {r['rows_per_s_packed_on_device']:.3g} "
                        f"on the device, {r['rows_per_s_packed_pinned']:.3g} to pinned host memory; compile "
                        f"{r['compile_s']} s)",
                        flush=True,
                    )
    for n in a.render_batches:
        for agl in a.render_agl or [None]:
            for filt in a.texture_filter:
                # the forms' frames of these poses, compared once all have run (the reference may come last)
                ref = "unrolled" if "unrolled" in a.render_march else a.render_march[0]
                kept, runs = {}, []
                keep = a.render_compare_frames if len(set(a.render_march)) > 1 else 0
                for march in a.render_march:
                    v = a.render_vmap or (1 if jax.default_backend() == "cpu" else min(n, 1024))
                    r = bench_render(region, n, v, a.repeats, not a.no_png, march, filt, agl, keep)
                    kept[march] = r.pop("frames", None)
                    results.append(r)
                    runs.append(r)
                    print(
                        f"  render frames={n} agl={r['agl_m']} filter={filt} march={march} "
                        f"{r['frames_per_s']:.3g} frames/s, with PNG {r.get('render_png_frames_per_s', float('nan')):.3g}",
                        flush=True,
                    )
                for r in runs:
                    if keep and r["march"] != ref:
                        r.update({"vs_march": ref, **frame_agreement(kept[ref], kept[r["march"]])})
                        results.save()  # r is in results already: the JSON with the comparison
                        print(
                            f"  render filter={filt} march={r['march']} against {ref}: max {r['max_abs_dn']} levels, "
                            f"{r['frac_within_1_dn']:.4%} of pixels within 1, {r['frac_identical']:.4%} identical",
                            flush=True,
                        )
    for n in a.stream:
        for engine in a.engines:
            r = bench_stream(n, a.stream_seconds, [f"physics.engine={engine}"])
            results.append(r)
            print(
                f"  stream {engine} flights={n} {r['stream_rows_per_s']:.3g} rows/s against the rollout's "
                f"{r['rollout_rows_per_s_on_device']:.3g} ({r['stream_fraction_of_rollout']:.0%})",
                flush=True,
            )
    e2e_runs = [(n, group, None) for group in a.e2e_set for n in a.e2e]
    if a.e2e_baseline is not None:
        flights = a.e2e if a.e2e_baseline_flights is None else a.e2e_baseline_flights
        e2e_runs += [(n, a.e2e_baseline_set, a.e2e_baseline) for n in flights]
    for n, group, code in e2e_runs:
        r = bench_e2e(n, a.e2e_seconds, group, code)
        results.append(r)
        print(
            f"  e2e {r['code']} flights={n} {' '.join(group)}: {r['rows_per_s']:.3g} rows/s {r['frames_per_s']:.3g} "
            f"frames/s wall {r['wall_s']} s ({r['rows_per_s_after_setup']:.3g} rows/s, "
            f"{r['frames_per_s_after_setup']:.3g} frames/s after set-up; stages {r['stage_s']})",
            flush=True,
        )

    if a.scaling:
        base_n, base_s = int(a.scaling[0]), a.scaling[1]
        for factor, value, over in scaling_grid(base_n, base_s):
            n = next((int(o.split("=")[1]) for o in over if o.startswith("trajectory.num_flights=")), base_n)
            sec = next((float(o.split("=")[1]) for o in over if o.startswith("trajectory.duration_s=")), base_s)
            r = bench_e2e(n, sec, [*a.e2e_set[0], *over])
            r.update({"bench": "scaling", "factor": factor, "value": value})
            results.append(r)
            print(f"  scaling {factor}={value}: wall {r['wall_s']} s, peak host {r['peak_host_mb']:.0f} MB", flush=True)
        base = bench_e2e(base_n, base_s, list(a.e2e_set[0]))
        for factor in ("flights", "duration_s", "camera_hz", "image_px"):
            value = {"flights": base_n, "duration_s": base_s, "camera_hz": 1.0, "image_px": 320 * 240}[factor]
            results.append({**base, "bench": "scaling", "factor": factor, "value": value, "base": True})

    for px in a.tile_switch:
        for exact in (True, False) if a.tile_switch_loose else (True,):
            r = bench_tile_switch(px, a.repeats, exact)
            results.append(r)
            print(f"  tile switch window={px} px exact={exact}: {r['total_s']:.3g} s", flush=True)

    ceilings = {} if a.no_ceilings else {r["what"]: r for r in bench_ceilings(region)}
    for r in ceilings.values():
        results.append(r)
    for r in results:  # the end-to-end figures as a fraction of what the host allows
        if r["bench"] == "e2e" and ceilings:
            frames_key = f"png{r['png_compression']}_frames_per_s_all_cores"
            if r.get("frames_layout") == "tar":
                frames_key = f"container_{r['frame_codec']}_frames_per_s_all_cores"
            png = ceilings.get(frames_key, ceilings[f"png{r['png_compression']}_frames_per_s_all_cores"])["value"]
            writers = [v for k, v in ceilings.items() if k.startswith("parquet_zstd1_rows_per_s_")]
            pq_rate = max(w["value"] for w in writers)
            r["frames_fraction_of_ceiling"] = r["frames_per_s"] / png
            r["rows_fraction_of_parquet_ceiling"] = r["rows_per_s"] / pq_rate
            # The host's least time for this dataset: every frame encoded on all cores plus every row
            # written by the best number of Parquet writers, over the job's time after its set-up.
            r["host_floor_s"] = r["frames"] / png + r["rows"] / pq_rate
            r["fraction_of_host_ceiling"] = r["host_floor_s"] / (r["job_s"] - r["stage_s"]["setup"])
    for ds in a.evaluate:
        for k in (0, 4):
            r = bench_evaluate(ds, k)
            results.append(r)
            print(
                f"  evaluate {ds.name} sift={k}/flight {r['flights_per_s']:.3g} flights/s, 1000 flights ≈ "
                f"{r['projected_1000_flights_s']} s",
                flush=True,
            )

    dev = device_name()
    print(f"\ndevice: {dev}   jax {jax.__version__}   host cores: {len(os.sched_getaffinity(0))}")
    bd = [r for r in results if r["bench"] == "breakdown"]
    if bd:
        print(f"{'breakdown':10} {'engine':>10} {'batch':>7} {'part':>20} {'steps/s':>10} {'compile s':>9}")
        for r in bd:
            print(
                f"{'':10} {r['engine']:>10} {r['batch']:>7} {r['part']:>20} {r['steps_per_s']:>10.3g} {r['compile_s']:>9}"
            )
    print(
        f"{'bench':8} {'engine':>10} {'batch':>7} {'contact':>7} {'rows/s':>10} {'on device':>10} {'RTF':>9} {'compile s':>9} {'wall s':>7}"
    )
    for r in (r for r in results if r["bench"] in ("rollout", "e2e")):
        print(
            f"{r['bench']:8} {r.get('engine', '-'):>10} {r['batch']:>7} {r.get('terrain_contact', '-')!s:>7} "
            f"{r['rows_per_s']:>10.3g} {r.get('rows_per_s_on_device', float('nan')):>10.3g} "
            f"{r.get('real_time_factor', float('nan')):>9.3g} {r.get('compile_s', '-')!s:>9} {r['wall_s']:>7}"
        )
    for r in (r for r in results if r["bench"] == "stream"):
        print(
            f"stream   {r['engine']:>10} {r['batch']:>7}  {r['stream_rows_per_s']:.3g} rows/s to a consumer on the device, "
            f"{r['stream_fraction_of_rollout']:.0%} of the rollout's {r['rollout_rows_per_s_on_device']:.3g}"
        )
    rr = [r for r in results if r["bench"] == "render"]
    if rr:
        print(
            f"\n{'render':8} {'frames':>7} {'vmap':>5} {'AGL m':>7} {'filter':>9} {'march':>10} {'frames/s':>10} "
            f"{'+PNG f/s':>9} {'KB/frame':>8} {'compile s':>9} {'against':>9} {'max DN':>6} {'≤1 DN':>9} {'same':>9}"
        )
        for r in rr:
            vs = (
                f"{r['vs_march']:>9} {r['max_abs_dn']:>6} {r['frac_within_1_dn']:>9.4%} {r['frac_identical']:>9.4%}"
                if "vs_march" in r
                else f"{'-':>9}"
            )
            print(
                f"{'':8} {r['batch']:>7} {r['vmap_frames']:>5} {r['agl_m']!s:>7} {r['texture_filter']:>9} "
                f"{r['march']:>10} {r['frames_per_s']:>10.3g} "
                f"{r.get('render_png_frames_per_s', float('nan')):>9.3g} {r.get('png_kb_per_frame', float('nan')):>8.1f} {r['compile_s']:>9} {vs}"
            )
    if ceilings:
        print("\nhost ceilings: " + ", ".join(f"{k} {v['value']:.3g}" for k, v in ceilings.items()))
        for r in (r for r in results if "frames_fraction_of_ceiling" in r):
            print(
                f"  e2e flights={r['batch']}: frames {r['frames_fraction_of_ceiling']:.0%} of the frame ceiling, rows "
                f"{r['rows_fraction_of_parquet_ceiling']:.0%} of the Parquet ceiling; the host's least time for its "
                f"frames and rows is {r['fraction_of_host_ceiling']:.0%} of the job's time after set-up "
                f"(stages {r['stage_s']})"
            )
    ts = [r for r in results if r["bench"] == "tile_switch"]
    if ts:
        print(
            f"\n{'tile sw.':8} {'px':>6} {'exact':>5} {'DEM s':>6} {'ortho s':>7} {'hf s':>6} {'tex s':>6} {'scene s':>7} "
            f"{'put s':>6} {'MJX s':>6} {'total s':>7} {'MB':>6}"
        )
        for r in ts:
            print(
                f"{'':8} {r['window_px']:>6} {r['exact']!s:>5} {r['elevation_s']:>6.3g} {r['ortho_s']:>7.3g} "
                f"{r['heightfield_s']:>6.3g} {r['texture_s']:>6.3g} {r['scene_s']:>7.3g} {r['device_put_s']:>6.3g} "
                f"{r['mjx_model_s']:>6.3g} {r['total_s'] + r['mjx_model_s']:>7.3g} {r['device_bytes'] / 1e6:>6.0f}"
            )
    ev = [r for r in results if r["bench"] == "evaluate"]
    if ev:
        print(f"\n{'evaluate':8} {'flights':>7} {'SIFT/fl':>7} {'flights/s':>9} {'rows/s':>9} {'1000 fl s':>9}")
        for r in ev:
            print(
                f"{'':8} {r['batch']:>7} {r['sift_frames_per_flight']:>7} {r['flights_per_s']:>9.3g} {r['rows_per_s']:>9.3g} "
                f"{r['projected_1000_flights_s']:>9}"
            )
    a.json.write_text(json.dumps({"device": dev, "jax": jax.__version__, "results": list(results)}, indent=1))
    print(f"\nwrote {a.json}")


if __name__ == "__main__":
    main()
