"""Matching estimates to dataset rows, and sorting out the estimates that cannot be scored.

Every estimate ends in exactly one of: ``no_key`` (its timestamp is NaN / its image_name empty),
``no_flight`` (no flight given nor readable from its image_name), ``unknown_flight`` (a flight the
dataset does not have), ``unmatched`` (no dataset row within half a row period of its timestamp, or
an image_name the flight does not have), ``invalid`` (a NaN or infinite position), ``duplicate`` (a
second estimate for a dataset row already estimated: the first in file order is kept), or
``scored``. Rules: docs/scoring.md ("Matching").
"""

from __future__ import annotations

import re

import numpy as np

from rfodg_jax.scoring.config import ScoreError
from rfodg_jax.scoring.estimates import Estimates

_FLIGHT_OF_FRAME = re.compile(r"flight_0*(\d+)/")


def resolve_key(est: Estimates, key: str) -> str:
    """'timestamp' or 'image_name'. ``auto``: image_name when every estimate has one, else
    timestamp when the files have that column, else image_name."""
    files = ", ".join(est.files[:3]) + (" …" if len(est.files) > 3 else "")
    if key == "timestamp" and not est.has_timestamp:
        raise ScoreError(f"{files}: key=timestamp but the estimates have no 'timestamp' column")
    if key == "image_name" and not est.has_image_name:
        raise ScoreError(f"{files}: key=image_name but the estimates have no 'image_name' column")
    if key != "auto":
        return key
    if est.has_image_name and np.all(np.not_equal(est.image_name, None)):
        return "image_name"
    return "timestamp" if est.has_timestamp else "image_name"


def assign_flights(est: Estimates, key: str) -> tuple[np.ndarray, dict]:
    """(flight id of each estimate, -1 where none; {'no_key': mask, 'no_flight': mask}). With the
    image_name key, an estimate without a flight_id takes the flight its frame path names."""
    fid = est.flight_id.copy()
    known = est.flight_known.copy()
    if key == "timestamp":
        no_key = ~np.isfinite(est.timestamp_s)
    else:
        no_key = np.equal(est.image_name, None)
        for i in np.flatnonzero(~known & ~no_key):
            m = _FLIGHT_OF_FRAME.search(est.image_name[i])
            if m:
                fid[i], known[i] = int(m.group(1)), True
    no_flight = ~no_key & ~known
    fid[no_key | no_flight] = -1
    return fid, {"no_key": no_key, "no_flight": no_flight}


def group_by_flight(fid: np.ndarray) -> dict:
    """{flight id: indices of its estimates in file order} (flight id −1 left out)."""
    order = np.argsort(fid, kind="stable")
    f = fid[order]
    cuts = np.flatnonzero(np.diff(f)) + 1
    return {int(f[lo]): order[lo:hi] for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(f)]) if hi > lo and f[lo] >= 0}


def match_rows(truth: dict, est: Estimates, idx: np.ndarray, key: str, rate_hz: float) -> np.ndarray:
    """The dataset row (of the flight's ``truth``) of each estimate ``idx``, −1 where none: the row
    with the nearest timestamp if it is within half a row period (0.5 / rate_hz s, inclusive), or
    the row whose image_name is the estimate's."""
    if key == "image_name":
        rows_of = {truth["image_name"][r]: int(r) for r in truth["frame_rows"]}
        return np.array([rows_of.get(n, -1) for n in est.image_name[idx]], np.int64)
    t, q = truth["t_s"], est.timestamp_s[idx]
    if len(t) == 0:
        return np.full(len(q), -1, np.int64)
    k = np.clip(np.searchsorted(t, q), 0, len(t) - 1)
    km = np.clip(k - 1, 0, None)
    k = np.where(np.abs(t[km] - q) <= np.abs(t[k] - q), km, k)
    ok = np.abs(t[k] - q) <= 0.5 / rate_hz + 1e-9
    return np.where(ok, k, -1).astype(np.int64)


def select(est: Estimates, idx: np.ndarray, rows: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """(scored estimate indices, their dataset rows, in row order; counts of unmatched, invalid
    and duplicate estimates) of one flight's estimates ``idx`` matched to ``rows``."""
    matched = rows >= 0
    valid = matched & np.all(np.isfinite(est.pos_m[idx, :dims]), axis=1)
    vi, vr = idx[valid], rows[valid]
    _, first = np.unique(vr, return_index=True)  # the first estimate of each row, in file order
    keep = np.sort(first)
    vi, vr = vi[keep], vr[keep]
    order = np.argsort(vr, kind="stable")
    counts = {
        "unmatched": int(np.count_nonzero(~matched)),
        "invalid": int(np.count_nonzero(matched & ~valid)),
        "duplicates": int(np.count_nonzero(valid) - len(keep)),
    }
    return vi[order], vr[order], counts
