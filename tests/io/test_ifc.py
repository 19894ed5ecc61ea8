"""IFC reading (ifcopenshell): elements as meshes, georeference, bad files."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.ifc import read_ifc
from sitelens.synth.photos import site_boxes
from sitelens.synth.plan import SLAB_T, WALL_T, write_plan_ifc

ORIGIN = (55.704, 13.191, 40.0)
DATA = Path(os.environ.get("SITELENS_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("ifc") / "plan.ifc"
    boxes = site_boxes(np.random.default_rng(1))
    return p, boxes, write_plan_ifc(p, boxes, ORIGIN)


def test_synthetic_plan_reads_back_with_geometry_and_georeference(plan_file):
    path, boxes, written = plan_file
    plan = read_ifc(path)
    assert plan.schema == "IFC4" and len(plan.elements) == len(written) == 26
    assert {e.guid for e in plan.elements} == {w["guid"] for w in written}
    by = {e.name: e for e in plan.elements}
    b1 = boxes[0]
    south = by["B1 south wall"]
    lo, hi = south.vertices.min(0), south.vertices.max(0)
    # outer face on the facade, thickness inward, up to the underside of the roof slab
    assert lo == pytest.approx([b1.x0, b1.y0, 0], abs=1e-6)
    assert hi == pytest.approx([b1.x0 + b1.w, b1.y0 + WALL_T, b1.h - SLAB_T], abs=1e-6)
    roof = by["B1 roof"]
    assert roof.ifc_class == "IfcSlab" and roof.vertices[:, 2].max() == pytest.approx(b1.h)
    assert roof.area_m2() == pytest.approx(2 * b1.w * b1.d + 2 * (b1.w + b1.d) * SLAB_T, rel=1e-6)
    assert by["B3 level 2 north wall"].storey == "Level 1" and south.storey == "Level 0"
    mc = plan.map_conversion
    assert mc is not None and mc.crs == "EPSG:32633" and mc.orthogonal_height == pytest.approx(40.0)
    assert plan.site.lat_deg == pytest.approx(ORIGIN[0], abs=1e-6) and plan.site.elevation_m == pytest.approx(40.0)


def test_class_filter_and_bad_files(plan_file, tmp_path):
    path = plan_file[0]
    slabs = read_ifc(path, classes=("IfcSlab",))
    assert len(slabs.elements) == 5 and slabs.skipped == {"IfcWall": 21}
    plan = read_ifc(path)
    assert plan.select(("IfcWall",)).sum() == 21 and plan.select(("ifcbuildingelement",)).all()
    assert plan.elements[0].types[-1] == "IfcRoot" and plan.select(None).all()
    with pytest.raises(InputError, match="IfcColumn"):
        read_ifc(path, classes=("IfcColumn",))
    bad = tmp_path / "x.ifc"
    bad.write_text("not a step file")
    with pytest.raises(FormatError, match="x.ifc: not an IFC"):
        read_ifc(bad)
    cut = tmp_path / "cut.ifc"
    cut.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(FormatError, match="cut.ifc: truncated"):
        read_ifc(cut)
    with pytest.raises(InputError, match="no such IFC"):
        read_ifc(tmp_path / "none.ifc")


def test_duplex_model_elements(tmp_path):
    p = DATA / "ifc_models" / "duplex.ifc"
    if not p.is_file():
        pytest.skip(f"{p} not found")
    plan = read_ifc(p)
    n = {}
    for e in plan.elements:
        n[e.ifc_class] = n.get(e.ifc_class, 0) + 1
    # data README: 56 walls, 21 slabs, 24 windows, 14 doors; spaces and openings are left out
    assert n["IfcWallStandardCase"] == 56 and n["IfcSlab"] == 21 and n["IfcWindow"] == 24 and n["IfcDoor"] == 14
    assert plan.skipped["IfcOpeningElement"] == 50 and "IfcSpace" not in n and "IfcFurnishingElement" not in n
    assert plan.schema == "IFC2X3" and plan.map_conversion is None
    assert plan.site is not None and 41 < plan.site.lat_deg < 42 and -88 < plan.site.lon_deg < -87
    assert all(e.area_m2() > 0 for e in plan.elements)
    # the roof is an IfcRoof aggregate without a body of its own: a schedule row naming it means its slabs
    from sitelens.progress.schedule import read_schedule

    roof = "0jf0rYHfX3RAB3bSIRjmxl"
    assert roof in plan.parts and all(g in {e.guid for e in plan.elements} for g in plan.parts[roof])
    sched = tmp_path / "s.csv"
    sched.write_text(f"guid,planned_finish\n{roof},2026-03-01\n")
    assert set(read_schedule(sched, plan)) == set(plan.parts[roof])
    part = plan.parts[roof][0]                 # a row of one part wins over the roof's, in any order
    sched.write_text(f"guid,planned_finish\n{part},2026-05-01\n{roof},2026-03-01\n")
    due = read_schedule(sched, plan)
    assert str(due[part]) == "2026-05-01" and all(str(due[g]) == "2026-03-01" for g in plan.parts[roof][1:])
    opening = next(g for g, c in plan.left_out.items() if c == "IfcOpeningElement")
    sched.write_text(f"guid,planned_finish\n{opening},2026-03-01\n")
    with pytest.raises(FormatError, match="s.csv:2: GlobalId .* is an IfcOpeningElement, a class not compared"):
        read_schedule(sched, plan)


def test_ifc4x3_file_reads(tmp_path):
    """IFC4X3 files name their schema IFC4X3_ADD2 inside: one wall written by ifcopenshell.api."""
    import ifcopenshell.api as api

    f = api.run("project.create_file", version="IFC4X3")
    proj = api.run("root.create_entity", f, ifc_class="IfcProject", name="p")
    api.run("unit.assign_unit", f)
    ctx = api.run("context.add_context", f, context_type="Model")
    body = api.run("context.add_context", f, context_type="Model", context_identifier="Body",
                   target_view="MODEL_VIEW", parent=ctx)
    site = api.run("root.create_entity", f, ifc_class="IfcSite", name="s")
    api.run("aggregate.assign_object", f, relating_object=proj, products=[site])
    storey = api.run("root.create_entity", f, ifc_class="IfcBuildingStorey", name="L0")
    api.run("aggregate.assign_object", f, relating_object=site, products=[storey])
    wall = api.run("root.create_entity", f, ifc_class="IfcWall", name="W")
    api.run("spatial.assign_container", f, relating_structure=storey, products=[wall])
    rep = api.run("geometry.add_wall_representation", f, context=body, length=5, height=3, thickness=0.2)
    api.run("geometry.assign_representation", f, product=wall, representation=rep)
    api.run("geometry.edit_object_placement", f, product=wall)
    f.write(str(tmp_path / "w.ifc"))
    plan = read_ifc(tmp_path / "w.ifc")
    [w] = plan.elements
    assert plan.schema == "IFC4X3" and w.is_a("IfcWall") and w.storey == "L0"
    assert np.allclose(w.vertices.max(0) - w.vertices.min(0), [5, 0.2, 3], atol=1e-6)


def test_compound_angles_take_the_sign_of_the_first_part():
    from sitelens.io.ifc import _dms

    assert _dms((-87, -38, -21)) == pytest.approx(-(87 + 38 / 60 + 21 / 3600))
    assert _dms((-87, 38, 21)) == pytest.approx(-(87 + 38 / 60 + 21 / 3600))    # exporters that sign only the degrees
    assert _dms((0, -30, 0)) == pytest.approx(-0.5) and _dms(None) is None


def test_duplex_with_a_null_mandatory_reference_is_a_format_error(tmp_path):
    """IFC2X3 makes IfcProject.UnitsInContext mandatory; set to $, ifcopenshell (which reads
    lazily) raised a RuntimeError from its geometry iterator, a traceback."""
    p = DATA / "ifc_models" / "duplex.ifc"
    if not p.is_file():
        pytest.skip(f"{p} not found")
    text = p.read_text(errors="replace")
    import re

    m = re.search(r"^(#\d+=IFCPROJECT\(.*),#\d+\);$", text, re.M)
    assert m, "duplex.ifc's IfcProject line"
    bad = tmp_path / "nounits.ifc"
    bad.write_text(text.replace(m.group(0), m.group(1) + ",$);"))
    with pytest.raises(FormatError, match=r"nounits\.ifc: ifcopenshell cannot (read|build)"):
        read_ifc(bad)


def test_a_site_latitude_that_is_no_angle_is_a_georeference_error(plan_file, tmp_path):
    """RefLatitude written as a string: a ValueError traceback from the angle's parts; now a
    georeference error (raised where the plan would be placed by it), the elements still read."""
    text = plan_file[0].read_text()
    site = next(line for line in text.splitlines() if "=IFCSITE(" in line)
    bad = tmp_path / "badlat.ifc"
    bad.write_text(text.replace(site, site.replace("(55,42,14,400000)", "'abc'")))
    plan = read_ifc(bad)
    assert len(plan.elements) == 26 and plan.site is None
    assert "RefLatitude/RefLongitude: not a compound plane angle" in plan.georef_error


def test_a_dangling_reference_in_what_is_not_read_is_warned_of_not_refused(plan_file, tmp_path, caplog):
    """A property set whose property is missing refused a file whose placements and geometry
    were whole; a dangling reference in what places an element or gives its shape (here a profile
    an extruded solid uses, its outline gone) is still refused."""
    import logging
    import re

    import ifcopenshell
    import ifcopenshell.api as api

    path, _, _ = plan_file
    f = ifcopenshell.open(str(path))
    wall = f.by_type("IfcWall")[0]
    pset = api.run("pset.add_pset", f, product=wall, name="Pset_WallCommon")
    api.run("pset.edit_pset", f, pset=pset, properties={"IsExternal": True, "Reference": "W1"})
    props = [p.id() for p in pset.HasProperties]
    f.write(str(tmp_path / "pset.ifc"))
    text = (tmp_path / "pset.ifc").read_text()
    cut = re.sub(rf"^#(?:{props[0]}|{props[1]})=IFCPROPERTYSINGLEVALUE\(.*\n", "", text, flags=re.M)
    assert len(cut) < len(text)
    (tmp_path / "pset_cut.ifc").write_text(cut)
    with caplog.at_level(logging.WARNING, logger="sitelens.io.ifc"):
        plan = read_ifc(tmp_path / "pset_cut.ifc")
    assert len(plan.elements) == 26
    said = [r.getMessage() for r in caplog.records if r.name == "sitelens.io.ifc"]
    assert len(said) == 1 and f"pset_cut.ifc: #{pset.id()}=IFCPROPERTYSET refers to #{props[0]} (HasProperties)" \
        in said[0] and "and 1 more" in said[0], said
    outline = re.search(r"^#(\d+)=IFCARBITRARYCLOSEDPROFILEDEF\(\.AREA\.,\$,#(\d+)\);", text, re.M)
    (tmp_path / "outline.ifc").write_text(re.sub(rf"^#{outline.group(2)}=.*\n", "", text, flags=re.M))
    with pytest.raises(FormatError, match=rf"outline\.ifc: #{outline.group(1)}=IFCARBITRARYCLOSEDPROFILEDEF refers "
                                          rf"to #{outline.group(2)} \(OuterCurve\)"):
        read_ifc(tmp_path / "outline.ifc")


def test_a_missing_owner_history_is_warned_of_not_refused(plan_file, tmp_path, caplog):
    """Every product refers to its IfcOwnerHistory (who edited it, when), which sitelens never
    reads: a file cut before it was refused whole because a product held the reference."""
    import logging
    import re

    import ifcopenshell

    path, _, _ = plan_file
    f = ifcopenshell.open(str(path))
    org = f.createIfcOrganization(Name="sitelens tests")
    owner = f.createIfcOwnerHistory(f.createIfcPersonAndOrganization(f.createIfcPerson(), org),
                                    f.createIfcApplication(org, "1", "tests", "tests"), None, "ADDED", None, None,
                                    None, 0)
    for e in f.by_type("IfcRoot"):
        e.OwnerHistory = owner
    f.write(str(tmp_path / "owned.ifc"))
    text = (tmp_path / "owned.ifc").read_text()
    assert len(read_ifc(tmp_path / "owned.ifc").elements) == 26
    (tmp_path / "no_owner.ifc").write_text(re.sub(rf"^#{owner.id()}=IFCOWNERHISTORY.*\n", "", text, flags=re.M))
    with caplog.at_level(logging.WARNING, logger="sitelens.io.ifc"):
        plan = read_ifc(tmp_path / "no_owner.ifc")
    assert len(plan.elements) == 26
    assert any("(OwnerHistory)" in r.getMessage() for r in caplog.records if r.name == "sitelens.io.ifc")
