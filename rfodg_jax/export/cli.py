"""``rfodg-export <dataset> format=csv|rosbag|kml [out=DIR] [flights=[0,3]] [storage=mcap|sqlite3]``.

Hydra-style ``key=value`` overrides after the dataset folder. Output goes to ``<dataset>/export/<format>/``
unless ``out`` says otherwise: csv → ``flight_NNNNNN.csv``, rosbag → ``flight_NNNNNN/`` rosbag2
folders, kml → ``flight_NNNNNN.kml``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import OmegaConf
from tqdm.auto import tqdm

from rfodg_jax.core.errors import RfodgError
from rfodg_jax.dataset.reader import Dataset, DatasetError

DEFAULTS = {"format": None, "out": None, "flights": None, "storage": "mcap", "kml_every_s": 1.0}
FORMATS = ("csv", "rosbag", "kml")


def run(dataset, overrides) -> Path:
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise DatasetError(f"expected key=value overrides after the dataset folder, got {bad}")
    cfg = OmegaConf.merge(OmegaConf.create(DEFAULTS), OmegaConf.from_dotlist(list(overrides)))
    unknown = set(cfg) - set(DEFAULTS)
    if unknown:
        raise DatasetError(f"unknown export option(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    if cfg.format not in FORMATS:
        raise DatasetError(f"format must be one of {', '.join(FORMATS)}, got {cfg.format!r}")
    ds = Dataset(dataset)
    flights = list(cfg.flights) if cfg.flights is not None else ds.flight_ids
    missing = sorted(set(flights) - set(ds.flight_ids))
    if missing:
        raise DatasetError(f"{ds.root} has no flight(s) {missing[:5]}")
    out = Path(cfg.out) if cfg.out else ds.root / "export" / cfg.format
    from rfodg_jax.export import csv, kml, rosbag

    for fid in tqdm(flights, unit="flight", desc=f"export {cfg.format}"):
        if cfg.format == "csv":
            csv.export_csv(ds, out, [fid])
        elif cfg.format == "kml":
            kml.export_kml(ds, out, [fid], float(cfg.kml_every_s))
        else:
            rosbag.export_rosbag(ds, out, [fid], str(cfg.storage))
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    try:
        out = run(argv[0], argv[1:])
    except RfodgError as e:
        print(f"rfodg-export: error: {e}", file=sys.stderr)
        return 2
    print(f"exported to {out}")
    return 0
