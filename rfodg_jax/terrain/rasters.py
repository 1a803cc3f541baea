"""Opening a GeoTIFF (or any raster GDAL reads) that is to be placed in the world frame: one clear
error naming the file for what cannot be (missing, not a raster, no CRS, a rotated geotransform).
Shared by the elevation rasters (:mod:`.region`) and the orthophotos (:mod:`.imagery`).

**Local files only, unless ``terrain.allow_remote=true``.** GDAL follows whatever a path names, so
without the setting these are refused before anything is opened (nothing is fetched):

* URLs (``http://``, ``https://``, ``s3://``, ``gs://``, ``ftp://``, … and ``vrt://``) and GDAL
  network connection strings (``WMS:``, ``PG:``, ``EEDAI:``, …);
* GDAL virtual file systems (``/vsicurl/``, ``/vsis3/``, ``/vsigs/``, ``/vsiaz/``, ``/vsimem/``,
  ``/vsistdin/``, …). The archive readers ``/vsizip/``, ``/vsitar/``, ``/vsigzip/``, ``/vsi7z/`` and
  ``/vsirar/`` over a *local* archive are local and allowed; over a remote one
  (``/vsizip//vsicurl/https://…``) they are not;
* a VRT (a ``.vrt`` file, or any file whose header is ``<VRTDataset``) with a source that is one of
  the above (every ``SourceFilename`` / ``SourceDataset`` of the XML, ``relativeToVRT`` resolved,
  nested VRTs followed), and GDAL web-service descriptions (``<GDAL_WMS>``, ``<GDAL_WMTS>``). A
  local VRT over local files (a ``gdalbuildvrt`` mosaic of tiles) is allowed; a source file it
  names that does not exist is an error naming it. A raster that opens with a network driver
  (WMS, WMTS, WCS, EEDA, STACIT, …) is refused after opening.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import rasterio

from rfodg_jax.core.errors import TerrainError

ALLOW_HINT = "remote and virtual rasters are refused unless terrain.allow_remote=true"
# GDAL's archive readers: local when what they read is a local archive
LOCAL_ARCHIVES = ("/vsizip/", "/vsitar/", "/vsigzip/", "/vsi7z/", "/vsirar/")
# GDAL connection-string prefixes that reach a server
NETWORK_PREFIXES = frozenset({
    "WMS", "WMTS", "WCS", "PG", "MYSQL", "OCI", "MSSQL", "ODBC", "EEDA", "EEDAI", "DAAS", "NGW", "PLSCENES",
    "PLMOSAIC", "COUCHDB", "STACIT", "STACTA", "OGCAPI", "HTTP",
})  # fmt: skip
# GDAL raster drivers (upper case) that read from a server
NETWORK_DRIVERS = frozenset({
    "WMS", "WMTS", "WCS", "HTTP", "EEDA", "EEDAI", "DAAS", "NGW", "PLMOSAIC", "PLSCENES", "STACIT", "STACTA",
    "OGCAPI", "POSTGISRASTER",
})  # fmt: skip
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_PREFIX = re.compile(r"^([A-Za-z][A-Za-z0-9_]+):")  # DRIVER:... (two letters at least: not a drive letter)
_NESTED_VSI = re.compile(r"""[:"']/vsi""")  # e.g. NETCDF:"/vsicurl/https://…":z
_SNIFF_BYTES = 1024  # GDAL's VRT driver looks for <VRTDataset in the first 1 KB too


def remote_kind(path) -> str | None:
    """Why ``path`` is not a local file ("a URL", "a GDAL virtual file system (/vsicurl/)", "a GDAL
    network connection (PG:)"), or None for a local path (including an archive reader over a local
    archive, e.g. ``/vsizip/tiles.zip/dem.tif``)."""
    s = os.fspath(path)
    if s.startswith("file://"):
        return remote_kind(s[len("file://") :])
    if s.startswith("/vsi"):
        for archive in LOCAL_ARCHIVES:
            if s.startswith(archive):
                inner = s[len(archive) :]
                if inner.startswith("{"):  # /vsizip/{/path/archive.zip}/inside
                    inner = inner[1:].split("}", 1)[0]
                inner = "/" + inner.lstrip("/")
                return remote_kind(inner)
        end = s.find("/", 1)
        return f"a GDAL virtual file system ({s[: end + 1] if end > 0 else s})"
    if _SCHEME.match(s) or "://" in s:
        return "a URL"
    if _NESTED_VSI.search(s):
        return "a GDAL virtual file system"
    m = _PREFIX.match(s)
    if m and m.group(1).upper() in NETWORK_PREFIXES:
        return f"a GDAL network connection ({m.group(1)}:)"
    return None


def _is_plain_path(s: str) -> bool:
    """A path to a file on this machine (not /vsi…, not a DRIVER:connection string)."""
    return not s.startswith("/vsi") and not (_PREFIX.match(s) and not Path(s).exists())


def _header(p: Path) -> bytes:
    try:
        with open(p, "rb") as f:
            return f.read(_SNIFF_BYTES)
    except OSError:
        return b""


def is_vrt(path) -> bool:
    """A GDAL VRT: a ``.vrt`` name, or a header that holds ``<VRTDataset`` (as GDAL's VRT driver tells)."""
    p = Path(path)
    return p.suffix.lower() == ".vrt" or b"<VRTDataset" in _header(p)


