"""Hydra multirun sweeps: one self-contained dataset per job, and an index over the sweep.

In a ``-m`` sweep each job writes its dataset into its own Hydra job folder,
``hydra.sweep.dir/hydra.sweep.subdir`` (unless ``output.dir`` is given on the command line). Its
flight ids start at ``job number × output.sweep_flight_id_stride``, so no two jobs share a flight id;
every draw derives from (seed, flight_id), so jobs are independent even at one seed. The dataset's
manifest records the job (number, overrides, sweep folder). ``sweep_index.json`` and
``sweep_index.parquet`` (one row per flight) in the sweep folder list every job's dataset. Each job
rewrites them when it finishes, under a file lock, from the manifests on disk. Hydra's
``on_multirun_end`` callback writes them once more when the launcher returns, so the index is
complete whichever launcher ran the jobs (joblib processes, submitit on SLURM).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict

from rfodg_jax.core.errors import ConfigError
from rfodg_jax.dataset.atomic import atomic_path, write_json_atomic

log = logging.getLogger("rfodg_jax")
INDEX_JSON = "sweep_index.json"
INDEX_PARQUET = "sweep_index.parquet"


def _overridden(task_overrides, key: str) -> bool:
    return any(o.lstrip("+~").split("=", 1)[0] == key for o in task_overrides)


def prepare_job(cfg: DictConfig, hydra_cfg) -> dict:
    """For a multirun job: point output.dir at the job's folder and offset its flight ids
    (each unless the command line sets it); returns the manifest's ``sweep`` record."""
    task = list(hydra_cfg.overrides.task)
    num = int(hydra_cfg.job.num)
    stride = int(cfg.output.get("sweep_flight_id_stride", 1_000_000))
    with open_dict(cfg):
        if not _overridden(task, "output.dir"):
            cfg.output.dir = str(hydra_cfg.runtime.output_dir)
        if not _overridden(task, "trajectory.first_flight_id"):
            n = int(cfg.trajectory.num_flights)
            if n > stride:
                raise ConfigError(
                    f"a sweep job of {n} flights needs output.sweep_flight_id_stride ≥ {n} (it is {stride})"
                )
            cfg.trajectory.first_flight_id = int(cfg.trajectory.get("first_flight_id", 0)) + num * stride
    return {
        "job_num": num,
        "sweep_dir": str(Path(hydra_cfg.sweep.dir).resolve()),
        "overrides": task,
        "launcher": OmegaConf.select(hydra_cfg, "launcher._target_"),
    }


def _job_records(sweep_dir: Path):
    for man in sorted(sweep_dir.glob("*/manifest.json")):
        try:
            m = json.loads(man.read_text())
        except ValueError:
            continue  # a job writing its manifest right now; its own finish rewrites the index
        if "sweep" not in m:
            continue
        yield man.parent, m


def write_index(sweep_dir) -> Path:
    """Rewrite the sweep folder's index from the datasets' manifests (under a lock)."""
    sweep_dir = Path(sweep_dir).resolve()
    sweep_dir.mkdir(parents=True, exist_ok=True)
    with open(sweep_dir / ".sweep_index.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        jobs, rows = [], []
        for folder, m in _job_records(sweep_dir):
            rel = os.path.relpath(folder, sweep_dir)
            fl = m.get("flights", [])
            summ = m.get("summary", {})
            jobs.append(
                {
                    "job_num": m["sweep"]["job_num"],
                    "dataset": rel,
                    "overrides": m["sweep"]["overrides"],
                    "complete": bool(m.get("complete")),
                    "fingerprint": m.get("fingerprint"),
                    "seed": m.get("seed"),
                    "flights": len(fl),
                    "rows": summ.get("rows"),
                    "frames": summ.get("frames"),
                    "flight_ids": [fl[0]["flight_id"], fl[-1]["flight_id"]] if fl else None,
                }
            )
            for f in fl:
                rows.append(
                    {
                        "job_num": m["sweep"]["job_num"],
                        "dataset": rel,
                        "flight_id": f["flight_id"],
                        "type": f.get("type"),
                        "shard": f.get("shard"),
                        "rows": f.get("rows"),
                        "frames": f.get("frames"),
                        "crashed": f.get("crashed"),
                        "complete": bool(m.get("complete")),
                    }
                )
        jobs.sort(key=lambda j: j["job_num"])
        ids = [r["flight_id"] for r in rows]
        index = {
            "sweep_dir": str(sweep_dir),
            "jobs": jobs,
            "datasets_complete": sum(j["complete"] for j in jobs),
            "flights": len(rows),
            "flight_ids_unique": len(ids) == len(set(ids)),
        }
        write_json_atomic(sweep_dir / INDEX_JSON, index)
        schema = pa.schema(
            [
                ("job_num", pa.int64()),
                ("dataset", pa.string()),
                ("flight_id", pa.int64()),
                ("type", pa.string()),
                ("shard", pa.string()),
                ("rows", pa.int64()),
                ("frames", pa.int64()),
                ("crashed", pa.bool_()),
                ("complete", pa.bool_()),
            ]
        )
        with atomic_path(sweep_dir / INDEX_PARQUET) as tmp:
            pq.write_table(pa.Table.from_pylist(rows, schema=schema), tmp)
    return sweep_dir / INDEX_JSON


class IndexCallback(Callback):
    """Hydra callback: the sweep index once more when the whole multirun has returned."""

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        p = write_index(config.hydra.sweep.dir)
        idx = json.loads(p.read_text())
        log.info(
            "sweep index: %s (%d of %d datasets complete, %d flights)",
            p,
            idx["datasets_complete"],
            len(idx["jobs"]),
            idx["flights"],
        )
