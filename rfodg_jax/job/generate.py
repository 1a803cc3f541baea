"""The generation job, end to end, as named stages: settings → output inspection → plan → output
claim → manifest (the journal) → batch runner → finalize. This is the I/O edge; the JAX core it
calls is pure.

Order matters for "bad input loses nothing": every check that can fail on the user's input (config
values, terrain files, placement, the output folder, the disk the dataset needs) runs before the
first byte is written. Writing happens under the folder's lock (one run per folder); a write that
fails (a full disk) is one clear error and leaves the folder for a rerun to resume.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from rfodg_jax.core.errors import ConfigError, OutputError
from rfodg_jax.dataset.atomic import write_json_atomic
from rfodg_jax.flights import placement
from rfodg_jax.job import budget
from rfodg_jax.job.finalize import finalize
from rfodg_jax.job.manifest import build_manifest, input_digests, job_fingerprint
from rfodg_jax.job.output import (
    AlreadyComplete,
    OutputLock,
    claim_output,
    inspect_output,
    make_folder,
    remove_leftovers,
)
from rfodg_jax.job.plan import plan_job
from rfodg_jax.job.runner import BatchRunner
from rfodg_jax.job.settings import Settings
from rfodg_jax.render import stage
from rfodg_jax.terrain import region as terrain

log = logging.getLogger("rfodg_jax")


def generate(cfg: DictConfig, sweep: dict | None = None) -> Path:
    """Run the job for a composed Hydra config; returns the dataset folder. ``sweep``: the job's
    record in a Hydra multirun (:mod:`rfodg_jax.job.sweep`), stored in the manifest."""
    t_start = time.time()
    s = Settings.from_cfg(cfg)
    cfg_dict = OmegaConf.to_container(cfg, resolve=True)
    _check_json(cfg_dict)
    inputs = input_digests(s)
    fp = job_fingerprint(s, cfg_dict, inputs)
    lock = OutputLock(s.out_dir)
    try:
        if s.out_dir.is_dir():  # a folder that exists is locked before it is even inspected
            lock.acquire()
        try:
            done, replace = inspect_output(s.out_dir, fp, s.overwrite)
        except AlreadyComplete:
            log.info("%s already holds this dataset, complete and checked (sha256): nothing to do", s.out_dir)
            return s.out_dir

        job = plan_job(s)
        est = budget.estimate(s, job, done_rows=sum(int(r["rows"]) for r in done.values()))
        log.info("job size: %s", est.line())
        budget.check_fits(est, s.out_dir)
        flight_keys = placement.flight_keys(s.seed, job.ids)
        looks_rec, looks = stage.draw_appearances(s.render.appearance, flight_keys)
        try:
            if lock.fd is None:  # a new folder: locked once made; another run may have made it meanwhile
                make_folder(s.out_dir)
                lock.acquire()
                done, replace = inspect_output(s.out_dir, fp, s.overwrite)
            claim_output(s.out_dir, replace)
            remove_leftovers(s.out_dir)  # under the lock: whatever a killed run left is stale
            manifest = build_manifest(s, cfg_dict, fp, job, flight_keys, looks_rec, sweep, inputs)
            manifest["size_estimate"] = est.record()
            # The journal first: a run killed from here on leaves a folder that a rerun can take up.
            write_json_atomic(s.out_dir / "manifest.json", manifest)
            terrain.write_region(job.region, s.out_dir / "region")

            # Seconds spent per stage (simulate and the writer stages overlap: batch k is written while
            # k+1 simulates), for the summary: where a job's time goes, to size a cluster job by.
            stage_s = {"setup": 0.0, "simulate": 0.0, "render": 0.0, "frames_wait": 0.0, "shards_wait": 0.0}
            runner = BatchRunner(s, job, manifest, flight_keys, looks, done, stage_s)
            stage_s["setup"] = time.time() - t_start
            runner.run()
            finalize(s, job, manifest, runner.mesh, stage_s, t_start)
        except AlreadyComplete:
            log.info("%s was completed by another run meanwhile: nothing to do", s.out_dir)
        except (OSError, OutputError) as e:
            raise _write_failure(e, s.out_dir) from None
    finally:
        lock.release()
    return s.out_dir


def _write_failure(e: Exception, out: Path) -> OutputError:
    """A write that failed mid-run as one line: what failed, and that a rerun resumes."""
    os_err = e if isinstance(e, OSError) else e.__cause__ if isinstance(e.__cause__, OSError) else None
    if os_err is None:
        return e  # an OutputError of our own, already one clear line
    where = f" ({os_err.filename})" if os_err.filename else ""
    if os_err.errno in (errno.ENOSPC, errno.EDQUOT):
        what = f"the disk holding output.dir {out} is full{where}"
    else:
        what = f"writing output.dir {out} failed: {os_err.strerror or os_err}{where}"
    return OutputError(
        f"{what}; every batch written so far is kept: free space (or fix the cause) and rerun the same command "
        "to resume"
    )


def _check_json(cfg_dict: dict, key: str = "") -> None:
    """The config goes into manifest.json, which is strict JSON: a NaN or infinite value that no
    setting's own check caught is refused here, by key, before anything is written."""
    try:
        json.dumps(cfg_dict, allow_nan=False)
        return
    except ValueError:
        pass
    for k, v in cfg_dict.items() if isinstance(cfg_dict, dict) else enumerate(cfg_dict):
        name = f"{key}.{k}" if key else str(k)
        if isinstance(v, (dict, list)):
            _check_json(v, name)
        elif isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{name} must be a finite number, got {v}")
