"""One batch spread over several devices, on the CPU with forced host devices: the job on two
devices writes the same shards (the same bits) as on one, whatever the batch size."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import REPO

JOB = [
    "trajectory.num_flights=5",
    "trajectory.duration_s=3",
    "output.flights_per_shard=2",
    "output.progress=false",
    "render.appearance.noise.enabled=true",
    # the default closed loop (the controller on the onboard EKF) amplifies any last-bit difference,
    # so equal shards mean equal bits; the nominal vehicle keeps the compile smaller
    "vehicle.variability.enabled=false",
]


def run(tmp_path, name, devices, *args):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    out = tmp_path / name
    r = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "generate.py"), *JOB, *args, f"output.dir={out}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout + r.stderr


@pytest.mark.slow
def test_two_devices_write_the_same_dataset_as_one(tmp_path):
    # Different work per device: one batch of 5 flights on one device; batches of 2 flights over two
    # devices (1 + its padding copy each). Rows do not depend on either (docs/reliability.md).
    one, _ = run(tmp_path, "one", 1, "physics.batch_size=6", "render.batch_frames=4", "render.vmap_frames=4")
    two, log = run(tmp_path, "two", 2, "physics.batch_size=2", "render.batch_frames=8", "render.vmap_frames=8")
    assert "× 2 devices" in log
    m1, m2 = (json.loads((d / "manifest.json").read_text()) for d in (one, two))
    assert [s["sha256"] for s in m1["shards"]] == [s["sha256"] for s in m2["shards"]]
    f1 = sorted(p.relative_to(one) for p in (one / "data_recordings").rglob("*.png"))
    f2 = sorted(p.relative_to(two) for p in (two / "data_recordings").rglob("*.png"))
    assert f1 == f2 and len(f1) == m1["summary"]["frames"] > 0
    # Rows are bitwise identical. Frames may differ by float rounding: the partitioned render
    # program fuses differently, which moves a rare pixel by one level of 255.
    for p in f1:
        a, b = (cv2.imread(str(d / p), cv2.IMREAD_UNCHANGED).astype(int) for d in (one, two))
        assert np.abs(a - b).max() <= 1 and np.mean(a != b) < 5e-3, p
    for a, b in zip(m1["flights"], m2["flights"]):
        assert a["tracking_rms_m"] == b["tracking_rms_m"] and a["frames"] == b["frames"]
