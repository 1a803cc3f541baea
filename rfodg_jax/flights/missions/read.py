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
    has_home = m.home_lat_deg is not None and m.home_lon_deg is not None
    if m.waypoints and not has_home and all(math.isnan(w.lat_deg) for w in m.waypoints):
        raise MissionError(
            f"{p}: no item has a position and the plan has no planned home (e.g. a take-off at home followed "
            "by a return to launch), so there is nowhere to fly"
        )
    if len(m.waypoints) < 2:
        raise MissionError(
            f"{p}: the mission has {len(m.waypoints)} flyable waypoint(s); at least 2 are needed"
            + (f" (skipped: {'; '.join(m.warnings)})" if m.warnings else "")
        )
    return m


def _num(v, where: str = "", what: str = "value"):
    """``v`` as a float (None stays None); anything else that is not a finite number is an error
    naming the item."""
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise MissionError(f"{where}: {what} is {v!r}, not a number")
    try:
        x = float(v)
    except ValueError:
        raise MissionError(f"{where}: {what} is {v!r}, not a number") from None
    if not math.isfinite(x):
        raise MissionError(f"{where}: {what} is {v!r}, not a finite number")
    return x


def _check_position(lat, lon, where: str) -> None:
    """A WGS84 position in range (NaN: "here", for take-off and land items)."""
    if math.isnan(lat) and math.isnan(lon):
        return
    if not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 180.0):
        raise MissionError(f"{where}: latitude {lat} / longitude {lon} is outside [-90, 90] / [-180, 180]")


def read_plan(p: Path, loiter_unlimited_s: float = 30.0) -> Mission:
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise MissionError(f"{p} is not a readable JSON plan: {e}") from None
    if not isinstance(doc, dict):
        raise MissionError(f"{p} is not a QGroundControl plan: it holds a JSON {type(doc).__name__}, not an object")
    if doc.get("fileType") != "Plan" or not isinstance(doc.get("mission"), dict):
        raise MissionError(f"{p} is not a QGroundControl plan (fileType {doc.get('fileType')!r}, expected 'Plan')")
    mis = doc["mission"]
    home = mis.get("plannedHomePosition") or [None, None, None]
    if not isinstance(home, list) or len(home) < 3:
        raise MissionError(f"{p}: plannedHomePosition is {home!r}, not [lat, lon, alt]")
    home = [_num(v, f"{p.name} plannedHomePosition", "a coordinate") for v in home[:3]]
    if home[0] is not None and abs(home[0]) < 1e-12 and abs(home[1]) < 1e-12:
        home = [None, None, None]  # QGC writes 0, 0 when the plan has no home
    if home[0] is not None:
        _check_position(home[0], home[1], f"{p.name} plannedHomePosition")
    speed = _num(mis.get("hoverSpeed"), p.name, "hoverSpeed") or _num(mis.get("cruiseSpeed"), p.name, "cruiseSpeed")
    if speed is not None and speed <= 0:
        raise MissionError(f"{p.name}: hoverSpeed / cruiseSpeed is {speed:g} m/s; a speed must be > 0")
    m = Mission(str(p), [], home[0], home[1], home[2], speed)
    state = {"speed": None}
    items = mis.get("items", [])
    if not isinstance(items, list):
        raise MissionError(f"{p}: mission.items is a JSON {type(items).__name__}, not a list")
    for i, item in enumerate(items):
        where = f"{p.name} item {i + 1}"
        if not isinstance(item, dict):
            raise MissionError(f"{where} is a JSON {type(item).__name__}, not an object")
        _plan_item(m, item, where, state, loiter_unlimited_s)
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
    raw = item.get("params") or []
    if not isinstance(raw, list):
        raise MissionError(f"{where}: params is {raw!r}, not a list")
    params = [_num(v, where, f"param {k + 1}") for k, v in enumerate(raw)] + [None] * 7
    if cmd == CHANGE_SPEED:
        if params[1] is not None and params[1] > 0:
            state["speed"] = params[1]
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
    lat, lon = params[4], params[5]
    alt = _num(item.get("Altitude"), where, "Altitude") if item.get("Altitude") is not None else params[6]
    kind = {TAKEOFF: "takeoff", VTOL_TAKEOFF: "takeoff", LAND: "land", VTOL_LAND: "land"}.get(cmd, "waypoint")
    if kind in ("takeoff", "land") and (lat is None or (abs(lat) < 1e-12 and abs(lon or 0) < 1e-12)):
        lat = lon = math.nan  # at home (takeoff) or where the vehicle is (land)
    if lat is None or lon is None:
        raise MissionError(f"{where}: MAV_CMD {cmd} has no latitude/longitude")
    _check_position(lat, lon, where)
    ref = _alt_ref(item, where)
    if alt is None:
        if kind != "land":
            raise MissionError(f"{where}: MAV_CMD {cmd} has no altitude")
        alt, ref = 0.0, TERRAIN
    hold = 0.0
    if cmd in (WAYPOINT, LOITER_TIME):
        hold = params[0] or 0.0
        if hold < 0:
            raise MissionError(f"{where}: hold time (param 1) is {hold:g} s, below 0")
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
            hold,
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
            where = f"{p.name} LineString vertex {k + 1}"
            v = _kml_tuple(tok.split(","), where)
            alt = v[2] if len(v) > 2 and mode not in ("clampToGround",) else 0.0
            m.waypoints.append(Waypoint(v[1], v[0], alt, ref, source=where))
        if m.waypoints:
            break
    if not m.waypoints:
        for tr in root.iter(f"{GX}Track"):
            mode = (tr.findtext(f"{KML}altitudeMode") or tr.findtext(f"{GX}altitudeMode") or "absolute").strip()
            ref = TERRAIN if mode.startswith(("relative", "clamp")) else AMSL
            for k, c in enumerate(tr.iter(f"{GX}coord")):
                where = f"{p.name} gx:coord {k + 1}"
                v = _kml_tuple((c.text or "").split(), where)
                m.waypoints.append(Waypoint(v[1], v[0], v[2] if len(v) > 2 else 0.0, ref, source=where))
            if m.waypoints:
                break
    if not m.waypoints:
        raise MissionError(f"{p}: no LineString or gx:Track with coordinates")
    return m


