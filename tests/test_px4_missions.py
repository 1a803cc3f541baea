"""Missions flown as PX4 flies a multicopter mission, on the real Taif DEM: straight legs, corner
blends inside the acceptance radius, terrain-following legs, and no flight through rock.

The plans are written here in QGroundControl's JSON layout; the checks use the source DEM through
rasterio and the flown rows, not the planner's internals.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import rasterio
from conftest import TAIF_DEM, cfg

from rfodg_jax.dataset.reader import Dataset
from rfodg_jax.flights.missions.read import MissionError, read_mission
from rfodg_jax.job.generate import generate

HOME = (21.3000, 40.2000)  # in the valley, 704 m
STRAIGHT = [(21.3030, 40.2080), (21.2960, 40.2150), (21.2880, 40.2080), (21.2900, 40.1960), (21.2980, 40.1930)]
TERRAIN = [(21.2950, 40.2150), (21.2960, 40.2300), (21.3010, 40.2250)]  # up the escarpment's foot and back
RIDGE = [(21.2942, 40.2060), (21.2942, 40.2250)]  # 100 m above home: the terrain rises above it on the way
RADIUS_M = 10.0  # mission.acceptance_radius_m (the default)


def dem_m(lat, lon):
    with rasterio.open(TAIF_DEM) as ds:
        return np.array([v[0] for v in ds.sample(list(zip(np.ravel(lon), np.ravel(lat))))], float)


def item(cmd, lat, lon, alt, frame=3, mode=1, hold=0.0, seq=1):
    it = {"type": "SimpleItem", "autoContinue": True, "command": cmd, "doJumpId": seq, "frame": frame,
          "params": [hold, 0, 0, None, lat, lon, alt], "Altitude": alt, "AMSLAltAboveTerrain": None}  # fmt: skip
    if mode is not None:
        it["AltitudeMode"] = mode
    return it


def write_plan(path, items, home, speed_mps):
    doc = {
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "geoFence": {"circles": [], "polygons": [], "version": 2}, "rallyPoints": {"points": [], "version": 2},
        "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": speed_mps,
                    "globalPlanAltitudeMode": 1, "plannedHomePosition": list(home), "items": items},
    }  # fmt: skip
    path.write_text(json.dumps(doc, indent=2))
    return path


@pytest.fixture(scope="module")
def plans(tmp_path_factory):
    if not TAIF_DEM.exists():
        pytest.skip(f"real Taif SRTM DEM not found at {TAIF_DEM} (set RFODG_SHARED_DATA to the shared data folder)")
    d = tmp_path_factory.mktemp("plans")
    home_ground = float(dem_m([HOME[0]], [HOME[1]])[0])
    # Relative altitude 300 m: the straight legs clear the source DEM by ≥ 47 m everywhere.
    pts = [HOME, *STRAIGHT]
    legs_max = max(
        dem_m(np.linspace(a[0], b[0], 400), np.linspace(a[1], b[1], 400)).max() for a, b in itertools.pairwise(pts)
    )
    assert home_ground + 300.0 - legs_max >= 47.0
    straight = [item(22, *HOME, 300.0, seq=1)] + [item(16, a, b, 300.0, seq=i + 2) for i, (a, b) in enumerate(STRAIGHT)]
    terrain = [item(22, *TERRAIN[0], 80.0, frame=10, mode=None, seq=1)]
    terrain += [item(16, a, b, 80.0, frame=10, mode=None, seq=i + 2) for i, (a, b) in enumerate(TERRAIN[1:])]
    ridge_home = float(dem_m([RIDGE[0][0]], [RIDGE[0][1]])[0])
    terrain_home = float(dem_m([TERRAIN[0][0]], [TERRAIN[0][1]])[0])
    ridge = [item(22, *RIDGE[0], 100.0, seq=1), item(16, *RIDGE[1], 100.0, seq=2)]
    return {
        "straight": write_plan(d / "straight.plan", straight, (*HOME, home_ground), 10.0),
        "terrain": write_plan(d / "terrain.plan", terrain, (*TERRAIN[0], terrain_home), 5.0),
        "ridge": write_plan(d / "ridge.plan", ridge, (*RIDGE[0], ridge_home), 10.0),
        "home_ground_m": home_ground,
    }  # fmt: skip


def job(plans, files, out, *extra):
    return cfg(
        f"terrain.dem={TAIF_DEM}", "trajectory=mission", f"mission.file=[{','.join(str(plans[f]) for f in files)}]",
        f"mission.num_flights={len(files)}", "render.enabled=false", "output.progress=false", f"output.dir={out}",
        *extra,
    )  # fmt: skip


@pytest.fixture(scope="module")
def flown(plans, tmp_path_factory):
    """The three plans flown in one job (one compile); the ridge plan with on_terrain_conflict=fly."""
    out = tmp_path_factory.mktemp("px4") / "ds"
    # flown on the truth: these tests check the path model's geometry to decimetres, which the
    # estimator's GPS-driven wander (metres; tests/test_estimator.py) would hide
    truth = ("estimator.enabled=false", "controller.feedback=truth")
    generate(job(plans, ["straight", "terrain", "ridge"], out, "mission.on_terrain_conflict=fly", *truth))
    return Dataset(out)


def test_straight_legs_are_flown_as_planned(flown, plans):
    m = flown.manifest
    f = m["flights"][0]
    a = flown.flight_arrays(0)
    X = np.c_[a["tx"], a["ty"], a["tz"]]
    W = np.asarray(f["waypoints_world"])
    assert not f["crashed"] and f["path_model"] == "px4_straight_legs" and f["acceptance_radius_m"] == RADIUS_M
    assert m["mission"]["files"][0]["path_model"]["model"] == "px4_straight_legs"
    # The waypoints are the plan's: 300 m above the home's ground, where QGC puts them.
    wgs = np.asarray(f["waypoints_wgs84"])
    lon, lat = wgs[:, 0], wgs[:, 1]
    np.testing.assert_allclose(lat, [HOME[0], *(p[0] for p in STRAIGHT)], atol=1e-7)
    np.testing.assert_allclose(lon, [HOME[1], *(p[1] for p in STRAIGHT)], atol=1e-7)
    np.testing.assert_allclose(W[:, 2], plans["home_ground_m"] + 300.0, atol=1.0)  # the DEM's own bilinear home
    for w in W:  # every waypoint passed within the acceptance radius horizontally and 1 m vertically
        dh = np.hypot(X[:, 0] - w[0], X[:, 1] - w[1])
        i = int(np.argmin(dh))
        assert dh[i] <= RADIUS_M and abs(X[i, 2] - w[2]) <= 1.0
    # Outside the corner blends the track is on the straight legs (cross-track distance, 3-D).
    near_wp = np.min([np.hypot(X[:, 0] - w[0], X[:, 1] - w[1]) for w in W], axis=0) <= RADIUS_M
    cross = _distance_to_polyline(X[~near_wp][::20], W)
    assert cross.max() <= RADIUS_M and np.percentile(cross, 99) < 0.5
    assert _distance_to_polyline(X[::20], W).max() <= RADIUS_M
    # The planned and flown heights above terrain: the plan's ≥ 47 m clearance, and recorded.
    assert f["planned_min_agl_m"] >= 47.0 and f["flown_min_agl_m"] >= 47.0
    assert abs(f["flown_min_agl_m"] - f["planned_min_agl_m"]) < 1.0


def test_terrain_frame_legs_hold_their_height_above_the_terrain(flown):
    """Every item in MAV_FRAME_GLOBAL_TERRAIN_ALT at 80 m: along every leg the height above the
    DEM stays within ±5 m of 80 m, or within what the climb (3 m/s) and descent (1.5 m/s) limits
    allow at the flown speed, computed here from the terrain under the flown track."""
    f = flown.manifest["flights"][1]
    a = flown.flight_arrays(1)
    assert not f["crashed"] and f["waypoint_altitude_refs"][1:] == ["terrain", "terrain"]
    rows = np.arange(0, len(a["timestamp"]), 40)  # 5 Hz
    t, h = a["timestamp"][rows], a["terrain_elevation"][rows].astype(float)
    agl = a["tz"][rows] - h
    # The terrain is smoothed over mission.terrain_smoothing_m (40 m) without cutting its crests:
    # the highest ground within that distance along the track is what the height is held above.
    d = np.r_[0.0, np.cumsum(np.hypot(np.diff(a["tx"][rows]), np.diff(a["ty"][rows])))]
    crest = np.where(np.abs(d[None, :] - d[:, None]) <= 40.0, h[None, :], -np.inf).max(axis=1)
    # The most a rate-limited follower must be above its target: crests behind it that it cannot
    # yet have descended from (1.5 m/s), and crests ahead that it must already be climbing to (3 m/s).
    dt = t[None, :] - t[:, None]  # t' − t
    behind = np.where(dt <= 0, crest[None, :] - h[:, None] + 1.5 * dt, -np.inf).max(axis=1)
    ahead = np.where(dt >= 0, crest[None, :] - h[:, None] - 3.0 * dt, -np.inf).max(axis=1)
    allow = np.maximum(np.maximum(behind, ahead), 0.0)
    assert agl.min() >= 80.0 - 5.0
    assert np.all(agl <= 80.0 + 5.0 + allow)
    inside = allow < 1.0  # where neither the limits nor the crests bind, it holds ±5 m
    assert inside.sum() > 100 and np.abs(agl[inside] - 80.0).max() <= 5.0
    # The record: the commanded height at every route vertex, the planned and flown minimum.
    assert f["waypoint_agl_m"] == [80.0, 80.0, 80.0] and f["flown_min_agl_m"] >= 75.0
    assert np.allclose([v for v in f["route_agl_m"] if v is not None], 80.0, atol=0.5)


def test_a_straight_leg_into_a_ridge_is_refused_by_default_and_crashes_when_flown(plans, flown, tmp_path):
    out = tmp_path / "refused"
    with pytest.raises(MissionError) as e:
        generate(job(plans, ["ridge"], out))
    msg = str(e.value)
    assert (
        "ridge.plan: flight 0, leg waypoint 1 → 2" in msg and "than mission.terrain_clearance_m = 10 m from lat" in msg
    )
    lat, lon = (float(v) for v in msg.split("from lat ")[1].split(" (t")[0].replace(" lon", "").split(","))
    assert RIDGE[0][0] - 1e-3 < lat < RIDGE[1][0] + 1e-3 and RIDGE[0][1] < lon < RIDGE[1][1]
    ground = float(dem_m([lat], [lon])[0])  # where it begins, the ridge is really there (source DEM, ±1 m)
    assert ground == pytest.approx(float(dem_m([RIDGE[0][0]], [RIDGE[0][1]])[0]) + 100.0 - 10.0, abs=8.0)
    assert not out.exists()  # nothing written
    # With on_terrain_conflict=fly: flown, recorded as crashed, warned in the manifest.
    m = flown.manifest
    f = m["flights"][2]
    assert f["crashed"] and f["terrain_conflict"]["leg"] == [0, 1] and f["planned_min_agl_m"] < 0
    assert any(
        "ridge.plan: flight 2, leg waypoint 1 → 2" in w and "flown anyway" in w for w in m["mission"]["warnings"]
    )
    assert f["crash_position"][0] < np.asarray(f["waypoints_world"])[1][0]  # before the far waypoint


def test_redraw_draws_the_offset_again_until_the_path_clears(plans, tmp_path):
    """Random offsets up to 1 km: each flight's variation is drawn again until its path clears the
    terrain (the recorded draw count says how often); without redraw the same config is refused."""
    from rfodg_jax.flights.missions.plan import MissionConfig, plan_flights
    from rfodg_jax.terrain import region as terrain

    region = terrain.load_region(TAIF_DEM)
    mc = MissionConfig(file=str(plans["ridge"]), offset_m=1000.0, margin_m=0.0)
    with pytest.raises(MissionError, match=r"comes closer to the terrain than mission\.terrain_clearance_m"):
        plan_flights(mc, region, 0, np.arange(6))
    mc = MissionConfig(**{**mc.__dict__, "on_terrain_conflict": "redraw"})
    _, info, _, recs, _ = plan_flights(mc, region, 0, np.arange(6))
    assert max(r["draws"] for r in recs) > 1
    for tr in trajs_points(recs):  # every path clears the source DEM (rasterio)
        lon, lat = region.frame.to_wgs84(tr[:, 0], tr[:, 1])
        assert np.all(tr[:, 2] - dem_m(lat, lon) >= 10.0 - 5.0)  # nearest SRTM cell vs bilinear: ±5 m on slopes


def trajs_points(recs):
    """Each flight's route sampled every 2 m along its straight legs (world x, y, z)."""
    out = []
    for r in recs:
        R = np.asarray(r["route_world"])
        seg = [np.linspace(a, b, max(2, int(np.linalg.norm(b - a) / 2))) for a, b in itertools.pairwise(R)]
        out.append(np.concatenate(seg))
    return out


