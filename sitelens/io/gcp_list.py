"""OpenDroneMap's ``gcp_list.txt``: ground control points in a survey CRS, one observation a line.

Format (as ODM and WebODM's GCP editor write it)::

    EPSG:32633                               # the CRS: EPSG code, PROJ string or "WGS84 UTM 33N"
    geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extras…]
    375012.31 6174436.82 55.10 1539 1337 IMG_0012.JPG GCP01
    …

geo_x, geo_y are the CRS's easting and northing (longitude and latitude in degrees for a
geographic CRS such as EPSG:4326), geo_z the height; im_x, im_y pixels with the origin at the
top-left pixel's centre (OpenSfM's convention). Lines of one control point share its name, or,
without names, its coordinates (as ODM groups them). Blank lines and lines starting with ``#``
are skipped. image_name is the photo's file name; lines naming photos that are not in the
folder are skipped (``sitelens.reconstruct.gcp.resolve_photos``), as ODM does, so one list
serves a whole flight and any part of it.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from sitelens.errors import FormatError

_UTM = re.compile(r"^WGS84\s+UTM\s+(\d{1,2})\s*([NS])$", re.IGNORECASE)


@dataclass(frozen=True)
class GcpListPoint:
    """One control point of the file: name (given, or "GCPnn" in order of first appearance),
    xyz: (x, y, z) in the file's CRS units, observations: ((image name, (u, v) px), …) with u, v
    already in COLMAP's convention (pixel centres at +0.5)."""

    name: str
    xyz: tuple[float, float, float]
    observations: tuple[tuple[str, tuple[float, float]], ...]


def parse_crs(text: str, where: str):
    """The header line as a pyproj CRS; FormatError naming ``where`` when PROJ cannot read it."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    t = text.strip().strip("'\"").strip()          # ODM takes the header quoted or not
    m = _UTM.match(t)
    if m:
        zone = int(m.group(1))
        if not 1 <= zone <= 60:
            raise FormatError(f"{where}: UTM zone must be 1–60, got {zone}")
        return CRS.from_epsg((32600 if m.group(2).upper() == "N" else 32700) + zone)
    try:
        return CRS.from_user_input(t)
    except CRSError:
        raise FormatError(f"{where}: {t!r} is not a coordinate system PROJ knows "
                          "(give an EPSG code, a PROJ string or 'WGS84 UTM <zone>N|S')") from None


def read_gcp_list(path: Path):
    """(pyproj CRS, tuple of GcpListPoint) from an ODM gcp_list.txt; FormatError names the line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        raise FormatError(f"{path}: not UTF-8 text (byte {e.start}; save ODM's gcp_list.txt as UTF-8)") from None
    rows = [(k + 1, ln.strip()) for k, ln in enumerate(lines)]
    rows = [(k, ln) for k, ln in rows if ln and not ln.startswith("#")]      # "#" lines are comments, as ODM
    if not rows:
        raise FormatError(f"{path}: empty (the first line must name the coordinate system)")
    crs = parse_crs(rows[0][1], f"{path}: line {rows[0][0]}")
    points: dict[str, dict] = {}
    by_xyz: dict[tuple[float, float, float], str] = {}
    for k, ln in rows[1:]:
        f = ln.split()
        if len(f) < 6:
            raise FormatError(f"{path}: line {k}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', "
                              f"got {len(f)} fields")
        try:
            x, y, z, u, v = (float(s) for s in f[:5])
        except ValueError:
            raise FormatError(f"{path}: line {k}: the first five fields must be numbers") from None
        if not all(math.isfinite(a) for a in (x, y, z, u, v)):
            raise FormatError(f"{path}: line {k}: coordinates must be finite")
        xyz = (x, y, z)
        name = f[6] if len(f) > 6 else by_xyz.setdefault(xyz, f"GCP{len(by_xyz) + 1:02d}")
        p = points.setdefault(name, {"xyz": xyz, "obs": [], "line": k})
        if max(abs(a - b) for a, b in zip(p["xyz"], xyz)) > 1e-6:
            raise FormatError(f"{path}: line {k}: control point {name!r} has other coordinates than on line {p['line']}")
        p["obs"].append((f[5], (u + 0.5, v + 0.5)))
    if not points:
        raise FormatError(f"{path}: no control point lines after the coordinate system")
    return crs, tuple(GcpListPoint(n, p["xyz"], tuple(p["obs"])) for n, p in points.items())
