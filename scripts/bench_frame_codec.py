"""Frame codecs on the host against GPU-side encoding with NVIDIA nvCOMP, on real frames.

``output.frames=tar`` stores each frame as a ``zstd`` member: zstd (level 1) of the ``.npy`` file
of its Up-filtered rows (:mod:`rfodg_jax.dataset.frame_store`). On one H100 host the bare codec
keeps up with about 8e3 RGB frames/s on all 16 cores, so frames to disk at 1e4 frames/s would need
more than the host has. nvCOMP, NVIDIA's maintained GPU compression library (``pip install
nvidia-nvcomp-cu12``, or ``-cu13`` for a CUDA 13 JAX; its zstd writes standard RFC 8878 frames),
can compress on the device, so that only the compressed bytes cross to the host. This script
measures both on the same frames:

* host: the project's ``encode_zstd`` and PNG level 1, one thread and all cores;
* device (when nvCOMP and a CUDA device are there): the Up filter and the ``.npy`` header made by
  JAX on the device, nvCOMP's batched zstd over every frame of a batch, and the compressed bytes
  to host memory, each timed; then every member decoded by the project's reader
  (``frame_store.decode_zstd``) and compared with its frame, and whether the zstd frames declare
  their decoded size (the dataset's format asks it, docs/dataset.md).

It imports no physics (no MuJoCo, no rasterio): it runs wherever JAX, NumPy, pyarrow, OpenCV and
Hydra are. Frames come from a dataset's PNGs or an ``.npz`` of them (``--save-frames`` writes
one)::

    python scripts/bench_frame_codec.py --frames rfodg_output/default --save-frames frames.npz
    python scripts/bench_frame_codec.py --frames frames.npz --batches 1024 4096 --json out.json

It prints a table and writes JSON; nothing here is a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from rfodg_jax.dataset import frame_store


def load_frames(src: Path, limit: int) -> np.ndarray:
    """(n, H, W, 3) uint8 RGB frames: an .npz written by --save-frames, or ``limit`` of a dataset's
    PNGs spread evenly over its flights."""
    if src.suffix == ".npz":
        with np.load(src) as z:
            return z["frames"][:limit]
    pngs = sorted(src.glob("data_recordings/flight_*/frame_*.png"))
    pngs = [pngs[i] for i in sorted({int(k) for k in np.linspace(0, len(pngs) - 1, min(limit, len(pngs)))})]
    if not pngs:
        raise SystemExit(f"{src}: no data_recordings/flight_*/frame_*.png (a dataset with output.frames=png)")
    return np.stack([frame_store.decode_png(p.read_bytes(), str(p)) for p in pngs])


def timed(fn, repeats: int) -> float:
    """The best of ``repeats`` wall times of fn(), s."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def host_rates(frames: np.ndarray, n: int, repeats: int) -> list[dict]:
    """frames/s of the host codecs over n frames (the sample cycled), one thread and all cores."""
    batch = [frames[i % len(frames)] for i in range(n)]
    cores = os.cpu_count() or 1
    out = []
    for name, enc in [
        ("zstd (Up, level 1)", frame_store.encode_zstd),
        ("png level 1", lambda f: frame_store.encode_png(f, 1)),
    ]:
        size = float(np.mean([frame_store._nbytes(enc(f)) for f in frames]))
        one = timed(lambda: [enc(f) for f in batch], repeats)
        with ThreadPoolExecutor(cores) as pool:
            step = -(-n // (4 * cores))
            groups = [batch[i : i + step] for i in range(0, n, step)]
            allc = timed(lambda: list(pool.map(lambda g: [enc(f) for f in g], groups)), repeats)
        out.append(
            {
                "codec": name,
                "frames": n,
                "bytes_per_frame": size,
                "frames_per_s_1_thread": n / one,
                "frames_per_s_all_cores": n / allc,
                "cores": cores,
            }
        )
    return out


def device_rates(frames: np.ndarray, batches: list[int], repeats: int, chunk_kib: int) -> dict:
    """nvCOMP zstd of the frames' .npy-of-Up-rows on the device; {"skipped": why} without one."""
    try:
        from nvidia import nvcomp
    except ImportError as e:
        return {"skipped": f"nvCOMP is not installed (pip install nvidia-nvcomp-cu12, or -cu13 for a CUDA 13 JAX): {e}"}
    import jax
    import jax.numpy as jnp

    gpus = [d for d in jax.devices() if d.platform == "gpu"]
    if not gpus:
        return {"skipped": f"no CUDA device (JAX sees {jax.devices()})"}
    H, W, C = frames.shape[1:]
    header = np.frombuffer(frame_store._npy_header(np.dtype(np.uint8), (H, W, C)), np.uint8)
    L = len(header) + H * W * C
    try:
        codec = nvcomp.Codec(
            algorithm="Zstd",
            bitstream_kind=nvcomp.BitstreamKind.RAW,
            uncomp_chunk_size=max(chunk_kib * 1024, L),
        )
    except Exception as e:  # e.g. an nvCOMP built for another CUDA than JAX's
        return {"skipped": f"nvCOMP's zstd codec could not be made: {type(e).__name__}: {e}"}
    align = max(16, int(codec.get_required_compression_alignment()))
    stride = -(-L // align) * align

    @jax.jit
    def npy_of_up(f):
        """(n, stride) uint8: each frame's .npy file (header, then its Up-filtered rows), padded."""
        up = jnp.concatenate([f[:, :1], f[:, 1:] - f[:, :-1]], axis=1)  # uint8 wraps mod 256
        n = f.shape[0]
        body = up.reshape(n, -1)
        hdr = jnp.broadcast_to(jnp.asarray(header), (n, len(header)))
        pad = jnp.zeros((n, stride - L), jnp.uint8)
        return jnp.concatenate([hdr, body, pad], axis=1)

    res = {
        "device": str(gpus[0].device_kind),
        "nvcomp": getattr(nvcomp, "__version__", "?"),
        "chunk_bytes": max(chunk_kib * 1024, L),
        "runs": [],
    }
    for n in batches:
        try:
            res["runs"].append(_device_run(codec, npy_of_up, frames, n, stride, L, gpus[0], repeats))
        except Exception as e:  # a batch nvCOMP refuses (or out of memory): recorded, the rest still run
            res["runs"].append({"frames": n, "error": f"{type(e).__name__}: {e}"})
    return res


def _device_run(codec, npy_of_up, frames, n, stride, L, gpu, repeats) -> dict:
    import jax
    from nvidia import nvcomp

    dev = jax.device_put(np.stack([frames[i % len(frames)] for i in range(n)]), gpu)
    buf = npy_of_up(dev).block_until_ready()
    offsets, sizes = [i * stride for i in range(n)], [L] * n

    def encode():
        enc = codec.encode(nvcomp.as_arrays(buf, offsets, sizes))
        _ = enc.buffer_sizes  # waits for the work (nvCOMP's docs: like indexing the batch)
        return enc

    def to_host(enc):
        h = enc.cpu()
        return [np.asarray(h[i]).view(np.uint8).tobytes() for i in range(n)]

    members = to_host(encode())  # warm-up: nvCOMP's scratch, the jit
    t_filter = timed(lambda: npy_of_up(dev).block_until_ready(), repeats)
    t_encode = timed(encode, repeats)
    enc = encode()
    t_host = timed(lambda: to_host(enc), repeats)
    t_all = timed(lambda: to_host(encode()), repeats)
    # every member through the dataset's reader, against its frame
    bad = sum(
        not np.array_equal(frame_store.decode_zstd(m, f"gpu member {i}"), frames[i % len(frames)])
        for i, m in enumerate(members)
    )
    return {
        "frames": n,
        "bytes_per_frame": float(np.mean([len(m) for m in members])),
        "filter_s": t_filter,
        "encode_s": t_encode,
        "to_host_s": t_host,
        "encode_and_host_s": t_all,
        "frames_per_s_encode": n / t_encode,
        "frames_per_s_encode_and_host": n / t_all,
        "frames_per_s_filter_encode_host": n / (t_filter + t_all),
        "decoded_equal": n - bad,
        "declare_content_size": sum(frame_store._zstd_content_size(m) == L for m in members),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=Path, required=True, help="a dataset folder (PNG frames) or an .npz")
    ap.add_argument("--limit", type=int, default=64, help="frames read from --frames")
    ap.add_argument("--save-frames", type=Path, help="write the frames read as an .npz and exit")
    ap.add_argument("--host-frames", type=int, default=512, help="frames per host timing")
    ap.add_argument("--batches", type=int, nargs="*", default=[1024, 4096], help="frames per device batch")
    ap.add_argument("--chunk-kib", type=int, default=256, help="nvCOMP's uncompressed chunk (≥ one frame)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-host", action="store_true")
    ap.add_argument("--json", type=Path, default=Path("bench_results") / f"frame-codec-{platform.node()}.json")
    a = ap.parse_args()
    frames = load_frames(a.frames, a.limit)
    if a.save_frames:
        np.savez_compressed(a.save_frames, frames=frames)
        print(f"{len(frames)} frames {frames.shape[1:]} → {a.save_frames}")
        return
    out = {"frames_sample": len(frames), "shape": list(frames.shape[1:]), "host": platform.node()}
    if not a.no_host:
        out["host_codecs"] = host_rates(frames, a.host_frames, a.repeats)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1))  # the host half kept if the device half fails
    out["device"] = device_rates(frames, a.batches, a.repeats, a.chunk_kib)
    print(f"{len(frames)} real frames {frames.shape[1:]}, cycled")
    print(f"{'codec':38s} {'frames':>7s} {'KB/frame':>9s} {'1 thread':>10s} {'all cores':>10s}")
    for r in out.get("host_codecs", []):
        print(
            f"{'host ' + r['codec']:38s} {r['frames']:7d} {r['bytes_per_frame'] / 1e3:9.1f} "
            f"{r['frames_per_s_1_thread']:10.0f} {r['frames_per_s_all_cores']:10.0f}"
        )
    d = out["device"]
    if "skipped" in d:
        print("device: skipped:", d["skipped"])
    else:
        head = f"device nvCOMP zstd ({d['device']})"
        print(f"{head:38s} {'frames':>7s} {'KB/frame':>9s} {'encode':>10s} {'+to host':>10s}")
        for r in d["runs"]:
            if "error" in r:
                print(f"{'':38s} {r['frames']:7d} error: {r['error']}")
                continue
            print(
                f"{'':38s} {r['frames']:7d} {r['bytes_per_frame'] / 1e3:9.1f} {r['frames_per_s_encode']:10.0f} "
                f"{r['frames_per_s_encode_and_host']:10.0f}   decoded equal {r['decoded_equal']}/{r['frames']}, "
                f"size declared {r['declare_content_size']}/{r['frames']}"
            )
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1))
    print("→", a.json)


if __name__ == "__main__":
    main()