def vrt_sources(path) -> list[str]:
    """The datasets a local VRT file reads: every ``SourceFilename`` and ``SourceDataset`` element
    (GDAL matches names case-insensitively), ``relativeToVRT`` ones resolved against its folder."""
    p = Path(path)
    try:
        root = ET.parse(p).getroot()
    except (ET.ParseError, OSError) as e:
        raise TerrainError(f"VRT file {p} cannot be read as XML: {e}") from None
    out = []
    for el in root.iter():
        if not isinstance(el.tag, str) or el.tag.lower() not in ("sourcefilename", "sourcedataset"):
            continue
        name = (el.text or "").strip()
        if not name:
            continue
        attrs = {k.lower(): v for k, v in el.attrib.items()}
        try:
            relative = int(attrs.get("relativetovrt", "0").strip() or 0) != 0
        except ValueError:
            relative = False
        if relative and remote_kind(name) is None and not os.path.isabs(name) and _is_plain_path(name):
            name = str(p.parent / name)
        out.append(name)
    return out


def check_local(path, what: str, allow_remote: bool = False) -> None:
    """Refuse (TerrainError) a ``path`` that is remote or virtual, or a VRT with such a source,
    unless ``allow_remote``. Reads only local files (the VRTs' XML); fetches nothing."""
    if allow_remote:
        return
    s = os.fspath(path)
    why = remote_kind(s)
    if why is not None:
        raise TerrainError(f"{what} file {s} is {why}, not a local file; {ALLOW_HINT}")
    if _is_plain_path(s) and Path(s).is_file():
        _check_vrt_sources(Path(s), Path(s), what, set())


def _check_vrt_sources(p: Path, top: Path, what: str, seen: set) -> None:
    head = _header(p)
    for tag in (b"<GDAL_WMS", b"<GDAL_WMTS"):
        if tag in head:
            service = tag[1:].decode()
            raise TerrainError(
                f"{what} file {top} is a {service} web-service description, not a local raster; {ALLOW_HINT}"
            )
    if not (p.suffix.lower() == ".vrt" or b"<VRTDataset" in head):
        return
    key = p.resolve()
    if key in seen:
        return  # GDAL refuses a VRT that includes itself; nothing more to check here
    seen.add(key)
    via = "" if p == top else f" (through {p})"
    for src in vrt_sources(p):
        why = remote_kind(src)
        if why is not None:
            raise TerrainError(
                f"{what} file {top} is a VRT whose source {src}{via} is {why}, not a local file; {ALLOW_HINT}"
            )
        if not _is_plain_path(src):
            if src.startswith("/vsi") and is_vrt(src.rstrip("/")):
                raise TerrainError(
                    f"{what} file {top} is a VRT whose source {src}{via} is a VRT inside an archive, whose own "
                    f"sources cannot be checked; {ALLOW_HINT}"
                )
            continue  # a local archive member or a local DRIVER:connection string
        sp = Path(src)
        if not sp.is_file():
            raise TerrainError(f"{what} file {top} could not be read: its VRT source {src}{via} is not found")
        _check_vrt_sources(sp, top, what, seen)


def _open_options(p, local: bool) -> dict:
    """GTiff decodes blocks on all cores with NUM_THREADS; GDAL's VRT driver takes that open option
    only from GDAL 3.10 on and warns before (a mosaic's GeoTIFF sources then decode on one core)."""
    gdal = tuple(int(v) for v in rasterio.__gdal_version__.split(".")[:2])
    if local and gdal < (3, 10) and is_vrt(p):
        return {}
    return {"NUM_THREADS": "ALL_CPUS"}


def open_raster(path, what: str, allow_remote: bool = False):
    """The open rasterio dataset at ``path``; ``what`` ("DEM", "DSM", "orthophoto") names it in errors.
    Remote and virtual paths (and VRTs that read them) are refused unless ``allow_remote`` (the
    module docstring lists what counts)."""
    s = os.fspath(path)
    check_local(s, what, allow_remote)
    local = remote_kind(s) is None and _is_plain_path(s)
    if local:
        p = Path(s)
        if not p.exists():
            raise TerrainError(f"{what} file not found: {p}")
        if not p.is_file():
            raise TerrainError(f"{what} path is not a file: {p}")
    else:
        p = s
    try:
        ds = rasterio.open(p, **_open_options(p, local))
    except rasterio.errors.RasterioIOError as e:
        raise TerrainError(f"{what} file {p} is not a raster rasterio can read: {e}") from None
    if not allow_remote:
        driver = str(ds.driver)
        unchecked_vrt = driver == "VRT" and not (local and is_vrt(p))
        if driver.upper() in NETWORK_DRIVERS or unchecked_vrt:
            ds.close()
            kind = (
                "a VRT whose sources were not checked" if unchecked_vrt else f"read by GDAL's {driver} network driver"
            )
            raise TerrainError(f"{what} file {p} is {kind}, not a local raster; {ALLOW_HINT}")
    if ds.crs is None:
        ds.close()
        raise TerrainError(
            f"{what} file {p} has no coordinate reference system; georeference it first "
            "(e.g. gdal_edit.py -a_srs EPSG:4326) so it can be placed in the world frame"
        )
    if ds.transform.b != 0 or ds.transform.d != 0:
        ds.close()
        raise TerrainError(
            f"{what} file {p} has a rotated geotransform, which is not supported; warp it north-up first"
        )
    return ds
