#!/usr/bin/env python
"""Scaling laws from ``scripts/bench.py --scaling`` JSON: how a job's time and memory grow with
flights, flight duration, frame rate and image size (one factor at a time around a base job).

    python scripts/plot_scaling.py bench_results/h100-scaling.json bench_results/cpu-2core-scaling.json -o
    docs/scaling.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt

FACTORS = [
    ("flights", "flights"),
    ("duration_s", "flight duration (s)"),
    ("camera_hz", "camera rate (Hz)"),
    ("image_px", "image size (pixels)"),
]
METRICS = [
    ("wall_s", "job wall time (s)"),
    ("peak_host_mb", "peak host memory (MB)"),
    ("peak_device_mb", "peak device memory (MB)"),
]


def load(paths):
    runs = []
    for p in paths:
        d = json.loads(Path(p).read_text())
        label = d["device"].split(":", 1)[-1].replace(" x1", "")
        rows = [r for r in d["results"] if r.get("bench") == "scaling"]
        if not rows:
            raise SystemExit(f"{p}: no scaling results (run scripts/bench.py --scaling FLIGHTS SECONDS)")
        if not any(r.get("base") for r in rows):  # a run cut short: its middle flights run is the base job
            flights = sorted((r for r in rows if r["factor"] == "flights"), key=lambda r: r["value"])
            if len(flights) == 3:
                base = flights[1]
                rows += [
                    {**base, "factor": f, "value": v, "base": True}
                    for f, v in (("duration_s", base["sim_seconds"]), ("camera_hz", 1.0), ("image_px", 76800))
                ]
        runs.append((label, rows))
    return runs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json", nargs="+", type=Path)
    ap.add_argument("-o", "--out", type=Path, default=Path("docs") / "scaling.png")
    a = ap.parse_args()
    runs = load(a.json)
    metrics = [m for m in METRICS if any(r.get(m[0]) is not None for _, rows in runs for r in rows)]
    fig, axes = plt.subplots(
        len(metrics), len(FACTORS), figsize=(3.2 * len(FACTORS), 2.6 * len(metrics)), squeeze=False
    )
    for j, (factor, xlabel) in enumerate(FACTORS):
        for i, (metric, ylabel) in enumerate(metrics):
            ax = axes[i][j]
            for label, rows in runs:
                pts = dict(
                    (r["value"], r[metric])
                    for r in sorted(rows, key=lambda r: bool(r.get("base")), reverse=True)
                    if r["factor"] == factor and r.get(metric) is not None
                )  # a measured run over the base copy
                pts = sorted(pts.items())
                if pts:
                    ax.plot(*zip(*pts), "o-", label=label)
            ax.set_xscale("log")
            ax.set_ylim(bottom=0)  # linear from 0: the fixed cost (start-up, compilation) shows as the offset
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.grid(True, which="both", alpha=0.3)
            if i == len(metrics) - 1:
                ax.set_xlabel(xlabel)
            if j == 0:
                ax.set_ylabel(ylabel)
    axes[0][0].legend(fontsize=7)
    bases = ", ".join(
        f"{label}: {b['batch']} flights × {b['sim_seconds']:g} s"
        for label, rows in runs
        for b in [next((r for r in rows if r.get("base")), None)]
        if b
    )
    fig.suptitle(f"rfodg-jax end to end, one factor at a time around a base job at 1 Hz, 320×240 ({bases})", fontsize=8)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
