"""Reading missions: QGroundControl ``.plan`` (JSON, fileType Plan), KML (LineString or gx:Track)
and CSV (lat, lon, alt[, speed]) into one geodetic waypoint list. No terrain here: altitudes keep
their reference (relative to home, AMSL, or above terrain) for :mod:`rfodg_jax.flights.missions.plan`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

from rfodg_jax.core.errors import RfodgError


class MissionError(RfodgError):
    """A mission file that cannot be flown as given."""


RELATIVE, AMSL, TERRAIN = "relative", "amsl", "terrain"
# QGroundControl's AltitudeMode and MAVLink's MAV_FRAME → our altitude reference.
_ALT_MODE = {1: RELATIVE, 2: AMSL, 3: TERRAIN, 4: TERRAIN}
_FRAME = {3: RELATIVE, 6: RELATIVE, 0: AMSL, 5: AMSL, 10: TERRAIN, 11: TERRAIN}
# MAV_CMD numbers this engine flies, and those it knows but does not fly (skipped with a warning).
TAKEOFF, WAYPOINT, LOITER_UNLIM, LOITER_TURNS, LOITER_TIME, RTL, LAND = 22, 16, 17, 18, 19, 20, 21
VTOL_TAKEOFF, VTOL_LAND, CHANGE_SPEED = 84, 85, 178
_SKIPPED = {
    2000: "IMAGE_START_CAPTURE",
    2001: "IMAGE_STOP_CAPTURE",
    203: "DO_DIGICAM_CONTROL",
    530: "SET_CAMERA_MODE",
    206: "DO_SET_CAM_TRIGG_DIST",
    214: "DO_SET_CAM_TRIGG_INTERVAL",
    195: "DO_SET_ROI_LOCATION",
    197: "DO_SET_ROI_NONE",
    201: "DO_SET_ROI",
    205: "DO_MOUNT_CONTROL",
    1000: "DO_GIMBAL_MANAGER_PITCHYAW",
    3000: "DO_VTOL_TRANSITION",
    179: "DO_SET_HOME",
    2500: "VIDEO_START_CAPTURE",
    2501: "VIDEO_STOP_CAPTURE",
    112: "CONDITION_DELAY",
    177: "DO_JUMP",
    189: "DO_LAND_START",
    200: "DO_CONTROL_VIDEO",
    183: "DO_SET_SERVO",
}


@dataclasses.dataclass
class Waypoint:
    lat_deg: float
    lon_deg: float
    alt_m: float
    alt_ref: str  # RELATIVE (to home), AMSL, TERRAIN (above the DEM)
    hold_s: float = 0.0
    speed_mps: float | None = None  # speed toward this waypoint (None: the mission's current speed)
    kind: str = "waypoint"  # takeoff | waypoint | loiter | land | rtl
    source: str = ""  # where it came from, for messages


@dataclasses.dataclass
class Mission:
    source: str
    waypoints: list
    home_lat_deg: float | None = None
    home_lon_deg: float | None = None
    home_amsl_m: float | None = None
    speed_mps: float | None = None  # the plan's default (multirotor: hoverSpeed)
    warnings: list = dataclasses.field(default_factory=list)


def read_mission(path, loiter_unlimited_s: float = 30.0) -> Mission:
    p = Path(path).expanduser()
    if not p.is_file():
        raise MissionError(f"mission file not found: {p}")
    suffix = p.suffix.lower()
    if suffix == ".plan":
        m = read_plan(p, loiter_unlimited_s)
    elif suffix == ".kml":
        m = read_kml(p)
    elif suffix == ".csv":
        m = read_csv(p)
    else:
        raise MissionError(f"{p}: unknown mission format {suffix!r} (use a QGroundControl .plan, .kml or .csv)")
    if len(m.waypoints) < 2:
        raise MissionError(
            f"{p}: the mission has {len(m.waypoints)} flyable waypoint(s); at least 2 are needed"
            + (f" (skipped: {'; '.join(m.warnings)})" if m.warnings else "")
        )
    return m


def _num(v):
    return None if v is None else float(v)


def read_plan(p: Path, loiter_unlimited_s: float = 30.0) -> Mission:
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise MissionError(f"{p} is not a readable JSON plan: {e}") from None
    if doc.get("fileType") != "Plan" or "mission" not in doc:
        raise MissionError(f"{p} is not a QGroundControl plan (fileType {doc.get('fileType')!r}, expected 'Plan')")
    mis = doc["mission"]
    home = mis.get("plannedHomePosition") or [None, None, None]
    if home[0] is not None and abs(home[0]) < 1e-12 and abs(home[1]) < 1e-12:
        home = [None, None, None]  # QGC writes 0, 0 when the plan has no home
    speed = _num(mis.get("hoverSpeed")) or _num(mis.get("cruiseSpeed"))
    m = Mission(str(p), [], _num(home[0]), _num(home[1]), _num(home[2]), speed)
    state = {"speed": None}
    for i, item in enumerate(mis.get("items", [])):
        _plan_item(m, item, f"{p.name} item {i + 1}", state, loiter_unlimited_s)
    return m


def _alt_ref(item, where):
    mode = item.get("AltitudeMode")
    if mode in _ALT_MODE:
        return _ALT_MODE[mode]
    frame = item.get("frame")
    if frame in _FRAME:
        return _FRAME[frame]
    raise MissionError(
        f"{where}: altitude frame {frame!r} / AltitudeMode {mode!r} is not one this engine resolves "
        "(relative 3, AMSL 0, terrain 10)"
    )


def _plan_item(m: Mission, item, where, state, loiter_unlimited_s):
    if item.get("type") == "ComplexItem":
        kind = item.get("complexItemType", "?")
        inner = item.get("TransectStyleComplexItem", {}).get("Items") or item.get("Items") or []
        if not inner:
            raise MissionError(
                f"{where}: complex item '{kind}' carries no generated Items (QGroundControl stores "
                "them for surveys and corridor scans it has laid out; this one has none), so it "
                "cannot be flown; lay it out in QGroundControl and save the plan again"
            )
        for j, sub in enumerate(inner):
            _plan_item(m, sub, f"{where} ({kind} item {j + 1})", state, loiter_unlimited_s)
        return
    cmd = item.get("command")
    params = list(item.get("params") or []) + [None] * 7
    if cmd == CHANGE_SPEED:
        if params[1] is not None and float(params[1]) > 0:
            state["speed"] = float(params[1])
        return
    if cmd not in (TAKEOFF, VTOL_TAKEOFF, WAYPOINT, LOITER_UNLIM, LOITER_TURNS, LOITER_TIME, RTL, LAND, VTOL_LAND):
        name = _SKIPPED.get(cmd, "unknown")
        m.warnings.append(f"{where}: MAV_CMD {cmd} ({name}) is not flown; skipped")
        return
    if cmd in (VTOL_TAKEOFF, VTOL_LAND):
        m.warnings.append(
            f"{where}: VTOL {'takeoff' if cmd == VTOL_TAKEOFF else 'land'} (MAV_CMD {cmd}) flown as a multirotor one"
        )
    if cmd == RTL:
        m.waypoints.append(Waypoint(math.nan, math.nan, math.nan, RELATIVE, 0.0, state["speed"], "rtl", where))
        return
    lat, lon = _num(params[4]), _num(params[5])
    alt = _num(item.get("Altitude")) if item.get("Altitude") is not None else _num(params[6])
    kind = {TAKEOFF: "takeoff", VTOL_TAKEOFF: "takeoff", LAND: "land", VTOL_LAND: "land"}.get(cmd, "waypoint")
    if kind in ("takeoff", "land") and (lat is None or (abs(lat) < 1e-12 and abs(lon or 0) < 1e-12)):
        lat = lon = math.nan  # at home (takeoff) or where the vehicle is (land)
    if lat is None or lon is None:
        raise MissionError(f"{where}: MAV_CMD {cmd} has no latitude/longitude")
    ref = _alt_ref(item, where)
    if alt is None:
        if kind != "land":
            raise MissionError(f"{where}: MAV_CMD {cmd} has no altitude")
        alt, ref = 0.0, TERRAIN
    hold = 0.0
    if cmd in (WAYPOINT, LOITER_TIME):
        hold = float(params[0] or 0.0)
    elif cmd in (LOITER_UNLIM, LOITER_TURNS):
        hold = loiter_unlimited_s
        m.warnings.append(
            f"{where}: MAV_CMD {cmd} (loiter {'unlimited' if cmd == LOITER_UNLIM else 'turns'}) flown as "
            f"a {hold:g} s hold (mission.loiter_unlimited_s)"
        )
    m.waypoints.append(
        Waypoint(
            lat,
            lon,
            alt,
            ref,
            max(hold, 0.0),
            state["speed"],
            "loiter" if cmd in (LOITER_TIME, LOITER_UNLIM, LOITER_TURNS) else kind,
            where,
        )
    )


KML = "{http://www.opengis.net/kml/2.2}"
GX = "{http://www.google.com/kml/ext/2.2}"


def read_kml(p: Path) -> Mission:
    try:
        root = ET.parse(p).getroot()
    except (OSError, ET.ParseError) as e:
        raise MissionError(f"{p} is not readable KML: {e}") from None
    m = Mission(str(p), [])
    for ls in root.iter(f"{KML}LineString"):
        mode = (ls.findtext(f"{KML}altitudeMode") or ls.findtext(f"{GX}altitudeMode") or "clampToGround").strip()
        ref = {
            "absolute": AMSL,
            "relativeToGround": TERRAIN,
            "clampToGround": TERRAIN,
            "relativeToSeaFloor": AMSL,
            "clampToSeaFloor": AMSL,
        }.get(mode, AMSL)
        for k, tok in enumerate((ls.findtext(f"{KML}coordinates") or "").split()):
            v = [float(x) for x in tok.split(",")]
            alt = v[2] if len(v) > 2 and mode not in ("clampToGround",) else 0.0
            m.waypoints.append(Waypoint(v[1], v[0], alt, ref, source=f"{p.name} LineString vertex {k + 1}"))
        if m.waypoints:
            break
    if not m.waypoints:
        for tr in root.iter(f"{GX}Track"):
            mode = (tr.findtext(f"{KML}altitudeMode") or tr.findtext(f"{GX}altitudeMode") or "absolute").strip()
            ref = TERRAIN if mode.startswith(("relative", "clamp")) else AMSL
            for k, c in enumerate(tr.iter(f"{GX}coord")):
                v = [float(x) for x in c.text.split()]
                m.waypoints.append(
                    Waypoint(v[1], v[0], v[2] if len(v) > 2 else 0.0, ref, source=f"{p.name} gx:coord {k + 1}")
                )
            if m.waypoints:
                break
    if not m.waypoints:
        raise MissionError(f"{p}: no LineString or gx:Track with coordinates")
    return m


def read_csv(p: Path) -> Mission:
    """Header row with lat, lon, alt (AMSL m) and optionally speed (m/s) and alt_ref (relative|amsl|terrain)."""
    try:
        rows = list(csv.DictReader(p.open(newline="")))
    except OSError as e:
        raise MissionError(f"{p} is not readable: {e}") from None
    if not rows:
        raise MissionError(f"{p}: no rows")
    keys = {k.strip().lower(): k for k in rows[0]}
    pick = lambda *names: next((keys[n] for n in names if n in keys), None)
    klat, klon, kalt = pick("lat", "latitude"), pick("lon", "lng", "longitude"), pick("alt", "altitude", "alt_m")
    if not (klat and klon and kalt):
        raise MissionError(f"{p}: needs lat, lon and alt columns (has {list(rows[0])})")
    kspd, kref = pick("speed", "speed_mps"), pick("alt_ref", "altitude_ref")
    m = Mission(str(p), [])
    for k, r in enumerate(rows):
        try:
            ref = r[kref].strip().lower() if kref and r[kref] else AMSL
            if ref not in (RELATIVE, AMSL, TERRAIN):
                raise ValueError(f"alt_ref {ref!r}")
            m.waypoints.append(
                Waypoint(
                    float(r[klat]),
                    float(r[klon]),
                    float(r[kalt]),
                    ref,
                    speed_mps=float(r[kspd]) if kspd and r[kspd] else None,
                    source=f"{p.name} row {k + 2}",
                )
            )
        except ValueError as e:
            raise MissionError(f"{p} row {k + 2}: {e}") from None
    return m
