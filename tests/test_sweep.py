"""Hydra multirun sweeps through real launchers: joblib processes and submitit's local executor.
Each job writes its own dataset into its job folder, with flight ids no other job uses, and the
sweep folder gets an index over all of them."""

import json
import os
import subprocess
import sys

import pyarrow.parquet as pq
import pytest
from conftest import REPO

pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="hydra-joblib-launcher is in the dev extras")
pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="hydra-submitit-launcher is in the dev extras")

# cheap jobs: the sweep machinery is under test, not the vehicle (no filter, the nominal vehicle)
JOB = [
    "trajectory.num_flights=2",
    "trajectory.duration_s=1",
    "render.enabled=false",
    "output.progress=false",
    "estimator.enabled=false",
    "controller.feedback=truth",
    "vehicle.variability.enabled=false",
]


def sweep(tmp_path, *args):
    # the jobs share a persistent compilation cache (rfodg_jax.job.compile_cache), here a private one
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RFODG_XLA_CACHE": str(tmp_path / "xla")}
    r = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "generate.py"),
            "-m",
            *args,
            *JOB,
            f"hydra.sweep.dir={tmp_path / 'sweep'}",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    return tmp_path / "sweep", r


def check_sweep(root, n_jobs):
    index = json.loads((root / "sweep_index.json").read_text())
    assert [j["job_num"] for j in index["jobs"]] == list(range(n_jobs))
    assert index["datasets_complete"] == n_jobs and index["flight_ids_unique"] and index["flights"] == 2 * n_jobs
    rows = pq.read_table(root / "sweep_index.parquet").to_pylist()
    manifests = []
    for j in index["jobs"]:
        m = json.loads((root / j["dataset"] / "manifest.json").read_text())
        manifests.append(m)
        assert m["complete"] and m["sweep"]["job_num"] == j["job_num"] and m["sweep"]["sweep_dir"] == str(root)
        ids = [f["flight_id"] for f in m["flights"]]
        assert ids == [j["job_num"] * 1_000_000 + k for k in range(2)]  # job k: ids from k × the stride
        shard_ids = pq.read_table(root / j["dataset"] / m["shards"][0]["path"], columns=["flight_id"]).column(0)
        assert sorted(set(shard_ids.to_pylist())) == ids
        assert sorted(r["flight_id"] for r in rows if r["job_num"] == j["job_num"]) == ids
    return index, manifests


def test_joblib_sweep_writes_one_indexed_dataset_per_job(tmp_path):
    root, r = sweep(tmp_path, "hydra/launcher=local", "hydra.launcher.n_jobs=2", "seed=0,1")
    index, manifests = check_sweep(root, 2)
    assert [m["seed"] for m in manifests] == [0, 1]
    assert manifests[0]["sweep"]["overrides"][0] == "seed=0"
    assert not (tmp_path / "rfodg_output").exists()  # datasets live in the sweep, not the working folder
    assert "sweep index" in r.stdout + r.stderr
    assert any((tmp_path / "xla").iterdir())  # compiled programs were cached for later jobs and reruns


@pytest.mark.slow
def test_submitit_local_sweep(tmp_path):
    root, _ = sweep(
        tmp_path, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=15", "trajectory=circle,lemniscate"
    )
    _, manifests = check_sweep(root, 2)
    assert [{f["type"] for f in m["flights"]} for m in manifests] == [{"circle"}, {"lemniscate"}]
    assert manifests[0]["seed"] == manifests[1]["seed"] == 0  # one seed, disjoint flight ids: independent draws
