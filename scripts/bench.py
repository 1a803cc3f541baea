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
    and render + PNG writing through the job's worker pool (frames/s on disk);
  * optionally (--e2e) the whole job to disk: rows/s and frames/s written and peak host memory;
  * optionally (--evaluate DATASET ...) rfodg-evaluate on existing datasets, with and without the
    SIFT check: flights/s and rows/s, and the projected time for 1,000 such flights.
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

from rfodg_jax.core import schema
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


def bench_rollout(
    region, batch: int, seconds: float, contact: bool, chunk_s: float, repeats: int, engine: str = "mjx"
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
        estimator=EstimatorConfig.from_cfg({}, sensors),
        variability=VariabilityConfig.from_cfg(schema.default("vehicle").variability),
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
        "batch": batch,
        "terrain_contact": contact,
        "sim_seconds": n_chunks * chunk_s,
        "compile_s": round(compile_s, 2),
        "wall_s": round(wall, 3),
        "steps_per_s": steps / wall,
        "rows_per_s": steps / wall,
        "rows_per_s_on_device": steps / dev,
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
) -> dict:
    """Frames at random poses 40-110 m above the default region (level ± a few degrees, any yaw), or
    all ``agl_m`` above it, kept far enough inside the region (0.8·agl_m) that every ray meets terrain."""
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
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    render_s = float(np.median(times))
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


def bench_e2e(flights: int, seconds: float, overrides=()) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "ds"
        cmd = [
            sys.executable,
            str(Path(__file__).with_name("generate.py")),
            f"trajectory.num_flights={flights}",
            f"trajectory.duration_s={seconds}",
            f"output.dir={out}",
            "output.progress=false",
            *overrides,
        ]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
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
        "engine": cfg["physics"].get("engine", "mjx"),
        "overrides": list(overrides),
        "png_compression": cfg["render"]["png_compression"],
        "stage_s": m["summary"]["stage_s"],
        "batch": flights,
        "sim_seconds": seconds,
        "wall_s": round(wall, 2),
        "job_s": m["summary"]["wall_time_s"],
        "rows_per_s": rows / wall,
        "rows": rows,
        "frames": m["summary"]["frames"],
        "frames_per_s": m["summary"]["frames"] / wall,
        "shard_bytes_per_row": size / rows,
        "dataset_mb": total / 2**20,
        "peak_host_mb": sampled.peak_mb,
        "ru_maxrss_mb": peak_kb / 1024,
        "peak_device_mb": m["summary"].get("device_memory_peak_mb"),
        "real_time_factor": flights * seconds / wall,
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


