"""``rfodg-evaluate <dataset> [--out DIR] [--strict] [--dem PATH] [--no-verify] [key=value ...]``.

The key=value overrides are the ``evaluate`` group's (``EvaluateConf`` in rfodg_jax/core/schema.py),
e.g. ``sift.frames_per_flight=8``, ``plots.profiles=12``. Exit status: 0 when it ran (failed checks
are reported loudly), 1 when a consistency check failed under --strict, 2 when the dataset or an
option is unusable — a shard whose sha256 or row count differs from manifest.json is unusable:
one line naming the shard and both digests, exit 2, with or without --strict, before anything is
written. ``--no-verify`` (or ``verify_checksums=false``) skips the sha256.
"""

from __future__ import annotations

import argparse
import logging
import sys

from omegaconf import OmegaConf

from rfodg_jax.core.errors import RfodgError

log = logging.getLogger("rfodg_jax")


def parse(argv):
    ap = argparse.ArgumentParser(
        prog="rfodg-evaluate",
        description=__doc__.split("\n\n")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("dataset", help="a dataset folder written by rfodg-generate")
    ap.add_argument("--out", help="output folder (default: <dataset>/eval)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a consistency check fails")
    ap.add_argument("--dem", help="DEM GeoTIFF for the elevation check (default: the manifest's source DEM)")
    ap.add_argument(
        "--no-verify",
        action="store_true",
        help="skip the shards' sha256 against manifest.json (same as verify_checksums=false)",
    )
    ap.add_argument("overrides", nargs="*", help="key=value settings of the evaluate group (EvaluateConf)")
    return ap.parse_intermixed_args(argv)


def config_from_args(args):
    from rfodg_jax.evaluation.config import EvalConfig

    bad = [o for o in args.overrides if "=" not in o]
    if bad:
        raise RfodgError(f"expected key=value overrides after the dataset folder, got {bad}")
    c = OmegaConf.from_dotlist(list(args.overrides))
    for k in ("out", "dem"):
        if getattr(args, k):
            c[k] = getattr(args, k)
    if args.strict:
        c["strict"] = True
    if args.no_verify:
        c["verify_checksums"] = False
    return EvalConfig.from_cfg(c)


def run_and_report(dataset, cfg) -> int:
    """Evaluate and print where the report went; the exit status for the command."""
    from rfodg_jax.evaluation.run import evaluate

    res = evaluate(dataset, cfg)
    from rfodg_jax.evaluation.report import summary_table

    agg = res["metrics"]["aggregate"]
    print("\n".join(summary_table(res["metrics"])))
    print(
        f"evaluation written to {res['out']} (report.md, metrics.json): {agg['flights']} flights, "
        f"{len(res['metrics']['checks']) - len(res['failed'])} of {len(res['metrics']['checks'])} checks pass"
    )
    if res["failed"]:
        for c in res["metrics"]["checks"]:
            if not c["passed"]:
                print(f"rfodg-evaluate: consistency check FAILED: {c['name']} — {c['detail']}", file=sys.stderr)
        print(f"rfodg-evaluate: FAILED checks: {', '.join(res['failed'])} (see report.md)", file=sys.stderr)
        return 1 if cfg.strict else 0
    return 0


def main(argv=None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(format="%(levelname)s %(message)s")
    log.setLevel(logging.INFO)
    try:
        return run_and_report(args.dataset, config_from_args(args))
    except RfodgError as e:
        print(f"rfodg-evaluate: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
