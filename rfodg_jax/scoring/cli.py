"""``rfodg-score DATASET ESTIMATES [ESTIMATES ...] [key=value ...]``.

Scores a localizer's estimates (CSV, Parquet or TUM files, folders of them, or ``onboard`` for the
dataset's own onboard EKF estimate) against the dataset's ground truth and writes metrics.json,
report.md and figures to ``out=DIR`` (default ``<DATASET>/score/<estimates name>/``). Options:
out, key, position, flight_id, scope, recall.thresholds_m, rpe.distances_m, plots.enabled,
plots.flights, report.max_flights, verify (docs/scoring.md). ``--no-verify`` is ``verify=false``:
the dataset's shards are then read without checking their sha256 against manifest.json. Exit status:
0 when it scored, 2 with one line naming the file and the problem when an input or option is
unusable (a shard whose sha256 or row count differs from manifest.json included).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from rfodg_jax.core.errors import RfodgError

PROG = "rfodg-score"
_OPTION = re.compile(r"^[A-Za-z_][\w.]*=")


def split_args(tokens: list[str]) -> tuple[list[str], list[str]]:
    """(positional paths, key=value options): a token is an option when it reads ``name=...`` and
    is not an existing path."""
    pos, opts = [], []
    for t in tokens:
        (opts if _OPTION.match(t) and not Path(t).exists() else pos).append(t)
    return pos, opts


def parse(argv: list[str]):
    ap = argparse.ArgumentParser(
        prog=PROG, description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("inputs", nargs="+", metavar="DATASET ESTIMATES [...] [key=value ...]")
    ap.add_argument("--no-verify", action="store_true", help="skip the shards' sha256 (same as verify=false)")
    ns = ap.parse_intermixed_args(argv)
    pos, opts = split_args(ns.inputs)
    if len(pos) < 2:
        raise RfodgError(f"expected a dataset folder and at least one estimates file, got {pos or 'none'}")
    return pos[0], pos[1:], opts + (["verify=false"] if ns.no_verify else [])


def main(argv=None) -> int:
    """The command; returns its exit status (0 scored, 2 bad input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        dataset, estimates, opts = parse(argv)
        from rfodg_jax.scoring.report import summary_lines
        from rfodg_jax.scoring.run import as_config, score

        res = score(dataset, estimates[0] if len(estimates) == 1 else estimates, as_config(opts))
    except SystemExit as e:  # argparse: -h (0) or a usage error (2)
        return int(e.code or 0)
    except RfodgError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{PROG}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    print("\n".join(summary_lines(res["metrics"])))
    print(f"score written to {res['out']} (metrics.json, report.md, {len(res['figures'])} figures)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
