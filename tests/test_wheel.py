"""The package as users install it: a wheel built from the sources, installed without ``-e`` into a
fresh virtual environment, whose ``rfodg-generate`` runs a tiny job from a folder outside the
checkout (so its Hydra configuration must come from the installed package, not from a ``conf/``
beside the sources).

The virtual environment sees the site-packages of the Python running the tests for the
dependencies (JAX, MuJoCo, GDAL ...: hundreds of MB that the test need not install again), through
a path file; the test checks that ``rfodg_jax`` itself is imported from the wheel in the virtual
environment, not from this checkout.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from conftest import REPO


def _run(cmd, cwd, env=None, timeout=600):
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    what = " ".join(map(str, cmd))
    assert res.returncode == 0, f"{what} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res.stdout


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the package sources (the checkout gets no build/ or egg-info)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "rfodg_jax", src / "rfodg_jax", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", dist, src], cwd=src)
    (whl,) = dist.glob("rfodg_jax-*.whl")
    return whl


def test_wheel_ships_the_configuration(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "rfodg_jax/conf/config.yaml" in names
    assert "rfodg_jax/conf/sensors/default.yaml" in names
    assert "rfodg_jax/conf/hydra/launcher/slurm.yaml" in names
    assert not any(n.startswith(("conf/", "tests/")) for n in names)


def test_wheel_installed_in_a_fresh_venv_runs_a_job_outside_the_checkout(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    bindir = env_dir / ("Scripts" if os.name == "nt" else "bin")
    py = bindir / "python"
    # The dependencies as the tests' own Python has them, whether that is a virtual environment
    # (``system_site_packages`` would see its base interpreter's, not these) or the system's. A
    # plain path in a .pth file: the .pth files in those folders (an editable install of this
    # checkout among them) are not run, and the venv's own site-packages, with the wheel, comes first.
    venv_site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=tmp_path).strip())
    deps = [p for p in [*site.getsitepackages(), site.getusersitepackages()] if Path(p).is_dir()]
    (venv_site / "_rfodg_test_deps.pth").write_text("".join(f"{p}\n" for p in deps))
    _run([py, "-m", "pip", "install", "--no-deps", "--no-index", "--quiet", wheel], cwd=tmp_path)

    work = tmp_path / "elsewhere"  # outside the checkout: nothing relative to the sources can be found
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{bindir}{os.pathsep}{env['PATH']}"
    where = _run([py, "-c", "import rfodg_jax; print(rfodg_jax.__file__)"], cwd=work, env=env).strip()
    assert Path(where).resolve().is_relative_to(env_dir.resolve()), f"rfodg_jax imported from {where}, not the wheel"

    out = work / "ds"
    _run(
        [
            bindir / "rfodg-generate",
            "trajectory.num_flights=2",
            "trajectory.duration_s=2",
            "output.progress=false",
            "sensors.camera.rate_hz=1",
            # the packaging is under test, not the vehicle: the cheap job (no filter, nominal vehicle)
            "estimator.enabled=false",
            "controller.feedback=truth",
            "vehicle.variability.enabled=false",
            f"output.dir={out}",
        ],
        cwd=work,
        env=env,
    )
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] is True and m["summary"]["flights"] == 2
    assert m["summary"]["rows"] == 2 * 401
    assert all((out / s["path"]).is_file() for s in m["shards"])
    assert (out / "region" / "overview.png").is_file()
    assert m["summary"]["frames"] == 2 * 3  # rows 0, 200 and 400 of each flight
