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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitelens.errors import FormatError, InputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PointCloud:
    """``xyz_m``: (N, 3) metres in the file's CRS axes; ``crs``: its name or None;
    ``unit_to_m``: (horizontal, vertical) metres per file unit; ``origin_m``: (3,) local origin;
    ``classification``: (N,) LAS classes or None."""

    xyz_m: np.ndarray
    origin_m: np.ndarray
    crs: str | None
    unit_to_m: tuple[float, float]
    classification: np.ndarray | None = None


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
    cls = np.asarray(las.classification) if "classification" in las.point_format.dimension_names else None
    return PointCloud(xyz, np.floor(xyz.min(0)), crs.name if crs is not None else None, (h, v), cls)


def read_ply(path: Path) -> PointCloud:
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(pcd.points, float)
    if len(xyz) == 0:
        raise FormatError(f"{path}: no points read (not a PLY point cloud, or empty)")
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
