"""The paper's CSV: one file per flight, its 21 columns in its order (as OS-RFODG writes them)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.csv as pacsv

from rfodg_jax.dataset.atomic import atomic_path
from rfodg_jax.dataset.columns import PAPER_COLUMNS
from rfodg_jax.dataset.reader import Dataset


def export_csv(ds: Dataset, out_dir, flight_ids=None) -> list[Path]:
    """``out_dir/flight_NNNNNN.csv`` per flight; empty ``image_name`` on rows without a frame."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for fid in flight_ids if flight_ids is not None else ds.flight_ids:
        table = ds.flight(fid, PAPER_COLUMNS).select(PAPER_COLUMNS)
        path = out_dir / f"flight_{fid:06d}.csv"
        with atomic_path(path) as tmp:
            pacsv.write_csv(table, tmp, pacsv.WriteOptions(quoting_style="needed"))
        written.append(path)
    return written
