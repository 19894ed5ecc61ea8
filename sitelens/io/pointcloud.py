"""Point clouds in: LAS/LAZ (laspy; LAZ through lazrs) and PLY (Open3D), converted to metres.

Coordinates keep their CRS (e.g. UTM, state plane) but are scaled to metres: the horizontal
unit comes from the file's CRS (``header.parse_crs()``; US survey feet → 1200/3937 m), the
vertical unit from its vertical CRS when there is one, else from its GeoKey VerticalUnits
when it has that key, else the horizontal linear unit. A
geographic CRS (degrees) is refused: it has no linear unit to scale by. A file without a CRS
is taken to be in metres. ``origin_m`` is a round local origin that callers subtract to keep
float precision.
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitelens.errors import FormatError, InputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PointCloud:
    """``xyz_m``: (N, 3) metres in the file's CRS axes; ``crs``: its name or None;
    ``unit_to_m``: (horizontal, vertical) metres per file unit; ``origin_m``: (3,) local origin;
    ``classification``: (N,) LAS classes or None; ``withheld``: (N,) bool, the LAS withheld
    flag (a point to be left out of processing), or None."""

    xyz_m: np.ndarray
    origin_m: np.ndarray
    crs: str | None
    unit_to_m: tuple[float, float]
    classification: np.ndarray | None = None
    withheld: np.ndarray | None = None


def _units(crs) -> tuple[float, float]:
    """(horizontal, vertical) metres per unit of a LAS file's CRS (``sitelens.geo.earth``)."""
    from sitelens.geo.earth import horizontal_crs, vertical_unit_m

    try:
        h = float(horizontal_crs(crs).axis_info[0].unit_conversion_factor)
    except (IndexError, AttributeError):
        h = 1.0
    return h, vertical_unit_m(crs)


#: EPSG linear units a LAS file's GeoTIFF keys may name, in metres
_EPSG_UNIT_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0, 9030: 1852.0, 9036: 1000.0}
_PROJ_LINEAR_UNITS, _VERTICAL_UNITS = 3076, 4099      # GeoKeys (GeoTIFF 1.0)


def _geo_keys(las) -> dict[int, int]:
    """The short (in-key) values of the file's GeoKey directory, by key id."""
    keys = {}
    for vlr in las.header.vlrs:
        for k in getattr(vlr, "geo_keys", None) or ():
            if k.tiff_tag_location == 0:             # the value is held in the key itself
                keys[int(k.id)] = int(k.value_offset)
    return keys


def _unit_of_key(keys: dict[int, int], key: int, path: Path) -> float:
    """Metres per unit of the GeoKey's EPSG unit code. InputError for a code that is not a
    known length: guessing metres would scale every coordinate wrongly."""
    code = keys[key]
    if code not in _EPSG_UNIT_M:
        raise InputError(f"{path}: GeoKey {key} names unit EPSG:{code}, which sitelens does not know as a "
                         "length; reproject the cloud to metres or feet first")
    return _EPSG_UNIT_M[code]


def _geokey_units(las, path: Path) -> tuple[float, float] | None:
    """(horizontal, vertical) metres per unit from the GeoKey directory (ProjLinearUnits,
    VerticalUnits, the vertical one defaulting to the horizontal) of a file whose CRS laspy
    cannot build (user-defined projections); None without such keys; InputError for a unit
    code that is not a known length (``_unit_of_key``)."""
    keys = _geo_keys(las)
    if _PROJ_LINEAR_UNITS not in keys:
        return None
    vertical = _VERTICAL_UNITS if keys.get(_VERTICAL_UNITS) else _PROJ_LINEAR_UNITS
    return _unit_of_key(keys, _PROJ_LINEAR_UNITS, path), _unit_of_key(keys, vertical, path)


def _las_read_errors() -> tuple[type[BaseException], ...]:
    """What laspy raises on a damaged file: its own errors, OSError, ValueError, and the LAZ
    backend's (``lazrs.LazrsError`` on a truncated .laz, a RuntimeError)."""
    import laspy

    errors: tuple[type[BaseException], ...] = (laspy.errors.LaspyException, OSError, ValueError)
    try:
        import lazrs
    except ImportError:  # pragma: no cover - lazrs comes with the laz extra
        return errors
    return errors + (lazrs.LazrsError,)


def _no_errors(record: logging.LogRecord) -> bool:
    """A logging filter passing what is below ERROR."""
    return record.levelno < logging.ERROR