def _kml_tuple(parts: list, where: str) -> list:
    """A KML coordinate tuple (lon, lat[, alt]) as numbers in range."""
    if len(parts) < 2:
        raise MissionError(f"{where}: coordinate {' '.join(parts)!r} is not lon, lat[, alt]")
    v = [_num(x, where, "coordinate") for x in parts[:3]]
    _check_position(v[1], v[0], where)
    return v


def read_csv(p: Path) -> Mission:
    """Header row with lat, lon, alt (AMSL m) and optionally speed (m/s) and alt_ref (relative|amsl|terrain)."""
    try:
        with p.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise MissionError(f"{p} is not readable: {e}") from None
    except UnicodeDecodeError as e:
        raise MissionError(f"{p} is not UTF-8 text (byte {e.start}: {e.reason}); save it as UTF-8 CSV") from None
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
        where = f"{p.name} row {k + 2}"
        missing = [c for c in (klat, klon, kalt) if r.get(c) in (None, "")]
        if missing:
            raise MissionError(f"{where}: missing {', '.join(missing)}")
        ref = r[kref].strip().lower() if kref and r.get(kref) else AMSL
        if ref not in (RELATIVE, AMSL, TERRAIN):
            raise MissionError(f"{where}: alt_ref {ref!r} is not relative, amsl or terrain")
        lat, lon = _num(r[klat], where, "lat"), _num(r[klon], where, "lon")
        _check_position(lat, lon, where)
        spd = _num(r[kspd], where, "speed") if kspd and r.get(kspd) else None
        if spd is not None and spd <= 0:
            raise MissionError(f"{where}: speed is {spd:g} m/s; a speed must be > 0")
        m.waypoints.append(Waypoint(lat, lon, _num(r[kalt], where, "alt"), ref, speed_mps=spd, source=where))
    return m
