"""The default region on a fresh machine, DEM first (issue 21): the plan is made on the DEM's heights
while the orthophoto is made on a background thread; the region, its cache files and the cache's
atomic protocol are those of the synchronous path. On a small stand-in for the region (the module's
shape shrunk), so no job runs and nothing large is made."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from rfodg_jax.core.errors import TerrainError
from rfodg_jax.job import plan
from rfodg_jax.job.settings import TerrainSource
from rfodg_jax.terrain import default_region


@pytest.fixture
def small_region(monkeypatch):
    """The default region shrunk to 40 × 24 source pixels (its code unchanged)."""
    monkeypatch.setattr(default_region, "WIDTH", 40)
    monkeypatch.setattr(default_region, "HEIGHT", 24)


def _source(base) -> TerrainSource:
    return TerrainSource(dem=None, ortho=None, resolution_m=None, ortho_resolution_m=1.0, relief_resolution_m=None,
                         cache_dir=str(base))  # fmt: skip


def _left(base) -> list[str]:
    return sorted(p.name for p in Path(base).iterdir())


def _assert_regions_equal(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


def test_dem_first_region_is_the_synchronous_one(small_region, tmp_path):
    sync_dem, sync_ortho = default_region.ensure_default_region(tmp_path / "sync")
    base = tmp_path / "ahead"
    pending = default_region.begin_default_region(base)
    cache = default_region.cache_dir(base)
    assert pending.dem.is_file() and pending.dem.read_bytes() == sync_dem.read_bytes()  # readable at once
    src = _source(base)
    pending.start(then=lambda dem, ortho: plan._load(src, dem, ortho))
    job = plan.JobPlan(plan._load_heights(src, pending), None, None, None, {}, None, [], None, None, pending=pending)
    assert job.region.ortho_rgb is None
    assert not cache.exists()  # nothing in the cache until both files are complete and moved
    job = plan.complete_terrain(job)
    assert job.pending is None and _left(base) == [cache.name]  # the temporary folder moved
    for name in (default_region.DEM_NAME, default_region.ORTHO_NAME, "complete.json"):
        assert (cache / name).read_bytes() == (sync_dem.parent / name).read_bytes(), name
    assert default_region.ensure_default_region(base) == pending.final  # cached now
    # the region is load_terrain's on the cached files: pixels, grids, paths and records
    _assert_regions_equal(job.region, plan.load_terrain(src))
    assert default_region.begin_default_region(base) is None  # a cached region takes the old path


def test_failed_orthophoto_leaves_no_cache(small_region, tmp_path, monkeypatch):
    def broken(dem, res, k, rows_done=None):
        rows_done(0, np.zeros((4, dem.shape[1] * k, 3), np.uint8))  # a strip written, then a failure
        raise RuntimeError("boom")

    monkeypatch.setattr(default_region, "synthetic_ortho", broken)
    pending = default_region.begin_default_region(tmp_path)
    pending.start()
    with pytest.raises(TerrainError, match=r"orthophoto.*RuntimeError: boom"):
        pending.result()
    assert _left(tmp_path) == []  # neither a cache folder nor the temporary one
    with pytest.raises(TerrainError):
        pending.result()  # still the error (not a cache that is not there)


def test_abandoned_generation_leaves_no_cache(small_region, tmp_path):
    pending = default_region.begin_default_region(tmp_path)
    pending.start()
    pending.abandon()
    assert _left(tmp_path) == []
    plan.abandon_terrain(None)  # a job that failed before it had a plan


def test_killed_generation_never_looks_complete(small_region, tmp_path):
    """A process killed mid-generation leaves its temporary folder (the DEM in it): never read as the cache."""
    pending = default_region.begin_default_region(tmp_path)  # the DEM written, then "killed"
    assert not default_region.cache_dir(tmp_path).exists()
    again = default_region.begin_default_region(tmp_path)  # the next run generates afresh
    assert again is not None and again.tmp != pending.tmp
    again.abandon()
    pending.abandon()


# --- XLA's CPU code at LLVM level 1 where JAX can only use the CPU (core/_xla_flags.py) -------------

FLAGS_FILE = Path(__file__).resolve().parents[1] / "rfodg_jax" / "core" / "_xla_flags.py"


def _flags_chosen(tmp_path, env_extra: dict, plugin: str | None = None) -> str:
    """XLA_FLAGS after the flags module runs in a fresh interpreter without site-packages (loaded
    from its file, so nothing else of the package or JAX is imported); ``plugin``: a stand-in module
    of the ``jax_plugins`` namespace, as a JAX GPU plugin installs one."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "XLA_FLAGS", "PYTHONPATH")}
    if plugin is not None:
        (tmp_path / "jax_plugins" / plugin).mkdir(parents=True)
        (tmp_path / "jax_plugins" / plugin / "__init__.py").write_text("")
        env["PYTHONPATH"] = str(tmp_path)
    env.update(env_extra)
    code = (
        "import importlib.util, os; "
        f"s = importlib.util.spec_from_file_location('f', {str(FLAGS_FILE)!r}); "
        "s.loader.exec_module(importlib.util.module_from_spec(s)); print(os.environ['XLA_FLAGS'])"
    )
    # -S: no site-packages, so only the stand-in (not a plugin this machine may have) is seen
    r = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_llvm_level_1_only_where_jax_can_only_use_the_cpu(tmp_path):
    level1 = "--xla_backend_optimization_level=1"
    assert level1 in _flags_chosen(tmp_path / "a", {"JAX_PLATFORMS": "cpu"})
    assert level1 not in _flags_chosen(tmp_path / "b", {"JAX_PLATFORMS": "cuda"})
    assert level1 not in _flags_chosen(tmp_path / "c", {"JAX_PLATFORMS": "cuda,cpu"})
    # no JAX_PLATFORMS: a CUDA or ROCm plugin installed means a GPU may be used
    assert level1 not in _flags_chosen(tmp_path / "d", {}, plugin="xla_cuda13")
    assert level1 not in _flags_chosen(tmp_path / "e", {}, plugin="xla_rocm")
    assert level1 in _flags_chosen(tmp_path / "f", {}, plugin="some_other_plugin")
    # a user's own level is kept
    own = _flags_chosen(tmp_path / "g", {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_backend_optimization_level=3"})
    assert "--xla_backend_optimization_level=3" in own and level1 not in own


@pytest.mark.slow
def test_llvm_level_1_writes_the_same_dataset_as_level_3(tmp_path):
    """The flag changes how LLVM optimises, not what XLA computes: a small job with frames (and the
    closed loop on the onboard EKF, which amplifies any last-bit difference) writes the same shards
    and the same PNGs, byte for byte, at LLVM level 1 (the CPU default) and level 3."""
    import json
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    job = ["trajectory.num_flights=3", "trajectory.duration_s=4", "output.progress=false", "sensors.camera.rate_hz=2"]
    out = {}
    for level in ("1", "3"):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env.update(JAX_PLATFORMS="cpu", RFODG_XLA_CACHE="0", XLA_FLAGS=f"--xla_backend_optimization_level={level}")
        out[level] = tmp_path / f"o{level}"
        r = subprocess.run(
            [sys.executable, str(repo / "scripts" / "generate.py"), *job, f"output.dir={out[level]}"],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
    m1, m3 = (json.loads((out[k] / "manifest.json").read_text()) for k in ("1", "3"))
    assert [s["sha256"] for s in m1["shards"]] == [s["sha256"] for s in m3["shards"]]
    pngs = sorted(p.relative_to(out["1"]) for p in (out["1"] / "data_recordings").rglob("*.png"))
    assert len(pngs) == m1["summary"]["frames"] > 0
    for p in pngs:
        assert (out["1"] / p).read_bytes() == (out["3"] / p).read_bytes(), p


def test_the_job_process_freezes_its_modules_once_and_still_collects_cycles():
    """``rfodg-generate`` moves the imported modules' objects out of the garbage collector's reach
    and collects less often (job/cli.collect_less): once a process, and garbage in reference
    cycles is still collected. In a process of its own, not to change pytest's collector."""
    import json
    import subprocess
    import sys

    code = """
import gc, json, weakref
import rfodg_jax.job.generate
from rfodg_jax.job import cli
before = gc.get_freeze_count()
cli.collect_less()
first, threshold = gc.get_freeze_count(), gc.get_threshold()
junk = [object() for _ in range(1000)]
cli.collect_less()  # a sweep's next job in the same process
second = gc.get_freeze_count()
class Node: pass
a = Node(); a.me = a; alive = weakref.ref(a); del a
gc.collect()
print(json.dumps([before, first, second, threshold[0], alive() is None]))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    before, first, second, gen0, cycle_freed = json.loads(r.stdout.strip().splitlines()[-1])
    assert before == 0 and first > 100_000  # JAX's, MJX's... objects, all of them
    assert second == first  # not frozen again: the first job's objects stay collectable
    assert gen0 >= 10_000
    assert cycle_freed