def read_las(path: Path) -> PointCloud:
    """Read a LAS/LAZ cloud in metres (see the module docstring). FormatError for a file laspy
    cannot read (a truncated .laz included); InputError for an empty one or a geographic CRS."""
    import laspy

    reader_log = logging.getLogger("laspy.lasreader")
    reader_log.addFilter(_no_errors)   # laspy logs a damaged .laz's error before raising it: said once, below
    try:
        las = laspy.read(str(path))
    except _las_read_errors() as e:
        raise FormatError(f"{path}: not a readable LAS/LAZ file ({e})") from None
    finally:
        reader_log.removeFilter(_no_errors)
    if len(las.points) < las.header.point_count:   # laspy logs a short read (filtered above) and goes on
        raise FormatError(f"{path}: truncated: holds {len(las.points)} of the {las.header.point_count} points "
                          "its header gives")
    if len(las.points) == 0:
        raise InputError(f"{path}: the point cloud is empty")
    crs = None
    try:
        crs = las.header.parse_crs()
    except Exception as e:  # laspy raises several types for odd VLRs; the cloud is still usable
        logger.warning("%s: CRS not readable (%s); assuming metres", path, e)
    if crs is not None:
        from sitelens.geo.earth import horizontal_crs

        if horizontal_crs(crs).is_geographic:   # degrees: no metres per unit to scale x and y by
            raise InputError(f"{path}: CRS {horizontal_crs(crs).name} is geographic (degrees); reproject it to a "
                             "projected CRS in metres or feet")
        h, v = _units(crs)
        keys = _geo_keys(las)
        # laspy builds the CRS from the horizontal GeoKeys alone: the heights' unit is then the
        # VerticalUnits key's where the file gives one (a UTM cloud with heights in feet)
        if not crs.is_compound and keys.get(_VERTICAL_UNITS):
            v = _unit_of_key(keys, _VERTICAL_UNITS, path)
    elif (keyed := _geokey_units(las, path)) is not None:
        h, v = keyed
        logger.warning("%s: a CRS sitelens cannot read whole; its GeoKeys give units of %g m (horizontal) and "
                       "%g m (vertical)", path, h, v)
    else:
        h, v = 1.0, 1.0
        logger.warning("%s: no CRS; assuming metres", path)
    xyz = np.column_stack([np.asarray(las.x) * h, np.asarray(las.y) * h, np.asarray(las.z) * v])
    dims = set(las.point_format.dimension_names)
    cls = np.asarray(las.classification) if "classification" in dims else None
    held = np.asarray(las.withheld, bool) if "withheld" in dims else None
    return PointCloud(xyz, np.floor(xyz.min(0)), crs.name if crs is not None else None, (h, v), cls, held)


#: bytes of a PLY property of each type
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "float": 4, "int32": 4, "uint32": 4, "float32": 4, "double": 8, "float64": 8}
#: the longest PLY header read (bytes)
_PLY_MAX_HEADER = 1 << 20

#: the line that ends a PLY header: ``end_header`` alone on it (a comment that holds the word does not)
_PLY_END_HEADER = re.compile(rb"(?m)^end_header[ \t]*\r?$")


def ply_header_size(head: bytes) -> tuple[int, int] | None:
    """(where the ``end_header`` line begins, bytes up to and including its newline) in ``head``,
    the first bytes of a PLY file; None where no line is ``end_header``."""
    m = _PLY_END_HEADER.search(head)
    if m is None:
        return None
    return m.start(), min(len(head), m.end() + 1)


@dataclass(frozen=True)
class PlyHeader:
    """A PLY file's header: ``format`` ("ascii", "binary_little_endian", "binary_big_endian");
    ``elements``: (name, count, [(property, type or None for a list)]) in file order; ``size``:
    bytes up to and including the ``end_header`` line."""

    format: str
    elements: tuple[tuple[str, int, tuple[tuple[str, str | None], ...]], ...]
    size: int

    @property
    def vertices(self) -> int:
        return next((n for name, n, _ in self.elements if name == "vertex"), 0)


def read_ply_header(path: Path) -> PlyHeader:
    """The header of a PLY file (ASCII, up to ``end_header``). FormatError naming the file for one
    that is not a PLY or whose header is broken (no format, a count that is no number)."""
    with open(path, "rb") as f:
        head = f.read(_PLY_MAX_HEADER)
    if not head.startswith(b"ply"):
        raise FormatError(f"{path}: not a PLY file (it does not begin with 'ply')")
    found = ply_header_size(head)            # a line of its own: a comment may hold the word
    if found is None:
        raise FormatError(f"{path}: the PLY header has no end_header line")
    end, size = found
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for raw in head[:end].decode("ascii", errors="replace").splitlines()[1:]:
        w = raw.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        try:
            if w[0] == "format":
                fmt = w[1]
            elif w[0] == "element":
                elements.append((w[1], int(w[2]), []))
            elif w[0] == "property" and elements:
                elements[-1][2].append((w[-1], None if w[1] == "list" else w[1]))
        except (IndexError, ValueError):
            raise FormatError(f"{path}: PLY header line {raw.strip()!r} is not valid") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FormatError(f"{path}: PLY header gives no known format (ascii, binary_little_endian or "
                          f"binary_big_endian), got {fmt!r}")
    return PlyHeader(fmt, tuple((n, c, tuple(ps)) for n, c, ps in elements), size)


