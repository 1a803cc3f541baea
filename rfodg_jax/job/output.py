"""Stage 2 of the job: the output folder — inspected before any work (what an earlier run with the
same fingerprint completed and that still checks out), then claimed once every check has passed.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq

from rfodg_jax.core.errors import OutputError
from rfodg_jax.dataset.shards import sha256_of


def inspect_output(out: Path, fp: str, overwrite: bool) -> tuple[dict, bool]:
    """Check ``out`` before any work, writing nothing.

    Returns ({shard path: record} of shards an earlier run with the same fingerprint completed and
    that still check out, whether the old dataset there must be replaced)."""
    p = out
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise OutputError(f"output.dir {out}: {p} exists and is not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"output.dir {out}: no permission to write in {p}")
    if p != out:
        return {}, False
    man_path = out / "manifest.json"
    if not man_path.exists():
        stray = [q.name for q in out.iterdir() if not q.name.startswith(".")]
        if stray and not overwrite:
            raise OutputError(
                f"output.dir {out} is not empty and holds no rfodg dataset ({', '.join(stray[:5])}); "
                "choose a new folder or set output.overwrite=true"
            )
        return {}, False
    try:
        old = json.loads(man_path.read_text())
    except (OSError, ValueError) as e:
        raise OutputError(f"{man_path} is unreadable ({e}); remove it or set output.overwrite=true") from None
    if old.get("fingerprint") != fp:
        if not overwrite:
            raise OutputError(
                f"output.dir {out} holds a dataset made with a different config or engine version; "
                "choose another output.dir or set output.overwrite=true to replace it"
            )
        return {}, True
    done = {}
    for rec in old.get("shards", []):
        q = out / rec["path"]
        if q.exists() and sha256_of(q) == rec["sha256"] and frames_present(out, q):
            done[rec["path"]] = rec
    if (
        old.get("complete")
        and len(done) == len(old.get("shards", []))
        and all((out / old["region"][k]).exists() for k in ("dem", "ortho", "overview"))
    ):
        raise AlreadyComplete()
    return done, False


def frames_present(out: Path, shard: Path) -> bool:
    """Every frame a shard names is on disk (the journal lists a shard only once its frames are)."""
    names = [n for n in pq.read_schema(shard).names if n in ("image_name", "depth_name")]
    table = pq.read_table(shard, columns=names)
    return all((out / f).exists() for n in names for f in table.column(n).drop_null().to_pylist())


class AlreadyComplete(Exception):
    """The dataset in output.dir is complete, every shard checks out: nothing to do."""


def claim_output(out: Path, replace: bool) -> None:
    """Create ``out`` (or clear the dataset being replaced in it) once all checks have passed."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".rfodg-write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"output.dir {out} cannot be written: {e.strerror or e}") from None
    if replace:  # only what a dataset consists of: never a blanket delete of the user's folder
        (out / "manifest.json").unlink(missing_ok=True)
        for name in ("shards", "region", "data_recordings"):
            shutil.rmtree(out / name, ignore_errors=True)
    (out / "shards").mkdir(exist_ok=True)


def spool_root(out: Path) -> Path:
    """This process's temporary folder for row spools inside the dataset folder."""
    return out / f".tmp-{os.getpid()}"
