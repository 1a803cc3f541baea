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

from rfodg_jax import controller, default_region, placement, quadrotor, rollout, terrain
from rfodg_jax.heightfield import height_at
from rfodg_jax.render import appearance, frames, raymarch, texture
from rfodg_jax.sensors import suite
from rfodg_jax.sensors.mount import rpy_to_quat_wxyz

CONF = Path(__file__).resolve().parents[1] / "conf"


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}".strip(":") + f" x{jax.device_count()}"


def bench_rollout(region, batch: int, seconds: float, contact: bool, chunk_s: float, repeats: int) -> dict:
    hf = region.heightfield()
    vp = quadrotor.QuadrotorParams()
    geo = quadrotor.HfieldGeometry.from_grid(np.asarray(hf.z_m), float(hf.x0_m), float(hf.y0_m), float(hf.dx_m), float(hf.dy_m))
    _, model = quadrotor.build_model(vp, geo, 0.005, contact)
    cp = controller.make_params(vp, controller.ControllerConfig())
    trajs, _ = placement.place_flights(0, np.arange(batch), hf, placement.PlacementConfig())
    trajs = jax.tree_util.tree_map(jnp.asarray, trajs)
    n_rows = int(round(chunk_s * 200))
    sensors = suite.SuiteConfig.from_cfg(OmegaConf.load(CONF / "sensors" / "default.yaml"), 200.0, 200.0)
    kw = dict(n_rows=n_rows, substeps=1, terrain_contact=contact, sensors_cfg=sensors,
              collision_radius_m=vp.collision_radius_m, touch_tolerance_m=0.0)
    states = rollout.init_flights(model, cp, sensors, trajs, placement.flight_keys(0, np.arange(batch)))
    t0 = time.perf_counter()
    states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(0), **kw)
    jax.block_until_ready(rows)
    compile_s = time.perf_counter() - t0
    n_chunks = max(1, int(round(seconds / chunk_s)))
    times = []
    r0 = n_rows  # the clock runs on across repeats: the flights stay on their references
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_chunks):
            states, rows = rollout.simulate_chunk(model, hf, cp, trajs, states, jnp.int32(r0), **kw)
            host = jax.tree_util.tree_map(np.asarray, rows)  # include the device→host copy
            r0 += n_rows
        times.append(time.perf_counter() - t0)
    crashed = int(np.asarray(states.crashed).sum())
    wall = float(np.median(times))
    steps = batch * n_chunks * n_rows
    return {"bench": "rollout", "batch": batch, "terrain_contact": contact, "sim_seconds": n_chunks * chunk_s,
            "compile_s": round(compile_s, 2), "wall_s": round(wall, 3), "steps_per_s": steps / wall,
            "rows_per_s": steps / wall, "real_time_factor": batch * n_chunks * chunk_s / wall,
            "row_bytes_to_host": int(sum(x.nbytes for x in jax.tree_util.tree_leaves(host)) / (batch * n_rows)),
            "crashed": crashed}


def bench_render(region, n_frames: int, vmap_frames: int, repeats: int, write: bool) -> dict:
    """Frames at random poses 40-110 m above the default region (level ± a few degrees, any yaw)."""
    hf = region.heightfield()
    scene = raymarch.make_scene(hf, texture.texture_of(region))
    cam_cfg = suite.SuiteConfig.from_cfg(OmegaConf.load(CONF / "sensors" / "default.yaml"), 200.0, 200.0).camera
    cam = raymarch.camera_for(cam_cfg)
    cfg = raymarch.RenderConfig.from_cfg(OmegaConf.load(CONF / "render" / "default.yaml"))
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = hf.bounds_m()
    x, y = rng.uniform(x0 + 300, x1 - 300, n_frames), rng.uniform(y0 + 300, y1 - 300, n_frames)
    z = np.asarray(height_at(hf, jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))) + rng.uniform(40, 110, n_frames)
    r, pch, yaw = rng.normal(0, 0.05, n_frames), rng.normal(0, 0.05, n_frames), rng.uniform(0, 2 * np.pi, n_frames)
    q = rpy_to_quat_wxyz(r, pch, yaw)
    p = jnp.asarray(np.c_[x, y, z], jnp.float32)
    q = jnp.asarray(q, jnp.float32)
    looks = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n_frames,)), appearance.to_internal({}))
    keys = jax.random.split(jax.random.PRNGKey(0), n_frames)
    call = lambda: raymarch.render_frames(cfg, scene, cam, p, q, looks, keys, vmap_frames=vmap_frames)  # noqa: E731
    t0 = time.perf_counter()
    jax.block_until_ready(call())
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    render_s = float(np.median(times))
    out = {"bench": "render", "batch": n_frames, "vmap_frames": vmap_frames, "compile_s": round(compile_s, 2),
           "wall_s": round(render_s, 3), "frames_per_s": n_frames / render_s}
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
        out.update({"render_png_wall_s": round(wall, 3), "render_png_frames_per_s": n_frames / wall,
                    "png_kb_per_frame": size / n_frames / 1024, "png_workers": cfg.png_workers or os.cpu_count()})
    return out