def _distance_to_polyline(X, W):
    best = np.full(len(X), np.inf)
    for a, b in itertools.pairwise(W):
        d = b - a
        u = np.clip(((X - a) @ d) / (d @ d), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(X - (a + u[:, None] * d), axis=1))
    return best


# ---------------------------------------------------------------------------------------------- bad files


def _plan_doc(items, home=(21.3, 40.2, 700.0)):
    return {"fileType": "Plan", "version": 1, "mission": {"plannedHomePosition": list(home), "hoverSpeed": 5,
                                                          "items": items}}  # fmt: skip


OK = item(16, 21.3, 40.2, 50.0)
BAD_PLANS = [
    ("[1, 2, 3]", r"not a QGroundControl plan: it holds a JSON list, not an object"),
    (_plan_doc([item(16, float("nan"), 40.2, 50.0), OK]), r"item 1: param 5 is nan, not a finite"),
    (_plan_doc([item(16, 21.3, float("inf"), 50.0), OK]), r"item 1: param 6 is inf, not a finite"),
    (_plan_doc([item(16, 95.0, 40.2, 50.0), OK]), r"item 1: latitude 95.0 .* outside \[-90, 90\]"),
    (_plan_doc([item(16, 21.3, 40.2, float("nan")), OK]), r"item 1: (param 7|Altitude) is nan, not a finite"),
    (_plan_doc([{**item(16, 21.3, 40.2, 50.0), "params": [0, 0, 0, None, "north", 40.2, 50]}, item(16, 21.3, 40.2, 5)]),
     r"item 1: param 5 is 'north', not a number"),
    (_plan_doc([item(22, 0.0, 0.0, 30.0), {"type": "SimpleItem", "command": 20, "params": [0] * 7}], home=(0, 0, 0)),
     r"no item has a position and the plan has no planned home"),
    (_plan_doc(["waypoint", item(16, 21.3, 40.2, 5)]), r"item 1 is a JSON str, not an object"),
]  # fmt: skip


