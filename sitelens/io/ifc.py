"""IFC building models (ifcopenshell): physical elements as triangle meshes, and the model's
georeference.

``read_ifc(path)`` → :class:`IfcPlan`: one :class:`IfcElement` per physical element with a body
representation (walls, slabs, columns, beams, windows, doors, …; not spaces, openings, virtual
or furnishing elements), its GlobalId, IFC class, name and storey, and its mesh in the file's
**project frame** (metres, ``use-world-coords``: every placement applied). The georeference is
read as IFC states it:

- IFC4+: ``IfcMapConversion`` (project frame → map grid: eastings, northings, orthogonal height,
  x-axis abscissa/ordinate, scale) with its ``IfcProjectedCRS`` name (``EPSG:…``);
- any schema: ``IfcSite`` ``RefLatitude``/``RefLongitude``/``RefElevation`` (the site's local
  origin, as Revit and ArchiCAD write it) and the model context's ``TrueNorth`` (the direction of
  true north in the project's xy plane; +y when absent).

Turning either into a transform to a site's ENU frame is ``sitelens.progress.align``'s job.
"""
from __future__ import annotations

import logging
import math
import multiprocessing
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitelens.errors import FormatError, InputError

logger = logging.getLogger(__name__)

#: IFC classes that are not built things (or not a progress item) and are left out.
SKIP_CLASSES = ("IfcOpeningElement", "IfcVirtualElement", "IfcFurnishingElement", "IfcSpatialElement",
                "IfcFeatureElement", "IfcAnnotation", "IfcGrid")