def bench_e2e(flights: int, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "ds"
        cmd = [sys.executable, str(Path(__file__).with_name("generate.py")), f"trajectory.num_flights={flights}",
               f"trajectory.duration_s={seconds}", f"output.dir={out}", "output.progress=false"]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak memory, not every child's
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            raise RuntimeError(f"generate.py failed: {proc.stderr.read().decode()[-2000:]}")
        m = json.loads((out / "manifest.json").read_text())
        size = sum(p.stat().st_size for p in (out / "shards").glob("*.parquet"))
    peak_kb = usage.ru_maxrss
    rows = m["summary"]["rows"]
    return {"bench": "e2e", "batch": flights, "sim_seconds": seconds, "wall_s": round(wall, 2),
            "job_s": m["summary"]["wall_time_s"], "rows_per_s": rows / wall, "rows": rows,
            "frames": m["summary"]["frames"], "frames_per_s": m["summary"]["frames"] / wall,
            "shard_bytes_per_row": size / rows, "peak_host_mb": peak_kb / 1024,
            "peak_device_mb": m["summary"].get("device_memory_peak_mb"),
            "real_time_factor": flights * seconds / wall}


def bench_ceilings(region, n_rows: int = 200_000, n_frames: int = 256) -> list[dict]:
    """What the host allows, measured here: pyarrow's Parquet write rate for a table of the shards'
    schema, OpenCV's PNG encode rate for real 320×240 frames of the default region (one core and
    all cores), and the device→host copy rate."""
    import cv2
    import pyarrow as pa
    import pyarrow.parquet as pq
    from concurrent.futures import ThreadPoolExecutor

    from rfodg_jax.columns import PAPER_COLUMNS, EXTRA_COLUMNS, schema

    rng = np.random.default_rng(0)
    names = [c for c in PAPER_COLUMNS + EXTRA_COLUMNS if c not in ("image_name", "depth_name")]
    sch = schema(names)
    cols = {f.name: (np.arange(n_rows) // 12000 if f.name == "flight_id" else
                     rng.random(n_rows) > 0.99 if pa.types.is_boolean(f.type) else
                     rng.standard_normal(n_rows).astype(f.type.to_pandas_dtype())) for f in sch}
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
    frames_ = [np.ascontiguousarray(img[y:y + 240, x:x + 320]) for y, x in zip(ys, xs)]
    enc = lambda f: cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]  # noqa: E731  the job's default level
    t0 = time.perf_counter()
    for f in frames_[:64]:
        enc(f)
    one = 64 / (time.perf_counter() - t0)
    cores = len(os.sched_getaffinity(0))
    with ThreadPoolExecutor(cores) as pool:
        t0 = time.perf_counter()
        list(pool.map(enc, frames_))
        allc = n_frames / (time.perf_counter() - t0)
    out.append({"bench": "ceiling", "what": "png_encode_frames_per_s_one_core", "value": one})
    out.append({"bench": "ceiling", "what": "png_encode_frames_per_s_all_cores", "value": allc, "cores": cores})
    # the cheaper containers a training pipeline can choose: PNG effort (render.png_compression) and raw arrays
    for level in (0, 3, 6):
        with ThreadPoolExecutor(cores) as pool:
            t0 = time.perf_counter()
            sizes = list(pool.map(lambda f: cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].size, frames_))
            out.append({"bench": "ceiling", "what": f"png{level}_frames_per_s_all_cores",
                        "value": n_frames / (time.perf_counter() - t0), "kb_per_frame": float(np.mean(sizes)) / 1024})
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        np.save(Path(d) / "frames.npy", np.stack(frames_))
        out.append({"bench": "ceiling", "what": "raw_npy_frames_per_s", "value": n_frames / (time.perf_counter() - t0),
                    "kb_per_frame": 240 * 320 * 3 / 1024})
    if jax.default_backend() != "cpu":  # on the CPU the "copy" is a view
        x = jnp.ones((64, 1024, 1024), jnp.float32)  # 256 MB
        x.block_until_ready()
        t0 = time.perf_counter()
        np.asarray(x)
        out.append({"bench": "ceiling", "what": "device_to_host_GB_per_s", "value": x.nbytes / 1e9 / (time.perf_counter() - t0)})
    return out