@pytest.mark.parametrize("doc, error", BAD_PLANS)
def test_a_bad_plan_is_one_clear_error_naming_the_file_and_item(tmp_path, doc, error):
    p = tmp_path / "bad.plan"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))  # json writes NaN / Infinity as Python does
    with pytest.raises(MissionError, match=error) as e:
        read_mission(p)
    assert "bad.plan" in str(e.value)


def test_a_hold_that_would_exhaust_memory_is_refused(tmp_path, plans):
    from rfodg_jax.flights.missions.plan import MissionConfig, plan_flights
    from rfodg_jax.terrain import region as terrain

    doc = _plan_doc([item(22, *HOME, 300.0), item(16, *STRAIGHT[0], 300.0, hold=1e9)], home=(*HOME, 704.0))
    p = tmp_path / "hold.plan"
    p.write_text(json.dumps(doc))
    with pytest.raises(MissionError, match=r"hold.plan item 2: hold of 1e\+09 s is longer than mission.max_duration_s"):
        plan_flights(MissionConfig(file=str(p)), terrain.load_region(TAIF_DEM), 0, [0])


@pytest.mark.parametrize(
    "name, content, error",
    [
        ("short.csv", "lat,lon,alt\n21.3,40.2,50\n21.31,,50\n", r"short.csv row 3: missing lon"),
        ("latin.csv", b"lat,lon,alt,note\n21.3,40.2,50,caf\xe9\n21.31,40.21,50,x\n", r"latin.csv is not UTF-8 text"),
        (
            "words.csv",
            "lat,lon,alt\n21.3,40.2,fifty\n21.31,40.21,50\n",
            r"words.csv row 2: alt is 'fifty', not a number",
        ),
        (
            "bad.kml",
            '<kml xmlns="http://www.opengis.net/kml/2.2"><Placemark><LineString><coordinates>40.2,21.3,50 '
            "40.2,north,50</coordinates></LineString></Placemark></kml>",
            r"bad.kml LineString vertex 2: coordinate is 'north', not a number",
        ),
        (
            "empty.kml",
            '<kml xmlns="http://www.opengis.net/kml/2.2" xmlns:gx="http://www.google.com/kml/ext/2.2"><Placemark>'
            "<gx:Track><gx:coord>40.2 21.3 50</gx:coord><gx:coord></gx:coord></gx:Track></Placemark></kml>",
            r"empty.kml gx:coord 2: coordinate '' is not lon, lat\[, alt\]",
        ),
    ],
)
def test_a_bad_csv_or_kml_is_one_clear_error_naming_the_file_and_row(tmp_path, name, content, error):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(MissionError, match=error):
        read_mission(p)


