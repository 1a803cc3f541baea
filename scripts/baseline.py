"""Run a baseline localizer on a dataset and write its estimates for rfodg-score (docs/localization.md).

python scripts/baseline.py trn    DATASET [--t-cut 10] [--out FILE] [--particles 2048]
python scripts/baseline.py visual DATASET [--t-cut 10] [--out FILE]
rfodg-score DATASET DATASET/baselines/trn.csv
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rfodg_jax.core.errors import RfodgError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("baseline", choices=["trn", "visual"])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--t-cut", type=float, default=10.0, help="GPS cut time, s since each flight's start")
    ap.add_argument("--out", type=Path, default=None, help="estimates CSV (default DATASET/baselines/NAME.csv)")
    ap.add_argument("--particles", type=int, default=2048, help="TRN particles")
    ap.add_argument("--no-verify", action="store_true", help="skip the shards' sha256 against manifest.json")
    a = ap.parse_args(argv)
    from rfodg_jax.localizers import trn, visual
    from rfodg_jax.localizers.run import run_trn, run_visual

    out = a.out or a.dataset / "baselines" / f"{a.baseline}.csv"
    try:
        if a.baseline == "trn":
            res = run_trn(a.dataset, out, a.t_cut, trn.TrnConfig(n_particles=a.particles), verify=not a.no_verify)
        else:
            res = run_visual(a.dataset, out, a.t_cut, visual.VisualConfig(), verify=not a.no_verify)
    except RfodgError as e:
        print(f"baseline: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({**res, "estimates_file": str(out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
