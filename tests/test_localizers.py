"""Baseline localizers on a real dataset (the default region, 4 flights of 30 s with frames): the TRN particle
filter converges from a wide prior using the terrain alone, its reported covariance covers its
error, and its estimates file is what rfodg-score reads. Truth comes from the dataset's own
columns, not from the filter."""

import numpy as np
import pytest
from conftest import TINY, cfg

from rfodg_jax.localizers import trn
from rfodg_jax.localizers.run import COLUMNS, run_trn


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    from rfodg_jax.job.generate import generate

    out = tmp_path_factory.mktemp("loc") / "ds"
    # the tiny job's shapes (4 flights a batch, 1 s chunks: its compiled programs serve) over 20 s,
    # a frame every 2 s
    generate(
        cfg(
            *TINY,
            "trajectory.num_flights=4",
            "trajectory.duration_s=20",
            "sensors.camera.rate_hz=0.5",
            f"output.dir={out}",
        )
    )
    return out


def _truth_at(root, est):
    from rfodg_jax.dataset.reader import Dataset

    ds = Dataset(root)
    xy = np.full((len(est), 2), np.nan)
    for fid, a in ds.iter_flights(columns=["timestamp", "tx", "ty"]):
        m = est[:, 0] == fid
        r = np.round(est[m, 1] * ds.row_rate_hz).astype(int)
        xy[m] = np.c_[a["tx"][r], a["ty"][r]]
    return xy


def test_trn_converges_from_a_wide_prior_on_the_terrain_alone(flown, tmp_path):
    wide = trn.TrnConfig(n_particles=1024, init_sigma_m=40.0, seed=1)
    res = run_trn(flown, tmp_path / "trn.csv", t_cut_s=2.0, cfg=wide)
    est = np.loadtxt(tmp_path / "trn.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "trn.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == COLUMNS and res["flights"] == 4 and len(est) == res["estimates"] > 0
    truth = _truth_at(flown, est)
    err = np.hypot(*(est[:, 2:4] - truth).T)
    sd = np.sqrt(est[:, 5] + est[:, 8])  # √(trace of the horizontal covariance)
    late = est[:, 1] > 12.0
    print(f"TRN: error {np.median(err[late]):.2f} m median late, σ {np.median(sd[late]):.2f} m; first σ {sd[0]:.1f} m")
    assert np.median(sd[~late][:5]) > 30.0  # it starts as wide as its prior …
    assert np.median(err[late]) < 10.0 and np.median(sd[late]) < 25.0  # … and the terrain narrows it
    assert (err[late] <= 3.0 * np.maximum(sd[late], 1.0)).mean() > 0.9  # inside its own bounds
    # the control: without the terrain (a measurement σ of 1 km) nothing narrows the cloud
    blind = run_trn(
        flown, tmp_path / "blind.csv", 2.0, trn.TrnConfig(n_particles=1024, init_sigma_m=40.0, meas_sigma_m=1e3)
    )
    b = np.loadtxt(tmp_path / "blind.csv", delimiter=",", skiprows=1)
    assert blind["flights"] == 4 and np.median(np.sqrt(b[b[:, 1] > 12, 5] + b[b[:, 1] > 12, 8])) > 40.0


def test_the_visual_chain_registers_frames_to_the_map(flown, tmp_path):
    from rfodg_jax.localizers.run import run_visual

    res = run_visual(flown, tmp_path / "vis.csv", t_cut_s=1.0)
    est = np.loadtxt(tmp_path / "vis.csv", delimiter=",", skiprows=1)
    truth = _truth_at(flown, est)
    err = np.hypot(*(est[:, 2:4] - truth).T)
    print(
        f"visual: {res['matched']}/{res['estimates']} matched, error median {np.median(err):.2f}, max {err.max():.2f} m"
    )
    assert res["flights"] == 4 and res["matched"] >= 0.8 * res["estimates"] > 0
    assert np.median(err) < 2.0 and err.max() < 10.0


def test_rfodg_score_reads_what_the_baselines_write(flown, tmp_path):
    """The TRN estimates file through rfodg-score: its horizontal error statistics equal the ones
    computed here from the dataset's truth, and its NEES uses the written covariance."""
    from rfodg_jax.scoring.run import score

    run_trn(flown, tmp_path / "trn.csv", t_cut_s=2.0, cfg=trn.TrnConfig(n_particles=512, seed=2))
    est = np.loadtxt(tmp_path / "trn.csv", delimiter=",", skiprows=1)
    err = np.hypot(*(est[:, 2:4] - _truth_at(flown, est)).T)
    m = score(flown, tmp_path / "trn.csv", [f"out={tmp_path / 'score'}", "plots.enabled=false"])["metrics"]
    assert m["overall"]["horizontal_error"]["rmse_m"] == pytest.approx(float(np.sqrt(np.mean(err**2))), rel=1e-3)
    assert m["overall"]["nees"] is not None  # the written covariance was read


def test_the_baseline_script_writes_an_estimates_file(flown, tmp_path, capsys):
    import runpy

    mod = runpy.run_path(str(__import__("conftest").REPO / "scripts" / "baseline.py"))
    assert mod["main"](["trn", str(flown), "--t-cut", "2", "--particles", "256", "--out", str(tmp_path / "e.csv")]) == 0
    assert (tmp_path / "e.csv").read_text().splitlines()[0].split(",") == list(COLUMNS)
    assert mod["main"](["trn", str(tmp_path / "nothing_here")]) == 2
    assert "baseline: error:" in capsys.readouterr().err
