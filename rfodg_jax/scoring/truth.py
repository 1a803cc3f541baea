"""The dataset's side of scoring: opening a dataset, its flights' ground truth (world frame), and
the dataset's own onboard EKF estimate as an estimates set (``ESTIMATES = onboard``)."""

from __future__ import annotations

import numpy as np

from rfodg_jax.dataset.reader import Dataset, DatasetError
from rfodg_jax.scoring.config import ScoreError
from rfodg_jax.scoring.estimates import Estimates
from rfodg_jax.terrain.world_frame import WorldFrame

TRUTH_COLUMNS = ["timestamp", "image_name", "tx", "ty", "tz", "qw", "qx", "qy", "qz"]
ONBOARD_COLUMNS = ["timestamp", "est_tx", "est_ty", "est_tz", "est_qw", "est_qx", "est_qy", "est_qz",
                   "est_pos_std_x", "est_pos_std_y", "est_pos_std_z"]  # fmt: skip


def open_dataset(root, verify: bool = True) -> tuple[Dataset, WorldFrame]:
    """The dataset at ``root`` and its world frame; ScoreError naming the folder when it is not a
    complete rfodg-jax dataset. ``verify``: its shards are checked against manifest.json's sha256
    before their first read (an IntegrityError naming the shard, raised as it is, from the reads)."""
    try:
        ds = Dataset(root, verify=verify)
        wf = WorldFrame.from_dict(ds.manifest["world_frame"])
        ds.row_rate_hz  # noqa: B018  (the manifest must say the row rate)
    except DatasetError as e:
        raise ScoreError(f"unknown dataset: {e}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ScoreError(f"unknown dataset: {root}/manifest.json is not an rfodg-jax manifest ({e!r})") from None
    return ds, wf


def flight_truth(a: dict) -> dict:
    """One flight's truth from its row arrays: ``t_s`` (n,), ``pos_m`` (n, 3) world frame float64,
    ``quat_wxyz`` (n, 4) body→world, ``image_name`` (object), ``frame_rows`` (rows with a frame)."""
    names = a["image_name"]
    return {
        "t_s": np.asarray(a["timestamp"], np.float64),
        "pos_m": np.stack([a["tx"], a["ty"], a["tz"]], 1).astype(np.float64),
        "quat_wxyz": np.stack([a["qw"], a["qx"], a["qy"], a["qz"]], 1).astype(np.float64),
        "image_name": names,
        "frame_rows": np.flatnonzero(np.not_equal(names, None)),
    }


def onboard_estimates(ds: Dataset) -> Estimates:
    """The dataset's onboard EKF estimate (``est_*`` columns, their ``est_pos_std_*`` as the
    covariance's diagonal) as estimates keyed by timestamp. ScoreError when the dataset has none."""
    parts = []
    try:
        for fid, a in ds.iter_flights(columns=ONBOARD_COLUMNS):
            parts.append((fid, a))
    except DatasetError:  # a corrupt or uncontained shard says so itself
        raise
    except Exception as e:  # a shard without the est_* columns (an older dataset)
        raise ScoreError(f"{ds.root}: the dataset has no onboard estimate columns (est_tx, ...): {e}") from None
    cat = lambda k: np.concatenate([np.asarray(a[k], np.float64) for _, a in parts]) if parts else np.zeros(0)
    pos = np.stack([cat("est_tx"), cat("est_ty"), cat("est_tz")], 1)
    if not np.isfinite(pos).any():
        raise ScoreError(
            f"{ds.root}: the dataset has no onboard estimate (est_tx is NaN on every row: it was generated "
            "with estimator.enabled=false)"
        )
    std = np.stack([cat("est_pos_std_x"), cat("est_pos_std_y"), cat("est_pos_std_z")], 1)
    n = len(pos)
    fid = np.concatenate([np.full(len(a["timestamp"]), f, np.int64) for f, a in parts])
    return Estimates(
        files=[f"{ds.root}#onboard"],
        flight_id=fid,
        flight_known=np.ones(n, bool),
        timestamp_s=cat("timestamp"),
        image_name=np.full(n, None, object),
        pos_m=pos,
        quat_wxyz=np.stack([cat("est_qw"), cat("est_qx"), cat("est_qy"), cat("est_qz")], 1),
        cov_m2=np.einsum("ni,ij->nij", std**2, np.eye(3)),
        source=np.zeros(n, np.int64),
        position_input="xyz",
        has_timestamp=True,
        has_image_name=False,
    )