@dataclass(frozen=True)
class IfcElement:
    """One element: vertices (V, 3) metres in the project frame, faces (F, 3) vertex indices."""

    guid: str
    ifc_class: str
    name: str
    storey: str | None
    vertices: np.ndarray
    faces: np.ndarray
    types: tuple[str, ...] = ()     # ifc_class and its supertypes (IfcWallStandardCase, IfcWall, …)

    def is_a(self, ifc_class: str) -> bool:
        """Whether the element is of that IFC class or a subtype (case-insensitive)."""
        c = ifc_class.lower()
        return any(t.lower() == c for t in (self.types or (self.ifc_class,)))

    def face_areas(self) -> np.ndarray:
        """(F,) area of each triangle (m²)."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def area_m2(self) -> float:
        """Surface area of the mesh (m²)."""
        return float(self.face_areas().sum())


@dataclass(frozen=True)
class MapConversion:
    """IfcMapConversion: map = (E0, N0, H0) + scale · Rz(x axis) · project, as the file states it:
    the project coordinates in the file's length unit, the map coordinates (and E0, N0, H0) in
    map units (``Scale`` takes in a difference between the two units, IFC4). ``map_unit_m``:
    metres per map unit, from ``IfcProjectedCRS.MapUnit``; where the file gives none, the CRS's
    axis unit when Scale is the project unit over it (rule GRF005), else the project's length
    unit (IFC4: "If MapUnit is not given, the unit of the project applies"): :func:`_map_unit_m`."""

    crs: str
    eastings: float
    northings: float
    orthogonal_height: float
    x_axis_abscissa: float
    x_axis_ordinate: float
    scale: float
    map_unit_m: float = 1.0


@dataclass(frozen=True)
class SiteReference:
    """IfcSite's reference point (WGS84 degrees, elevation in metres) and the true-north direction
    (unit 2-vector in the project's xy plane). ``placement`` (4, 4): project frame from site frame."""

    lat_deg: float
    lon_deg: float
    elevation_m: float
    true_north_xy: tuple[float, float]
    placement: np.ndarray


@dataclass(frozen=True)
class IfcPlan:
    """The as-planned model: its elements and what it states about its georeference."""

    path: Path
    schema: str
    project: str
    elements: tuple[IfcElement, ...]
    map_conversion: MapConversion | None
    site: SiteReference | None
    skipped: dict[str, int]          # IFC class → elements left out (class filter, or no body geometry)
    length_unit_m: float = 1.0       # the file's length unit in metres (meshes are already in metres)
    parts: dict[str, tuple[str, ...]] = field(default_factory=dict)   # aggregate GlobalId → its parts' (a roof → its slabs)
    without_geometry: dict[str, str] = field(default_factory=dict)    # GlobalId → class, elements with no body
    left_out: dict[str, str] = field(default_factory=dict)            # GlobalId → class, elements of classes not read
    aggregate_names: dict[str, tuple[str, ...]] = field(default_factory=dict)  # Name → GlobalIds of aggregates in parts
    # what is wrong with the georeference the file states (an IfcMapConversion without
    # OrthogonalHeight, an IfcSite latitude of 95°): raised only where it would place the plan, so
    # that a plan placed by --transform is still read (the map conversion and site are then None)
    georef_error: str | None = None

    def select(self, classes: tuple[str, ...] | None) -> np.ndarray:
        """(E,) bool: the elements of any of those IFC classes (subtypes included); all when None."""
        if not classes:
            return np.ones(len(self.elements), bool)
        return np.array([any(e.is_a(c) for c in classes) for e in self.elements], bool)


def _dms(v) -> float | None:
    """IfcCompoundPlaneAngleMeasure (deg, min, s, millionths of s) → degrees. The parts should
    share one sign; where an exporter signs only the first non-zero one (−87, 38, 21), that sign
    is the whole angle's."""
    if v is None:
        return None
    parts = [float(x) for x in list(v) + [0] * (4 - len(v))]
    sign = next((-1.0 if x < 0 else 1.0 for x in parts if x != 0), 1.0)
    a = [abs(x) for x in parts]
    return sign * (a[0] + a[1] / 60.0 + a[2] / 3600.0 + a[3] / 3.6e9)


def _site_reference(f, unit_scale: float, path: Path) -> SiteReference | None:
    """The first IfcSite with RefLatitude and RefLongitude (WGS84 degrees); FormatError naming
    the file, the site and the attribute for an angle outside [-90, 90] / [-180, 180] degrees."""
    import ifcopenshell.util.placement

    for site in f.by_type("IfcSite"):
        try:
            lat, lon = _dms(site.RefLatitude), _dms(site.RefLongitude)
        except (TypeError, ValueError, RuntimeError):    # a string, or a list of non-numbers
            raise FormatError(f"{path}: IfcSite #{site.id()} RefLatitude/RefLongitude: not a compound plane angle "
                              "(degrees, minutes, seconds, millionths of a second)") from None
        if lat is None or lon is None:
            continue
        for attr, v, lim in (("RefLatitude", lat, 90.0), ("RefLongitude", lon, 180.0)):
            if not (math.isfinite(v) and abs(v) <= lim):
                raise FormatError(f"{path}: IfcSite #{site.id()} {attr} {v}° is outside [{-lim:g}, {lim:g}]")
        north = (0.0, 1.0)
        for c in f.by_type("IfcGeometricRepresentationContext"):
            if not c.is_a("IfcGeometricRepresentationSubContext") and getattr(c, "TrueNorth", None) is not None:
                r = c.TrueNorth.DirectionRatios
                n = math.hypot(r[0], r[1])
                if n > 0:
                    north = (r[0] / n, r[1] / n)
                break
        placement = np.eye(4)
        if site.ObjectPlacement is not None:
            placement = np.asarray(ifcopenshell.util.placement.get_local_placement(site.ObjectPlacement), float)
            placement[:3, 3] *= unit_scale
        return SiteReference(lat, lon, float(site.RefElevation or 0.0) * unit_scale, north, placement)
    return None


#: how near (relative) ``project unit / Scale`` must come to the CRS's axis unit for an
#: IfcMapConversion without MapUnit to be read in the CRS's unit (:func:`_map_unit_m`). Scale is
#: then the unit ratio times the grid's (combined) scale factor, which lies within about 0.1 % of
#: 1 (UTM: 0.9996–1.001; the elevation factor: 1e-4 per 640 m of height): 1 % takes every such
#: factor, while unit ratios are 2.5 or more apart (inch/cm; foot/m 3.28; mm/m 1000).
UNIT_RATIO_TOLERANCE = 0.01


def _crs_unit_m(name: str) -> float | None:
    """Metres per unit of the first axis of the CRS ``name`` (pyproj: EPSG:2263 → 0.3048006 m,
    US survey feet), or None where pyproj does not know it or gives no axis unit."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        axes = CRS.from_user_input(name).axis_info
    except (CRSError, TypeError, ValueError):
        return None
    m = float(axes[0].unit_conversion_factor) if axes else float("nan")
    return m if math.isfinite(m) and m > 0 else None


def _map_unit_m(crs, unit_scale: float, path: Path, scale: float = 1.0) -> float:
    """Metres per map unit (of Eastings, Northings, OrthogonalHeight): the target
    IfcProjectedCRS's MapUnit (a length unit) where it has one; FormatError naming the file and
    the CRS for a MapUnit that is not a length unit or has no positive, finite size.

    Without MapUnit, IFC4 says the project's length unit (``unit_scale``, metres) applies, but
    buildingSMART's rule GRF005 has ``Scale`` = project unit / CRS unit and files are written so
    (a millimetre project, Eastings in metres, Scale 0.001 × the grid factor). So where the
    project's unit differs from the CRS's axis unit and ``unit_scale / scale`` (metres) is that
    axis unit within ``UNIT_RATIO_TOLERANCE``, Scale holds the unit ratio and the map unit is the
    CRS's; else the project's. Scale itself is never divided by: a grid factor of 0.9996 is no unit.
    Where the two units are (nearly) one, the project's is taken (a foot project on a US survey
    foot CRS: international feet, 2 ppm apart)."""
    import ifcopenshell.util.unit

    unit = getattr(crs, "MapUnit", None) if crs.is_a("IfcProjectedCRS") else None
    if unit is None:
        crs_m = _crs_unit_m(str(crs.Name)) if getattr(crs, "Name", None) else None
        if crs_m is None or not (math.isfinite(scale) and scale > 0):
            return unit_scale
        if abs(unit_scale / crs_m - 1) > UNIT_RATIO_TOLERANCE and \
                abs(unit_scale / scale / crs_m - 1) <= UNIT_RATIO_TOLERANCE:
            logger.debug("%s: IfcMapConversion Scale %g is the project unit (%g m) over the CRS's (%g m): "
                         "Eastings and Northings are read in the CRS's unit", path, scale, unit_scale, crs_m)
            return crs_m
        return unit_scale
    where = f"{path}: IfcProjectedCRS #{crs.id()} MapUnit #{unit.id()}"
    if getattr(unit, "UnitType", None) != "LENGTHUNIT":
        raise FormatError(f"{where} is not a length unit ({getattr(unit, 'UnitType', unit.is_a())})")
    try:
        m = float(ifcopenshell.util.unit.get_named_unit_scale(unit))
    except (AttributeError, TypeError, ValueError, RuntimeError) as e:
        raise FormatError(f"{where}: cannot read its size ({e})") from None
    if not (math.isfinite(m) and m > 0):
        raise FormatError(f"{where}: its size {m} m is not a positive number")
    return m


def _map_conversion(f, path: Path, unit_scale: float = 1.0) -> MapConversion | None:
    """The first IfcMapConversion whose target CRS has a name; FormatError naming the file, the
    entity and the attribute where Eastings, Northings or OrthogonalHeight (required) is unset or
    not a finite number (a map unit of the CRS's MapUnit, else of the CRS or the project:
    :func:`_map_unit_m`; ``unit_scale``: the project's length unit, metres)."""
    if f.schema == "IFC2X3":
        return None
    for m in f.by_type("IfcMapConversion"):
        crs = m.TargetCRS
        name = getattr(crs, "Name", None) if crs is not None else None
        if not name:
            continue
        for attr in ("Eastings", "Northings", "OrthogonalHeight"):
            if getattr(m, attr, None) is None:
                raise FormatError(f"{path}: IfcMapConversion #{m.id()} has no {attr}")
        vals = {a: float(v) for a, v in (("Eastings", m.Eastings), ("Northings", m.Northings),
                                         ("OrthogonalHeight", m.OrthogonalHeight),
                                         ("XAxisAbscissa", 1.0 if m.XAxisAbscissa is None else m.XAxisAbscissa),
                                         ("XAxisOrdinate", 0.0 if m.XAxisOrdinate is None else m.XAxisOrdinate),
                                         ("Scale", 1.0 if m.Scale is None else m.Scale))}
        for a, v in vals.items():
            if not math.isfinite(v):
                raise FormatError(f"{path}: IfcMapConversion #{m.id()} {a} {v} is not a finite number")
        return MapConversion(str(name), vals["Eastings"], vals["Northings"], vals["OrthogonalHeight"],
                             vals["XAxisAbscissa"], vals["XAxisOrdinate"], vals["Scale"],
                             _map_unit_m(crs, unit_scale, path, vals["Scale"]))
    return None


def _unique_guids(elements, path: Path) -> None:
    """FormatError naming the file, the GlobalId and its entities where two of ``elements`` (the
    IfcElements of the classes read) share a GlobalId (elements, aggregates and schedule rows are
    keyed by it)."""
    by_guid: dict[str, list[int]] = {}
    for e in elements:
        by_guid.setdefault(str(e.GlobalId), []).append(e.id())
    for g, ids in by_guid.items():
        if len(ids) > 1:
            raise FormatError(f"{path}: GlobalId {g!r} is used by {len(ids)} elements "
                              f"({', '.join(f'#{i}' for i in ids)})")


#: how ifcopenshell (0.8, 0.9) logs, while it parses a file, a reference to an entity the file lacks
#: (which it then reads as unset, ``$``: a wall without its placement, a shape without its solid)
_DANGLING = re.compile(r"Instance reference #(\d+) used by instance #(\d+)(?: at attribute index (\d+))?")


#: an entity of these classes whose reference is missing makes the file unreadable to sitelens:
#: what places elements or gives their shape, the units, the georeference, the spatial structure
#: (an element's storey, an aggregate's parts) and the openings cut from elements
_REFERENCES_READ = ("IfcProduct", "IfcObjectPlacement", "IfcProductRepresentation", "IfcRepresentation",
                    "IfcRepresentationItem", "IfcRepresentationContext", "IfcMapConversion",
                    "IfcCoordinateReferenceSystem", "IfcNamedUnit", "IfcDerivedUnit", "IfcDerivedUnitElement",
                    "IfcUnitAssignment", "IfcProject", "IfcRelAggregates", "IfcRelContainedInSpatialStructure",
                    "IfcRelVoidsElement")


def _is_any(inst, classes: tuple[str, ...]) -> bool:
    """Whether ``inst`` is of any of ``classes`` (a class its schema lacks, IfcMapConversion in
    IFC2X3, is none)."""
    for c in classes:
        try:
            if inst.is_a(c):
                return True
        except (RuntimeError, ValueError):
            pass
    return False


def _reference_read(f, inst, limit: int = 200_000) -> bool:
    """Whether sitelens reads what ``inst`` refers to: ``inst`` is of a class in
    ``_REFERENCES_READ``, or is used, through entities of other classes, by one of them (a profile
    by an extruded solid, a style by a styled item, a unit's dimensions by the unit) or by a
    product as its ObjectPlacement or Representation. Products (and the relationships) are not
    followed up through their other attributes: an IfcOwnerHistory or a property set that every
    wall refers to is not thereby read. A search that has not ended after ``limit`` entities says
    True (refusing a file is the safe side)."""
    if _is_any(inst, _REFERENCES_READ):
        return True
    seen, todo = {inst.id()}, [inst]
    while todo:
        cur = todo.pop()
        for user in f.get_inverse(cur):
            if user.id() in seen:
                continue
            seen.add(user.id())
            if user.is_a("IfcProduct"):
                if cur in (user.ObjectPlacement, user.Representation):
                    return True
                continue
            if _is_any(user, _REFERENCES_READ):
                if not user.is_a("IfcRelationship") and not user.is_a("IfcProject"):
                    return True
                continue                    # a relationship or the project refers to it: its owner history, say
            if len(seen) > limit:
                return True
            todo.append(user)
    return False


def _check_references(f, path: Path, log: str) -> None:
    """Dangling references: FormatError naming the file, the first entity that refers to one the
    file does not hold, and that missing #id, where sitelens reads what the entity refers to
    (:func:`_reference_read`: the element would sit at the project origin, or lose its shape, and
    every figure be wrong without a word); else (a property set missing one of its properties)
    one warning naming the file, the first such entity and missing #id, and how many more.
    ifcopenshell reads such a reference as unset and logs it (``log``, what it logged while
    opening the file); a logged reference is checked against the file (the log is the
    process's), so only this file's are reported."""
    passed: list[str] = []
    for m in _DANGLING.finditer(log or ""):
        ref, user = int(m.group(1)), int(m.group(2))
        try:
            f.by_id(ref)
            continue                       # it is there: not this file's message
        except RuntimeError:
            pass
        try:
            inst = f.by_id(user)
        except RuntimeError:
            continue
        attr, attr_name = "", None
        if m.group(3) is not None:
            try:
                attr_name = inst.attribute_name(int(m.group(3)))
                attr = f" ({attr_name})"
            except (IndexError, RuntimeError, TypeError, ValueError):
                pass
        what = f"#{user}={inst.is_a().upper()} refers to #{ref}{attr}, which is not in the file"
        if attr_name != "OwnerHistory" and _reference_read(f, inst):     # who edited it when: never read
            raise FormatError(f"{path}: {what} (a dangling reference: the file is damaged or was cut)")
        passed.append(what)
    if passed:
        logger.warning("%s: %s%s: a dangling reference in what sitelens does not read, left unset (the file may "
                       "be damaged or cut)", path, passed[0],
                       f" (and {len(passed) - 1} more such reference{'s' if len(passed) > 2 else ''})"
                       if len(passed) > 1 else "")


def _storey(e) -> str | None:
    import ifcopenshell.util.element

    c = ifcopenshell.util.element.get_container(e)
    while c is not None and not c.is_a("IfcBuildingStorey"):
        c = ifcopenshell.util.element.get_aggregate(c) if not c.is_a("IfcSite") else None
    return str(c.Name) if c is not None and c.Name else None


def read_ifc(path: Path, *, classes: tuple[str, ...] | None = None, threads: int | None = None) -> IfcPlan:
    """Read an IFC file's physical elements as meshes (project frame, metres).

    classes: IFC classes to keep (subtypes included), e.g. ``("IfcWall", "IfcSlab")``; default
    every physical element except ``SKIP_CLASSES``. Raises FormatError for a file that is not IFC
    (or that ifcopenshell cannot read), for a reference to an entity the file does not hold where
    sitelens reads it (naming the first missing #id; elsewhere it is warned of:
    :func:`_check_references`) and for two elements with one GlobalId, and InputError when
    no element has body geometry. A georeference that is incomplete or out of range is kept as
    ``georef_error`` (``align_plan`` raises it where the plan would be placed by it).
    """
    import ifcopenshell
    import ifcopenshell.geom
    import ifcopenshell.util.unit

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such IFC file")
    with open(path, "rb") as fh:
        head = fh.read(64)
        fh.seek(max(0, path.stat().st_size - 65536))   # trailing comments or blank lines may follow
        tail = fh.read()
    if b"ISO-10303-21" not in head:
        raise FormatError(f"{path}: not an IFC (STEP ISO-10303-21) file")
    if b"END-ISO-10303-21" not in tail:
        raise FormatError(f"{path}: truncated IFC file (no END-ISO-10303-21 at its end)")
    ifcopenshell.get_log()   # (read and cleared) the log is the process's: what is in it now is not this file's
    try:
        f = ifcopenshell.open(str(path))
    except Exception as e:   # ifcopenshell raises its own error types, or RuntimeError
        raise FormatError(f"{path}: ifcopenshell cannot read it ({e})") from e
    _check_references(f, path, ifcopenshell.get_log())
    try:       # ifcopenshell reads lazily: a null or dangling mandatory reference shows when it is read
        unit = float(ifcopenshell.util.unit.calculate_unit_scale(f))
    except RuntimeError as e:
        raise FormatError(f"{path}: ifcopenshell cannot read its units ({e})") from None
    georef_error = None                   # checked before meshing; raised where the plan is placed by it
    try:
        map_conversion = _map_conversion(f, path, unit)
    except FormatError as e:
        map_conversion, georef_error = None, str(e)
    try:
        site = _site_reference(f, unit, path)
    except FormatError as e:
        site, georef_error = None, georef_error or str(e)
    skipped: dict[str, int] = {}
    left_out: dict[str, str] = {}
    wanted = []
    kept = []                             # of the classes read, with geometry or not (aggregates)
    for e in f.by_type("IfcProduct"):
        if not e.is_a("IfcElement"):
            continue
        if classes is not None:
            keep = any(e.is_a(c) for c in classes)
        else:
            keep = not any(e.is_a(c) for c in SKIP_CLASSES)
        if keep:
            kept.append(e)
        if keep and e.Representation is not None:
            wanted.append(e)
        else:
            skipped[e.is_a()] = skipped.get(e.is_a(), 0) + 1
            if not keep:
                left_out[str(e.GlobalId)] = e.is_a()
    _unique_guids(kept, path)
    if not wanted:
        raise InputError(f"{path}: no physical element with geometry"
                         + (f" of class {', '.join(classes)}" if classes else ""))
    s = ifcopenshell.geom.settings()
    s.set("use-world-coords", True)
    try:
        s.set("context-types", ["Model"])
    except Exception:   # older settings names: every context is iterated
        pass
    meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    try:
        it = ifcopenshell.geom.iterator(s, f, threads or max(1, multiprocessing.cpu_count()), include=wanted)
        if it.initialize():
            while True:
                sh = it.get()
                v = np.asarray(sh.geometry.verts, float).reshape(-1, 3)
                fc = np.asarray(sh.geometry.faces, np.int64).reshape(-1, 3)
                if len(fc):
                    meshes[int(sh.id)] = (v, fc)
                if not it.next():
                    break
    except RuntimeError as e:   # e.g. "Requested type <instance> does not match actual type <null>"
        raise FormatError(f"{path}: ifcopenshell cannot build its geometry ({e})") from None
    import ifcopenshell.ifcopenshell_wrapper as wrapper

    decl = wrapper.schema_by_name(f.schema_identifier)   # IFC4X3_ADD2, not IFC4X3
    ancestry: dict[str, tuple[str, ...]] = {}

    def types_of(cls: str) -> tuple[str, ...]:
        if cls not in ancestry:
            chain, t = [], decl.declaration_by_name(cls)
            while t is not None:
                chain.append(t.name())
                t = t.supertype()
            ancestry[cls] = tuple(chain)
        return ancestry[cls]

    elements = []
    for e in wanted:
        if e.id() not in meshes:
            skipped[e.is_a()] = skipped.get(e.is_a(), 0) + 1
            continue
        v, fc = meshes[e.id()]
        elements.append(IfcElement(str(e.GlobalId), e.is_a(), str(e.Name or ""), _storey(e), v, fc, types_of(e.is_a())))
    if not elements:
        raise InputError(f"{path}: none of its {len(wanted)} elements has triangulable body geometry")
    # aggregates (IfcRoof, IfcStair, IfcCurtainWall…) often carry no body of their own: a 4D
    # schedule that names one means its parts
    import ifcopenshell.util.element as ue

    have = {e.guid for e in elements}
    parts: dict[str, tuple[str, ...]] = {}
    aggregate_names: dict[str, list[str]] = {}
    without: dict[str, str] = {}
    for e in f.by_type("IfcElement"):
        g = str(e.GlobalId)
        if g in have or g in left_out:
            continue
        kids = tuple(str(k.GlobalId) for k in ue.get_decomposition(e) if str(k.GlobalId) in have)
        if kids:
            parts[g] = kids
            if e.Name:
                aggregate_names.setdefault(str(e.Name), []).append(g)
        else:
            without[g] = e.is_a()
    proj = f.by_type("IfcProject")
    return IfcPlan(path, f.schema, str(proj[0].Name or "") if proj else "", tuple(elements), map_conversion,
                   site, skipped, unit, parts, without, left_out,
                   {n: tuple(g) for n, g in aggregate_names.items()}, georef_error)
