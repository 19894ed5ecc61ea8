"""The as-planned IFC model of the synthetic photo site (``sitelens synth photos`` writes it as
``plan.ifc``), with the ground truth of which planned elements were built.

Built (rendered in the photos): each of the three buildings' four walls (0.3 m thick, the outer
face on the rendered facade, up to the underside of the roof) and its 0.3 m roof slab (its edge
is the top of the facade). Planned but not built (absent from every
photo): a second storey on building 3 (four walls and a roof), a fourth building east of
building 3, and a 2 m boundary wall south of building 1. The scaffold in the photos is in no
plan: its points are "unplanned".

The file is IFC4 and georeferenced both ways IFC allows: ``IfcMapConversion`` to UTM (grid
convergence and scale factor from pyproj, so the project frame is exactly the site's ENU frame)
and ``IfcSite`` reference latitude/longitude/elevation with true north along project +y.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitelens.synth.photos import Box

WALL_T = 0.3      # wall thickness (m), inward from the facade
SLAB_T = 0.3      # roof slab thickness (m), below the roof plane
PLAN_TIME_STAMP = "2026-05-04T09:00:00"   # the header's time: the day the synthetic photos are taken


@dataclass(frozen=True)
class PlannedBox:
    """Walls and a roof slab over a footprint, from z0 to z0 + h; ``built``: in the photos."""

    name: str
    x0: float
    y0: float
    w: float
    d: float
    z0: float
    h: float
    built: bool
    roof: bool = True


def planned_boxes(boxes: list[Box]) -> list[PlannedBox]:
    """The plan over the site's three buildings: what is built and what is still to come."""
    b1, b2, b3 = boxes
    return [PlannedBox("B1", b1.x0, b1.y0, b1.w, b1.d, 0.0, b1.h, True),
            PlannedBox("B2", b2.x0, b2.y0, b2.w, b2.d, 0.0, b2.h, True),
            PlannedBox("B3", b3.x0, b3.y0, b3.w, b3.d, 0.0, b3.h, True),
            PlannedBox("B3 level 2", b3.x0, b3.y0, b3.w, b3.d, b3.h, 3.0, False),
            PlannedBox("B4", 11.0, -6.0, 5.0, 5.0, 0.0, 5.0, False)]