#: the range of each integer PLY type; a float PLY property holds at most ``_FLOAT32_MAX``
_PLY_INT_RANGE = {"char": (-2**7, 2**7 - 1), "int8": (-2**7, 2**7 - 1), "uchar": (0, 2**8 - 1), "uint8": (0, 2**8 - 1),
                  "short": (-2**15, 2**15 - 1), "int16": (-2**15, 2**15 - 1), "ushort": (0, 2**16 - 1),
                  "uint16": (0, 2**16 - 1), "int": (-2**31, 2**31 - 1), "int32": (-2**31, 2**31 - 1),
                  "uint": (0, 2**32 - 1), "uint32": (0, 2**32 - 1)}
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_NO_FLOAT = re.compile(r"could not convert string (.+) to float64 at row (\d+), column (\d+)")
_COLUMNS_CHANGED = re.compile(r"the number of columns changed from (\d+) to (\d+) at row (\d+)")


def _vertex_props(hdr: PlyHeader) -> tuple[int, list[tuple[str, str | None]]]:
    """(rows of the elements before the vertex element, the vertex element's properties)."""
    skip = 0
    for name, count, props in hdr.elements:
        if name == "vertex":
            return skip, list(props)
        skip += count
    return skip, []


def _content_rows(path: Path, start: int, skip: int) -> int:
    """The lines holding anything after byte ``start`` and the first ``skip`` lines (error path only)."""
    import itertools

    with open(path, "rb") as f:
        f.seek(start)
        return sum(1 for line in itertools.islice(f, skip, None) if line.strip())


def read_ascii_vertices(path: Path, hdr: PlyHeader) -> np.ndarray | None:
    """The vertex table of an ASCII PLY, (N, P) float64 in the header's property order, read by
    numpy's parser (blank lines passed over, as Open3D's reader does), and checked against the
    header: FormatError naming the file for fewer than N vertex rows ("truncated: header says
    N vertices, read M"), a row of another count of values, a value that is no number, a
    coordinate (x, y, z) that is not finite, or a value its property's type cannot hold (an
    integer type: a whole number in its range; float: at most 3.4e38 or NaN) — where Open3D's
    reader stops and returns memory it never wrote. None where the vertex element has a list
    property (no fixed count of values: Open3D's count is then the check)."""
    import itertools
    import warnings

    skip, props = _vertex_props(hdr)
    n = hdr.vertices
    if not props or any(t is None for _, t in props):
        return None
    names = [nm for nm, _ in props]
    with open(path, "rb") as f:
        f.seek(hdr.size)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)   # "line … contained no data": a blank line
                table = np.loadtxt(itertools.islice(f, skip, None), dtype=np.float64, ndmin=2, max_rows=n,
                                   comments=None, encoding="latin-1")
        except ValueError as e:
            msg = str(e)
            m = _NO_FLOAT.search(msg)
            if m:
                row, col = int(m.group(2)), int(m.group(3))
                what = names[col - 1] if 0 < col <= len(names) else f"value {col}"
                raise FormatError(f"{path}: vertex {row}: {what} = {m.group(1)} is not a number") from None
            m = _COLUMNS_CHANGED.search(msg)
            if m:                              # numpy counts these rows from 1
                row = int(m.group(3)) - 1
                if _content_rows(path, hdr.size, skip) == row + 1:      # the short row is the last: cut off
                    raise FormatError(f"{path}: truncated: header says {n} vertices, read {row}") from None
                raise FormatError(f"{path}: vertex {row} has {m.group(2)} values, the header gives {len(names)}") from None
            raise FormatError(f"{path}: the vertex data cannot be read: {msg.split(';')[0]}") from None
    if table.size == 0:
        table = table.reshape(0, len(names))
    if len(table) < n:
        raise FormatError(f"{path}: truncated: header says {n} vertices, read {len(table)}")
    if table.shape[1] != len(names):
        raise FormatError(f"{path}: the vertex rows have {table.shape[1]} values, the header gives {len(names)}")
    for c, (nm, typ) in enumerate(props):
        v = table[:, c]
        checks = []
        if nm in ("x", "y", "z"):                  # a coordinate: a finite number
            checks.append((~np.isfinite(v), "is not a finite number"))
        if typ in _PLY_INT_RANGE:
            lo, hi = _PLY_INT_RANGE[typ]
            checks.append((~((v == np.round(v)) & (v >= lo) & (v <= hi)), f"is no {typ} (a whole number in {lo}..{hi})"))
        elif typ in ("float", "float32"):
            checks.append((~(np.isnan(v) | (np.abs(v) <= _FLOAT32_MAX)), "is beyond a float's range"))
        else:
            checks.append((np.isinf(v), "is not a finite number"))
        for bad, why in checks:
            if bad.any():
                i = int(np.argmax(bad))
                raise FormatError(f"{path}: vertex {i}: {nm} = {str(float(v[i]))!r} {why}")
    return table