def bench_evaluate(dataset: Path, sift_frames: int) -> dict:
    from rfodg_jax.evaluate.config import EvalConfig
    from rfodg_jax.evaluate.run import evaluate

    with tempfile.TemporaryDirectory() as d:
        cfg = EvalConfig.from_cfg(OmegaConf.create({"out": d, "progress": False,
                                                    "sift": {"frames_per_flight": sift_frames}}))
        t0 = time.perf_counter()
        res = evaluate(dataset, cfg)
        wall = time.perf_counter() - t0
    m = res["metrics"]
    n = m["aggregate"]["flights"]
    rows = sum(f["alignment"]["rows_compared"] for f in m["flights"])
    i2m = m["aggregate"]["image_to_map"] or {}
    return {"bench": "evaluate", "batch": n, "dataset": str(dataset), "sift_frames_per_flight": sift_frames,
            "frames_registered": i2m.get("registered", 0), "frames_tried": i2m.get("frames", 0), "wall_s": round(wall, 2),
            "flights_per_s": n / wall, "rows_per_s": rows / wall, "projected_1000_flights_s": round(1000 * wall / n, 1)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="*", default=[64, 256, 1024])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per timing")
    ap.add_argument("--chunk-s", type=float, default=5.0)
    ap.add_argument("--contact", choices=["off", "on", "both"], default="both")
    ap.add_argument("--contact-max-batch", type=int, default=1 << 30, help="skip contact runs above this batch")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--render-batches", type=int, nargs="*", default=[64, 256], help="frame counts for the renderer")
    ap.add_argument("--render-vmap", type=int, default=None,
                    help="frames side by side (default: 1 on CPU, min(batch, 1024) on GPU)")
    ap.add_argument("--no-png", action="store_true", help="renderer alone, without the PNG writing run")
    ap.add_argument("--e2e", type=int, nargs="*", default=[], help="flight counts for end-to-end runs to disk")
    ap.add_argument("--e2e-seconds", type=float, default=60.0)
    ap.add_argument("--evaluate", type=Path, nargs="*", default=[], help="datasets to time rfodg-evaluate on")
    ap.add_argument("--no-ceilings", action="store_true", help="skip the host ceilings (Parquet, PNG, device→host)")
    ap.add_argument("--json", type=Path, default=Path("bench_results") / f"bench-{platform.node()}.json")
    a = ap.parse_args()

    dem, ortho = default_region.ensure_default_region()
    region = terrain.load_region(dem, ortho)
    results = []
    modes = {"off": [False], "on": [True], "both": [False, True]}[a.contact]
    for b in a.batches:
        for contact in modes:
            if contact and b > a.contact_max_batch:
                continue
            r = bench_rollout(region, b, a.seconds, contact, a.chunk_s, a.repeats)
            results.append(r)
            print(f"  rollout batch={b:>6} contact={contact!s:5} {r['steps_per_s']:.3g} steps/s "
                  f"(compile {r['compile_s']} s)", flush=True)
    for n in a.render_batches:
        v = a.render_vmap or (1 if jax.default_backend() == "cpu" else min(n, 1024))
        r = bench_render(region, n, v, a.repeats, not a.no_png)
        results.append(r)
        print(f"  render frames={n} {r['frames_per_s']:.3g} frames/s, with PNG {r.get('render_png_frames_per_s', float('nan')):.3g}",
              flush=True)
    for n in a.e2e:
        r = bench_e2e(n, a.e2e_seconds)
        results.append(r)
        print(f"  e2e flights={n} {r['rows_per_s']:.3g} rows/s {r['frames_per_s']:.3g} frames/s wall {r['wall_s']} s", flush=True)

    ceilings = {} if a.no_ceilings else {r["what"]: r for r in bench_ceilings(region)}
    results += list(ceilings.values())
    for r in results:  # the end-to-end figures as a fraction of what the host allows
        if r["bench"] == "e2e" and ceilings:
            r["frames_fraction_of_png_ceiling"] = r["frames_per_s"] / ceilings["png_encode_frames_per_s_all_cores"]["value"]
            r["rows_fraction_of_parquet_ceiling"] = r["rows_per_s"] / ceilings["parquet_write_rows_per_s"]["value"]
    for ds in a.evaluate:
        for k in (0, 4):
            r = bench_evaluate(ds, k)
            results.append(r)
            print(f"  evaluate {ds.name} sift={k}/flight {r['flights_per_s']:.3g} flights/s, 1000 flights ≈ "
                  f"{r['projected_1000_flights_s']} s", flush=True)

    dev = device_name()
    print(f"\ndevice: {dev}   jax {jax.__version__}   host cores: {len(os.sched_getaffinity(0))}")
    print(f"{'bench':8} {'batch':>7} {'contact':>7} {'steps/s':>10} {'rows/s':>10} {'RTF':>9} {'compile s':>9} {'wall s':>7}")
    for r in (r for r in results if r["bench"] not in ("render", "evaluate", "ceiling")):
        print(f"{r['bench']:8} {r['batch']:>7} {str(r.get('terrain_contact', '-')):>7} {r.get('steps_per_s', float('nan')):>10.3g} "
              f"{r['rows_per_s']:>10.3g} {r.get('real_time_factor', float('nan')):>9.3g} {r.get('compile_s', '-')!s:>9} {r['wall_s']:>7}")
    rr = [r for r in results if r["bench"] == "render"]
    if rr:
        print(f"\n{'render':8} {'frames':>7} {'vmap':>5} {'frames/s':>10} {'+PNG f/s':>9} {'KB/frame':>8} {'compile s':>9}")
        for r in rr:
            print(f"{'':8} {r['batch']:>7} {r['vmap_frames']:>5} {r['frames_per_s']:>10.3g} "
                  f"{r.get('render_png_frames_per_s', float('nan')):>9.3g} {r.get('png_kb_per_frame', float('nan')):>8.1f} {r['compile_s']:>9}")
    if ceilings:
        print("\nhost ceilings: " + ", ".join(f"{k} {v['value']:.3g}" for k, v in ceilings.items()))
        for r in (r for r in results if "frames_fraction_of_png_ceiling" in r):
            print(f"  e2e flights={r['batch']}: frames {r['frames_fraction_of_png_ceiling']:.0%} of the PNG ceiling, rows "
                  f"{r['rows_fraction_of_parquet_ceiling']:.0%} of the Parquet ceiling")
    ev = [r for r in results if r["bench"] == "evaluate"]
    if ev:
        print(f"\n{'evaluate':8} {'flights':>7} {'SIFT/fl':>7} {'flights/s':>9} {'rows/s':>9} {'1000 fl s':>9}")
        for r in ev:
            print(f"{'':8} {r['batch']:>7} {r['sift_frames_per_flight']:>7} {r['flights_per_s']:>9.3g} {r['rows_per_s']:>9.3g} "
                  f"{r['projected_1000_flights_s']:>9}")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps({"device": dev, "jax": jax.__version__, "results": results}, indent=1))
    print(f"\nwrote {a.json}")


if __name__ == "__main__":
    main()
