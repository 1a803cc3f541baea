"""The generation job, end to end, as named stages: settings → output inspection → plan → output
claim → manifest (the journal) → batch runner → finalize. This is the I/O edge; the JAX core it
calls is pure.

Order matters for "bad input loses nothing": every check that can fail on the user's input (config
values, terrain files, placement, the output folder) runs before the first byte is written.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from rfodg_jax.dataset.atomic import write_json_atomic
from rfodg_jax.flights import placement
from rfodg_jax.job.finalize import finalize
from rfodg_jax.job.manifest import build_manifest, job_fingerprint
from rfodg_jax.job.output import AlreadyComplete, claim_output, inspect_output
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
    fp = job_fingerprint(s, cfg_dict)
    try:
        done, replace = inspect_output(s.out_dir, fp, s.overwrite)
    except AlreadyComplete:
        log.info("%s already holds this dataset, complete and checked (sha256): nothing to do", s.out_dir)
        return s.out_dir

    job = plan_job(s)
    flight_keys = placement.flight_keys(s.seed, job.ids)
    looks_rec, looks = stage.draw_appearances(s.render.appearance, flight_keys)
    claim_output(s.out_dir, replace)
    manifest = build_manifest(s, cfg_dict, fp, job, flight_keys, looks_rec, sweep)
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
    return s.out_dir