def _check_binary_body(path: Path, hdr: PlyHeader) -> None:
    """FormatError naming the file when a binary body is shorter than the header's vertex count
    needs (where the vertex and earlier elements have fixed-size rows)."""
    n = hdr.vertices
    offset = 0
    for name, count, props in hdr.elements:
        if any(t is None or t not in _PLY_SIZES for _, t in props):
            return                                 # rows of varying size: Open3D's count is the check
        stride = sum(_PLY_SIZES[t] for _, t in props)
        if name == "vertex":
            have = max(0, path.stat().st_size - hdr.size - offset)
            if stride and have < n * stride:
                raise FormatError(f"{path}: truncated: header says {n} vertices, read {have // stride}")
            return
        offset += count * stride


def read_ply_xyz(path: Path) -> np.ndarray:
    """(N, 3) vertex coordinates of a PLY (file units), checked against its header
    (:func:`read_ply_header`): FormatError naming the file for one that is not a PLY, has no
    vertices, is truncated ("header says N vertices, read M"; Open3D reads such a file in part,
    padding it with zeros, and only prints a warning), or holds a value its header's types cannot
    hold, or non-finite coordinates. An ASCII file is read by :func:`read_ascii_vertices`, a binary
    one by Open3D."""
    import open3d as o3d

    hdr = read_ply_header(path)
    if hdr.vertices == 0:
        raise FormatError(f"{path}: no points read (the PLY header gives no vertices: not a point cloud, or empty)")
    table = read_ascii_vertices(path, hdr) if hdr.format == "ascii" else None
    if table is not None:
        names = [nm for nm, _ in _vertex_props(hdr)[1]]
        if not all(c in names for c in ("x", "y", "z")):
            raise FormatError(f"{path}: the vertices have no x, y and z properties (they have {', '.join(names)})")
        xyz = table[:, [names.index(c) for c in ("x", "y", "z")]]
    else:
        if hdr.format != "ascii":
            _check_binary_body(path, hdr)
        xyz = np.asarray(o3d.io.read_point_cloud(str(path), format="ply").points, float)
        if len(xyz) == 0:
            raise FormatError(f"{path}: no points read (not a PLY point cloud, or empty)")
        if len(xyz) != hdr.vertices:
            raise FormatError(f"{path}: truncated: header says {hdr.vertices} vertices, read {len(xyz)}")
    bad = ~np.all(np.isfinite(xyz), 1)
    if bad.any():
        raise FormatError(f"{path}: {int(bad.sum())} of {len(xyz)} vertices have NaN or infinite coordinates "
                          f"(the first: vertex {int(np.argmax(bad))})")
    return xyz


def read_ply(path: Path) -> PointCloud:
    """Read a PLY point cloud's vertices (metres assumed, no CRS): :func:`read_ply_xyz`."""
    xyz = read_ply_xyz(path)
    return PointCloud(xyz, np.floor(xyz.min(0)), None, (1.0, 1.0))


def read_point_cloud(path: Path) -> PointCloud:
    """Read a .las/.laz/.ply cloud (see module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: point cloud does not exist")
    suf = path.suffix.lower()
    if suf in (".las", ".laz"):
        pc = read_las(path)
    elif suf == ".ply":
        pc = read_ply(path)
    else:
        raise InputError(f"{path}: unknown point cloud type {suf!r} (.las, .laz or .ply)")
    if not np.all(np.isfinite(pc.xyz_m)):
        raise InputError(f"{path}: the point cloud has NaN or infinite coordinates")
    return pc


def write_ply(path: Path, xyz: np.ndarray) -> None:
    """(N, 3) points to a binary PLY."""
    import open3d as o3d

    if not o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))):
        raise FormatError(f"{path}: could not write PLY")