def bench_ceilings(region, n_rows: int = 200_000, n_frames: int = 256) -> list[dict]:
    """What the host allows, measured here: pyarrow's Parquet write rate for a table of the shards'
    schema, OpenCV's PNG encode rate for real 320×240 frames of the default region (one core and
    all cores), and the device→host copy rate."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    import pyarrow as pa
    import pyarrow.parquet as pq

    from rfodg_jax.dataset.columns import EXTRA_COLUMNS, PAPER_COLUMNS, schema

    rng = np.random.default_rng(0)
    names = [c for c in PAPER_COLUMNS + EXTRA_COLUMNS if c not in ("image_name", "depth_name")]
    sch = schema(names)
    cols = {
        f.name: (
            np.arange(n_rows) // 12000
            if f.name == "flight_id"
            else rng.random(n_rows) > 0.99
            if pa.types.is_boolean(f.type)
            else rng.standard_normal(n_rows).astype(f.type.to_pandas_dtype())
        )
        for f in sch
    }
    table = pa.Table.from_pydict(cols, schema=sch)
    out = []
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        pq.write_table(table, Path(d) / "x.parquet", compression="zstd")
        wall = time.perf_counter() - t0
    out.append({"bench": "ceiling", "what": "parquet_write_rows_per_s", "value": n_rows / wall, "columns": len(names)})
    # real frames: crops of the default region's orthophoto, as textured as the rendered ones
    img = region.ortho_rgb
    ys = rng.integers(0, img.shape[0] - 240, n_frames)
    xs = rng.integers(0, img.shape[1] - 320, n_frames)
    frames_ = [np.ascontiguousarray(img[y : y + 240, x : x + 320]) for y, x in zip(ys, xs)]
    enc = lambda f: cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]
    t0 = time.perf_counter()
    for f in frames_[:64]:
        enc(f)
    one = 64 / (time.perf_counter() - t0)
    cores = len(os.sched_getaffinity(0))
    out.append({"bench": "ceiling", "what": "png_encode_frames_per_s_one_core", "value": one})
    # all cores at each level: the job's default (1) and the cheaper or denser containers a training pipeline can
    # choose: PNG effort (render.png_compression) and raw arrays
    for level in (0, 1, 3, 6):
        with ThreadPoolExecutor(cores) as pool:
            t0 = time.perf_counter()
            sizes = list(
                pool.map(lambda f: cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].size, frames_)
            )
            out.append(
                {
                    "bench": "ceiling",
                    "what": f"png{level}_frames_per_s_all_cores",
                    "cores": cores,
                    "value": n_frames / (time.perf_counter() - t0),
                    "kb_per_frame": float(np.mean(sizes)) / 1024,
                }
            )
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        np.save(Path(d) / "frames.npy", np.stack(frames_))
        out.append(
            {
                "bench": "ceiling",
                "what": "raw_npy_frames_per_s",
                "value": n_frames / (time.perf_counter() - t0),
                "kb_per_frame": 240 * 320 * 3 / 1024,
            }
        )
    if jax.default_backend() != "cpu":  # on the CPU the "copy" is a view
        x = jnp.ones((64, 1024, 1024), jnp.float32)  # 256 MB
        x.block_until_ready()
        t0 = time.perf_counter()
        np.asarray(x)
        out.append(
            {
                "bench": "ceiling",
                "what": "device_to_host_GB_per_s",
                "value": x.nbytes / 1e9 / (time.perf_counter() - t0),
            }
        )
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
    ap.add_argument("--breakdown", type=int, nargs="*", default=[], help="batch sizes for the per-part step costs")
    ap.add_argument("--breakdown-steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--render-batches", type=int, nargs="*", default=[64, 256], help="frame counts for the renderer")
    ap.add_argument(
        "--render-vmap", type=int, default=None, help="frames side by side (default: 1 on CPU, min(batch, 1024) on GPU)"
    )
    ap.add_argument("--no-png", action="store_true", help="renderer alone, without the PNG writing run")
    ap.add_argument(
        "--render-march",
        nargs="*",
        default=["auto"],
        choices=["auto", "early_exit", "unrolled"],
        help="ray-march loop forms to time (render.march)",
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
        default=[],
        metavar="KEY=VALUE",
        help="extra overrides for every end-to-end run, e.g. physics.engine=rigid_body",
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
    ap.add_argument("--evaluate", type=Path, nargs="*", default=[], help="datasets to time rfodg-evaluate on")
    ap.add_argument("--no-ceilings", action="store_true", help="skip the host ceilings (Parquet, PNG, device→host)")
    ap.add_argument("--json", type=Path, default=Path("bench_results") / f"bench-{platform.node()}.json")
    ap.add_argument("--heightfield", type=Path, help="rollout / breakdown on a heightfield saved by --save-heightfield")
    ap.add_argument("--save-heightfield", type=Path, help="save the default region's heightfield (.npz) and exit")
    a = ap.parse_args()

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
                r = bench_rollout(region, b, a.seconds, contact, a.chunk_s, a.repeats, engine)
                results.append(r)
                print(
                    f"  rollout {engine} batch={b:>6} contact={contact!s:5} {r['steps_per_s']:.3g} steps/s "
                    f"({r['rows_per_s_on_device']:.3g} on the device; compile {r['compile_s']} s)",
                    flush=True,
                )
    for n in a.render_batches:
        for agl in a.render_agl or [None]:
            for filt in a.texture_filter:
                for march in a.render_march:
                    v = a.render_vmap or (1 if jax.default_backend() == "cpu" else min(n, 1024))
                    r = bench_render(region, n, v, a.repeats, not a.no_png, march, filt, agl)
                    results.append(r)
                    print(
                        f"  render frames={n} agl={r['agl_m']} filter={filt} march={march} "
                        f"{r['frames_per_s']:.3g} frames/s, with PNG {r.get('render_png_frames_per_s', float('nan')):.3g}",
                        flush=True,
                    )
    for n in a.e2e:
        r = bench_e2e(n, a.e2e_seconds, a.e2e_set)
        results.append(r)
        print(
            f"  e2e flights={n} {r['rows_per_s']:.3g} rows/s {r['frames_per_s']:.3g} frames/s wall {r['wall_s']} s",
            flush=True,
        )

    if a.scaling:
        base_n, base_s = int(a.scaling[0]), a.scaling[1]
        for factor, value, over in scaling_grid(base_n, base_s):
            n = next((int(o.split("=")[1]) for o in over if o.startswith("trajectory.num_flights=")), base_n)
            sec = next((float(o.split("=")[1]) for o in over if o.startswith("trajectory.duration_s=")), base_s)
            r = bench_e2e(n, sec, [*a.e2e_set, *over])
            r.update({"bench": "scaling", "factor": factor, "value": value})
            results.append(r)
            print(f"  scaling {factor}={value}: wall {r['wall_s']} s, peak host {r['peak_host_mb']:.0f} MB", flush=True)
        base = bench_e2e(base_n, base_s, list(a.e2e_set))
        for factor in ("flights", "duration_s", "camera_hz", "image_px"):
            value = {"flights": base_n, "duration_s": base_s, "camera_hz": 1.0, "image_px": 320 * 240}[factor]
            results.append({**base, "bench": "scaling", "factor": factor, "value": value, "base": True})

    ceilings = {} if a.no_ceilings else {r["what"]: r for r in bench_ceilings(region)}
    for r in ceilings.values():
        results.append(r)
    for r in results:  # the end-to-end figures as a fraction of what the host allows
        if r["bench"] == "e2e" and ceilings:
            png = ceilings[f"png{r['png_compression']}_frames_per_s_all_cores"]["value"]
            pq_rate = ceilings["parquet_write_rows_per_s"]["value"]
            r["frames_fraction_of_png_ceiling"] = r["frames_per_s"] / png
            r["rows_fraction_of_parquet_ceiling"] = r["rows_per_s"] / pq_rate
            # The host's least time for this dataset: every frame encoded on all cores plus every row
            # written by one Parquet writer, over the job's time after its set-up (terrain, placement).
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
    rr = [r for r in results if r["bench"] == "render"]
    if rr:
        print(
            f"\n{'render':8} {'frames':>7} {'vmap':>5} {'AGL m':>7} {'filter':>9} {'march':>10} {'frames/s':>10} "
            f"{'+PNG f/s':>9} {'KB/frame':>8} {'compile s':>9}"
        )
        for r in rr:
            print(
                f"{'':8} {r['batch']:>7} {r['vmap_frames']:>5} {r['agl_m']!s:>7} {r['texture_filter']:>9} "
                f"{r['march']:>10} {r['frames_per_s']:>10.3g} "
                f""
                f"{r.get('render_png_frames_per_s', float('nan')):>9.3g} {r.get('png_kb_per_frame', float('nan')):>8.1f} {r['compile_s']:>9}"
            )
    if ceilings:
        print("\nhost ceilings: " + ", ".join(f"{k} {v['value']:.3g}" for k, v in ceilings.items()))
        for r in (r for r in results if "frames_fraction_of_png_ceiling" in r):
            print(
                f"  e2e flights={r['batch']}: frames {r['frames_fraction_of_png_ceiling']:.0%} of the PNG ceiling, rows "
                f"{r['rows_fraction_of_parquet_ceiling']:.0%} of the Parquet ceiling; the host's least time for its "
                f"frames and rows is {r['fraction_of_host_ceiling']:.0%} of the job's time after set-up "
                f"(stages {r['stage_s']})"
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
