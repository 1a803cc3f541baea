"""A flight's rows do not depend on how many flights are simulated beside it: the same bits at any
physics.batch_size, so a rerun with another batch size resumes the same dataset
(docs/reliability.md#results-do-not-depend-on-batch-size)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from conftest import TINY, cfg

from rfodg_jax.core import sharding
from rfodg_jax.flights import placement
from rfodg_jax.job.batches import batch_chunks, physics_of
from rfodg_jax.job.generate import generate
from rfodg_jax.job.plan import plan_job
from rfodg_jax.job.settings import Settings


def rows_at_batch(s, job, model, cp, keys, B: int) -> dict:
    """The first batch's rows {field: (rows, B, ...)} with ``B`` flights simulated together."""
    T = int(job.n_rows.max())
    out = []
    for _, n_valid, rows, _ in batch_chunks(
        s, model, job.hf, cp, job.trajs, keys, 0, B, sharding.round_batch(B, None), T, None
    ):
        out.append(jax.tree_util.tree_map(lambda v: np.asarray(v)[:n_valid, :B], rows))
    return jax.tree_util.tree_map(lambda *c: np.concatenate(c), *out)


@pytest.mark.slow  # three compiles; the MJX job test below keeps the property in the CI suite
def test_rows_are_the_same_bits_at_batch_1_7_and_64(tmp_path, default_region):
    """The closed loop (controller on the onboard EKF) turns a last-bit difference into centimetres
    within seconds, so only bitwise equality is a real test here."""
    c = cfg(
        "trajectory.num_flights=64",
        "trajectory.duration_s=2",
        "physics.chunk_s=1",
        "physics.engine=rigid_body",
        f"output.dir={tmp_path}",
    )
    s = Settings.from_cfg(c)
    assert s.estimator is not None and s.feedback == "estimate"  # the default: the EKF in the loop
    job = plan_job(s)
    keys = placement.flight_keys(s.seed, job.ids)
    model, cp = physics_of(s, job.hf)
    rows = {B: rows_at_batch(s, job, model, cp, keys, B) for B in (1, 7, 64)}
    for B, n in ((1, 1), (7, 7)):
        for name, ref in rows[64].items():
            np.testing.assert_array_equal(rows[B][name], ref[:, :n], err_msg=f"{name} at batch {B} vs 64")
    assert np.isfinite(rows[64]["pos_m"]).all() and np.ptp(rows[64]["pos_m"][:, :, 0]) > 1.0  # they flew


def test_a_dataset_at_another_batch_size_is_the_same_bytes(tiny_dataset, tmp_path):
    """Through the job (MJX, frames): batch 6 instead of the fixture's 4 writes the same shards and
    frames, and a rerun with yet another batch size finds it complete."""
    out = tmp_path / "b6"
    generate(cfg(*TINY, "physics.batch_size=8", f"output.dir={out}"))  # 6 flights: one batch of 6
    ref = json.loads((tiny_dataset / "manifest.json").read_text())
    man = json.loads((out / "manifest.json").read_text())
    assert man["shards"] == ref["shards"]  # paths, rows, sha256, flight ids
    assert man["fingerprint"] == ref["fingerprint"]
    frames = sorted(p.relative_to(out) for p in (out / "data_recordings").rglob("*.png"))
    assert frames and all((out / f).read_bytes() == (tiny_dataset / f).read_bytes() for f in frames)
    stamp = (out / "manifest.json").stat().st_mtime_ns
    generate(cfg(*TINY, "physics.batch_size=4", "physics.chunk_s=2", f"output.dir={out}"))
    assert (out / "manifest.json").stat().st_mtime_ns == stamp  # complete: nothing redone


@pytest.mark.parametrize("B", [2, 3])
def test_padding_a_batch_repeats_its_last_flight(B):
    from rfodg_jax.job.batches import batch_slice

    assert list(batch_slice(0, B, sharding.round_batch(B, None))) == list(range(B))
    assert sharding.round_batch(1, None) == 2  # a lone flight is never compiled without a partner