def _utm_epsg(lat: float, lon: float) -> int:
    zone = int((lon + 180) // 6) + 1
    return (32600 if lat >= 0 else 32700) + zone


def _order_sets(f) -> None:
    """Every SET of entities (IfcUnitAssignment.Units, a relation's RelatedElements, …) in the order
    of the entities' ids: ifcopenshell.api keeps them in Python sets, whose order varies from run
    to run; a SET's order means nothing in IFC, so this changes no meaning."""
    import ifcopenshell

    schema = ifcopenshell.schema_by_name(f.schema)
    for ent in f:
        for i, a in enumerate(schema.declaration_by_name(ent.is_a()).all_attributes()):
            agg = a.type_of_attribute().as_aggregation_type()
            v = ent[i]
            if agg is not None and agg.type_of_aggregation_string() == "set" and v \
                    and all(isinstance(x, ifcopenshell.entity_instance) for x in v):
                ent[i] = sorted(v, key=lambda e: e.id())


def write_plan_ifc(path: Path, boxes: list[Box], origin_lat_lon_alt: tuple[float, float, float]) -> list[dict]:
    """Write the plan as IFC4 at path (ENU metres = project frame); returns one dict per element:
    guid, name, ifc_class, built."""
    import ifcopenshell
    import ifcopenshell.api
    import ifcopenshell.guid
    from pyproj import Transformer

    lat0, lon0, alt0 = origin_lat_lon_alt
    f = ifcopenshell.api.run("project.create_file", version="IFC4")
    project = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcProject", name="sitelens synthetic site")
    ifcopenshell.api.run("unit.assign_unit", f, length={"is_metric": True, "raw": "METERS"},
                         area={"is_metric": True, "raw": "SQUARE_METERS"}, volume={"is_metric": True, "raw": "CUBIC_METERS"})
    model = ifcopenshell.api.run("context.add_context", f, context_type="Model")
    body = ifcopenshell.api.run("context.add_context", f, context_type="Model", context_identifier="Body",
                                target_view="MODEL_VIEW", parent=model)
    site = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcSite", name="synthetic site")
    building = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcBuilding", name="site works")
    ifcopenshell.api.run("aggregate.assign_object", f, products=[site], relating_object=project)
    ifcopenshell.api.run("aggregate.assign_object", f, products=[building], relating_object=site)
    storeys = {}
    for name in ("Level 0", "Level 1"):
        st = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcBuildingStorey", name=name)
        ifcopenshell.api.run("aggregate.assign_object", f, products=[st], relating_object=building)
        storeys[name] = st

    # georeference: IfcSite reference point, and IfcMapConversion to UTM
    def dms(deg: float) -> list[int]:
        sign = -1 if deg < 0 else 1
        a = abs(deg)
        d = int(a)
        m = int((a - d) * 60)
        s = int((a - d - m / 60) * 3600)
        us = int(round(((a - d - m / 60) * 3600 - s) * 1e6))
        return [sign * d, sign * m, sign * s, sign * us]
    site.RefLatitude, site.RefLongitude, site.RefElevation = dms(lat0), dms(lon0), float(alt0)
    epsg = _utm_epsg(lat0, lon0)
    to_grid = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    from sitelens.reconstruct.georegister import EnuOrigin
    o = EnuOrigin(lat0, lon0, alt0)
    ll = o.to_wgs84(np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]))
    e, n = to_grid.transform(ll[:, 1], ll[:, 0])
    dx, dy = e[1] - e[0], n[1] - n[0]
    scale = math.hypot(dx, dy) / 100.0
    ifcopenshell.api.run("georeference.add_georeferencing", f, ifc_class="IfcMapConversion", name=f"EPSG:{epsg}")
    ifcopenshell.api.run("georeference.edit_georeferencing", f,
                         coordinate_operation={"Eastings": float(e[0]), "Northings": float(n[0]),
                                               "OrthogonalHeight": float(alt0),
                                               "XAxisAbscissa": dx / math.hypot(dx, dy),
                                               "XAxisOrdinate": dy / math.hypot(dx, dy), "Scale": scale},
                         projected_crs={"Name": f"EPSG:{epsg}"})

    made: list = []                    # (element, name, class, built), in the order written

    def place(product, origin_xyz, x_axis) -> None:
        x = np.array([x_axis[0], x_axis[1], 0.0]) / math.hypot(*x_axis)
        z = np.array([0.0, 0.0, 1.0])
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, origin_xyz
        ifcopenshell.api.run("geometry.edit_object_placement", f, product=product, matrix=m)

    def add(ifc_class: str, name: str, rep, origin_xyz, x_axis, built: bool, storey: str) -> None:
        el = ifcopenshell.api.run("root.create_entity", f, ifc_class=ifc_class, name=name)
        place(el, origin_xyz, x_axis)
        ifcopenshell.api.run("geometry.assign_representation", f, product=el, representation=rep)
        ifcopenshell.api.run("spatial.assign_container", f, products=[el], relating_structure=storeys[storey])
        made.append((el, name, ifc_class, built))

    for b in planned_boxes(boxes):
        storey = "Level 0" if b.z0 == 0 else "Level 1"
        c = [(b.x0, b.y0), (b.x0 + b.w, b.y0), (b.x0 + b.w, b.y0 + b.d), (b.x0, b.y0 + b.d)]
        for k, side in enumerate(("south", "east", "north", "west")):
            (ax, ay), (bx, by) = c[k], c[(k + 1) % 4]
            length = math.hypot(bx - ax, by - ay)
            # local y (thickness) is to the left of the wall's direction: inside a counter-clockwise footprint
            # walls stop under the roof slab, which bears on them: the slab's edge is the top of the facade
            rep = ifcopenshell.api.run("geometry.add_wall_representation", f, context=body, length=length,
                                       height=b.h - (SLAB_T if b.roof else 0.0), thickness=WALL_T)
            add("IfcWall", f"{b.name} {side} wall", rep, (ax, ay, b.z0), (bx - ax, by - ay), b.built, storey)
        if b.roof:
            rep = ifcopenshell.api.run("geometry.add_slab_representation", f, context=body, depth=SLAB_T,
                                       polyline=[(0.0, 0.0), (b.w, 0.0), (b.w, b.d), (0.0, b.d), (0.0, 0.0)])
            add("IfcSlab", f"{b.name} roof", rep, (b.x0, b.y0, b.z0 + b.h - SLAB_T), (1.0, 0.0), b.built, storey)
    # a boundary wall south of building 1, 2 m high, 0.2 m thick, not built
    rep = ifcopenshell.api.run("geometry.add_wall_representation", f, context=body, length=10.0, height=2.0,
                               thickness=0.2)
    add("IfcWall", "boundary wall", rep, (-14.0, -3.0, 0.0), (1.0, 0.0), False, "Level 0")
    # the same site writes the same file: GlobalIds drawn from the plan itself (ifcopenshell draws
    # random ones), its SETs in one order and the header's time fixed, so that truth.json, schedule.csv and plan.ifc of
    # one seed are byte for byte the same
    key = hashlib.sha256(repr(([(b.x0, b.y0, b.w, b.d, b.h) for b in boxes],
                               tuple(origin_lat_lon_alt))).encode()).digest()
    for k, ent in enumerate(f.by_type("IfcRoot")):
        ent.GlobalId = ifcopenshell.guid.compress(hashlib.sha256(key + k.to_bytes(4, "big")).hexdigest()[:32])
    _order_sets(f)
    f.header.file_name.time_stamp = PLAN_TIME_STAMP
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    f.write(str(path))
    return [{"guid": el.GlobalId, "name": name, "ifc_class": c, "built": built} for el, name, c, built in made]


#: planned finish dates of the synthetic schedule; the photos are taken on 2026-05-04
SCHEDULE = {"B1": "2026-03-20", "B2": "2026-04-10", "B2 roof": "2026-06-15", "B3": "2026-04-24",
            "B3 level 2": "2026-04-30", "B4": "2026-07-31", "boundary wall": "2026-05-01"}


def write_schedule(path: Path, planned: list[dict]) -> None:
    """A schedule CSV (guid, name, planned_finish) for the plan's elements: building 2's roof is
    due after the photos' date (built early: "ahead"), building 3's second storey and the
    boundary wall before it (not built: "behind"), building 4 after it ("not due")."""
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["guid", "name", "planned_finish"])
        for e in planned:
            key = e["name"] if e["name"] in SCHEDULE else next(
                (k for k in sorted(SCHEDULE, key=len, reverse=True) if e["name"].startswith(k + " ")), None)
            if key is not None:
                w.writerow([e["guid"], e["name"], SCHEDULE[key]])