def test_bad_missions_through_the_command_are_one_line_and_exit_2(tmp_path, plans):
    """Through rfodg-generate a bad mission is one line on stderr, exit status 2, nothing written."""
    import subprocess
    import sys

    p = tmp_path / "bad.plan"
    p.write_text("[1, 2]")
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "rfodg_jax.job.cli", "trajectory=mission", f"mission.file={p}",
           f"terrain.dem={TAIF_DEM}", f"output.dir={out}"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0 and "bad.plan is not a QGroundControl plan" in res.stderr
    assert not out.exists()


def test_mission_clearance_is_kept_above_the_dsm(plans, tmp_path):
    """With terrain.dsm the planner's clearance check is against the surface: the straight plan
    clears the bare-earth DEM by ≥ 47 m but not a 60 m canopy on it (cleared around home, so the
    relative altitudes, above the surface under home as PX4's are above where it armed, stay put)."""
    from rfodg_jax.flights.missions.plan import MissionConfig, plan_flights
    from rfodg_jax.terrain import region as terrain

    with rasterio.open(TAIF_DEM) as ds:
        z = ds.read(1).astype(np.float32)
        profile = {**ds.profile, "dtype": "float32", "nodata": None}
        col, row = ~ds.transform * (HOME[1], HOME[0])
        rr, cc = np.mgrid[0 : ds.height, 0 : ds.width]
        canopy = np.where(np.hypot(rr - row, cc - col) > 10, 60.0, 0.0)  # beyond ≈ 300 m of home
        dsm = np.where(z == ds.nodata, np.nan, z + canopy).astype(np.float32)
    with rasterio.open(tmp_path / "dsm.tif", "w", **profile) as out:
        out.write(dsm, 1)
    mc = MissionConfig(file=str(plans["straight"]))
    plan_flights(mc, terrain.load_region(TAIF_DEM), 0, [0])  # clears the DEM
    with pytest.raises(MissionError, match=r"straight\.plan: flight 0, leg .* mission\.terrain_clearance_m"):
        plan_flights(mc, terrain.load_region(TAIF_DEM, dsm_path=tmp_path / "dsm.tif"), 0, [0])
