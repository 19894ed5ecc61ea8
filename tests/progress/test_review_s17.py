"""Review s17 of ``sitelens progress``: a millimetre IFC and a georeference outside its CRS's
domain, dangling references, strict schedule dates and headers, the ICP note's count, elements
without geometry told of, and a damaged points.ply. Against a model folder made from the
synthetic site's truth (cameras and points where the photos see the site), not a reconstruction."""
from __future__ import annotations

import dataclasses
import json
import logging
import re
from datetime import date
from pathlib import Path

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import FormatError
from sitelens.io.ifc import read_ifc
from sitelens.progress.align import align_plan, refine_icp
from sitelens.progress.schedule import read_schedule
from sitelens.reconstruct.georegister import EnuOrigin
from sitelens.synth.photos import FOCAL_OVER_WIDTH, camera_poses, site_boxes, site_quads
from sitelens.synth.plan import write_plan_ifc

ORIGIN = (55.704, 13.191, 40.0)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The synthetic plan (IFC4, metres, IfcMapConversion to UTM) and a model folder in its ENU
    frame: 24 cameras round the site and 3 points per m² (3 cm noise) on what was built."""
    root = tmp_path_factory.mktemp("s17")
    rng = np.random.default_rng(1)
    boxes = site_boxes(rng)
    quads = site_quads(rng, boxes)
    written = write_plan_ifc(root / "plan.ifc", boxes, ORIGIN)
    pts = []
    for q in quads:
        a, b, _, d = q.corners
        n = rng.poisson(np.linalg.norm(np.cross(b - a, d - a)) * 3.0)
        u, v = rng.random(n), rng.random(n)
        pts.append(a + u[:, None] * (b - a) + v[:, None] * (d - a))
    pts = np.concatenate(pts)
    pts += rng.normal(0, 0.03, pts.shape)
    w, h = 800, 600
    f = FOCAL_OVER_WIDTH * w
    K = [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]
    images = [{"image": f"v{i:02d}.jpg", "intrinsics": {"K": K, "width": w, "height": h, "model": "PINHOLE",
                                                        "params": [f, f, w / 2, h / 2]},
               "R_cam_from_world": R.tolist(), "t_cam_from_world": (-R @ c).tolist(),
               "capture_time": "2026-05-04T10:00:00"}
              for i, (c, R) in enumerate(camera_poses(24, rng))]
    model = root / "model"
    model.mkdir()
    (model / "cameras.json").write_text(json.dumps({"frame": "enu", "images": images, "origin": {
        "lat_deg": ORIGIN[0], "lon_deg": ORIGIN[1], "alt_m": ORIGIN[2]}}))
    _write_ply(model / "points.ply", pts)
    return {"root": root, "plan": root / "plan.ifc", "model": model, "written": written, "points": pts}


def _write_ply(path: Path, xyz: np.ndarray) -> None:
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex %d\nproperty double x\nproperty double y\n"
            "property double z\nend_header\n" % len(xyz))
    path.write_bytes(head.encode() + np.asarray(xyz, "<f8").tobytes())


def _progress(site, plan: Path, out: Path, *extra: str) -> int:
    return main(["progress", str(site["model"]), str(plan), "--out", str(out), "--overlays", "0", "--no-refine",
                 *extra])


def _edit(src: Path, dst: Path, pattern: str, repl: str) -> Path:
    out, n = re.subn(pattern, repl, src.read_text(), flags=re.M)
    assert n == 1, f"{pattern!r} matched {n} times"
    dst.write_text(out)
    return dst


def _decisions(out: Path) -> tuple[dict, np.ndarray]:
    rep = json.loads((out / "progress.json").read_text())
    return {e["guid"]: e["status"] for e in rep["elements"]}, np.array(rep["alignment"]["enu_from_plan"])


# 1. a millimetre IFC (its Eastings in millimetres where no MapUnit is given) is placed as the metre one

def _mm(src: Path, dst: Path, map_unit_metre: bool = False) -> Path:
    import ifcopenshell
    import ifcopenshell.util.unit as uu

    f = ifcopenshell.open(str(src))
    if map_unit_metre:              # MapUnit METRE: Eastings stay metres, Scale takes the mm → m
        crs = f.by_type("IfcProjectedCRS")[0]
        crs.MapUnit = f.createIfcSIUnit(None, "LENGTHUNIT", None, "METRE")
    uu.convert_file_length_units(f, "MILLIMETERS").write(str(dst))
    return dst


def test_a_millimetre_plan_is_placed_and_decided_as_the_metre_plan(site, tmp_path):
    o = EnuOrigin(*ORIGIN)
    m = read_ifc(site["plan"])
    ref = align_plan(m, o)
    for map_unit in (False, True):
        p = _mm(site["plan"], tmp_path / f"plan_mm{int(map_unit)}.ifc", map_unit)
        mm = read_ifc(p)
        assert mm.length_unit_m == pytest.approx(0.001)
        a = align_plan(mm, o)
        assert a.method == "map_conversion" and a.linearisation_m < 1e-3
        assert np.allclose(a.enu_from_plan, ref.enu_from_plan, atol=1e-5)
        assert mm.map_conversion.map_unit_m == pytest.approx(1.0 if map_unit else 0.001)
        # and the site reference (IfcSite's RefElevation in millimetres) too
        s = align_plan(dataclasses.replace(mm, map_conversion=None), o)
        assert np.allclose(s.enu_from_plan, align_plan(dataclasses.replace(m, map_conversion=None), o).enu_from_plan,
                           atol=1e-5)
    # MapUnit millimetre in a metre file: Eastings in millimetres, Scale 1000 × the grid's
    mc = m.map_conversion
    text = site["plan"].read_text()
    crs_line = re.search(r"^#(\d+)=IFCPROJECTEDCRS\('EPSG:32633',\$,\$,\$,\$,\$,\$\);", text, re.M)
    text = text.replace(crs_line.group(0), f"#{crs_line.group(1)}=IFCPROJECTEDCRS('EPSG:32633',$,$,$,$,$,#999999);"
                        "\n#999999=IFCSIUNIT(*,.LENGTHUNIT.,.MILLI.,.METRE.);")
    text, n = re.subn(r"^(#\d+=IFCMAPCONVERSION\(#\d+,#\d+,)[^;]*\);",
                      lambda g: g.group(1) + f"{mc.eastings * 1000!r},{mc.northings * 1000!r},"
                      f"{mc.orthogonal_height * 1000!r},{mc.x_axis_abscissa!r},{mc.x_axis_ordinate!r},"
                      f"{mc.scale * 1000!r});", text, flags=re.M)
    assert n == 1
    (tmp_path / "mapunit_mm.ifc").write_text(text)
    a = align_plan(read_ifc(tmp_path / "mapunit_mm.ifc"), o)
    assert np.allclose(a.enu_from_plan, ref.enu_from_plan, atol=1e-5)
    # no MapUnit, Eastings in metres and Scale = 0.001 × the grid factor (project unit / CRS unit,
    # as buildingSMART's GRF005 has it): the CRS's metres, not the project's millimetres (5,934 km off)
    p = _mm(site["plan"], tmp_path / "plan_mm_grf005.ifc", True)
    text, n = re.subn(r"^(#\d+=IFCPROJECTEDCRS\('EPSG:32633',\$,\$,\$,\$,\$,)#\d+\);", r"\g<1>$);",
                      p.read_text(), flags=re.M)
    assert n == 1
    p.write_text(text)
    mm = read_ifc(p)
    assert mm.map_conversion.scale == pytest.approx(0.001 * mc.scale) and mm.map_conversion.map_unit_m == 1.0
    a = align_plan(mm, o)
    assert np.allclose(a.enu_from_plan, ref.enu_from_plan, atol=1e-5)


def test_without_mapunit_scale_is_a_unit_ratio_only_where_it_is_the_project_unit_over_the_crs_unit(tmp_path):
    """IfcMapConversion without MapUnit: the CRS's unit where Scale = project unit / CRS unit
    (times a grid factor), else the project's (IFC4); a grid factor alone is never a unit."""
    import ifcopenshell

    from sitelens.io.ifc import _map_unit_m

    f = ifcopenshell.file(schema="IFC4")
    utm, ftus = f.createIfcProjectedCRS("EPSG:32633"), f.createIfcProjectedCRS("EPSG:2263")
    us_ft = 1200 / 3937
    p = tmp_path / "p.ifc"
    assert _map_unit_m(utm, 0.001, p, 0.001 * 0.99975) == 1.0            # mm project, Eastings in metres
    assert _map_unit_m(utm, 0.001, p, 0.99975) == 0.001                  # mm project, Eastings in mm
    assert _map_unit_m(utm, 1.0, p, 0.9996) == 1.0
    assert _map_unit_m(ftus, 1.0, p, 3.2808333 * 0.99998) == pytest.approx(us_ft, rel=1e-9)   # Eastings in US feet
    assert _map_unit_m(ftus, 1.0, p, 0.9996) == 1.0                      # Eastings in metres (IFC4)
    assert _map_unit_m(ftus, 0.3048, p, 1.0) == 0.3048                   # a foot project: its own feet (IFC4)
    assert _map_unit_m(f.createIfcProjectedCRS("LOCAL:unknown"), 0.001, p, 0.001) == 0.001
    # and a metre plan on a US-feet CRS, Eastings in feet and Scale 3.2808: placed as its twin
    # with MapUnit metre (it landed 3.28 × too far)
    base = ("ISO-10303-21;\nHEADER;FILE_DESCRIPTION((''),'2;1');FILE_NAME('','',(''),(''),'','','');"
            "FILE_SCHEMA(('IFC4'));ENDSEC;\nDATA;\n")
    o = EnuOrigin(40.75, -73.98, 10.0)
    placed = []
    for e_ft, scale, unit in ((988000.0, 3937 / 1200 * 0.99998, "$"), (988000.0 * us_ft, 0.99998, "#90")):
        text = (base + "#1=IFCPROJECT('0YvctVUKr0kugbFTf53O9L',$,'p',$,$,$,$,(#11),#2);\n"
                "#2=IFCUNITASSIGNMENT((#3));\n#3=IFCSIUNIT(*,.LENGTHUNIT.,$,.METRE.);\n"
                "#11=IFCGEOMETRICREPRESENTATIONCONTEXT($,'Model',3,1.E-05,#12,$);\n"
                "#12=IFCAXIS2PLACEMENT3D(#13,$,$);\n#13=IFCCARTESIANPOINT((0.,0.,0.));\n"
                f"#19=IFCPROJECTEDCRS('EPSG:2263',$,$,$,$,$,{unit});\n"
                f"#20=IFCMAPCONVERSION(#11,#19,{e_ft!r},{200000.0 * e_ft / 988000.0!r},0.,1.,0.,{scale!r});\n"
                "#90=IFCSIUNIT(*,.LENGTHUNIT.,$,.METRE.);\n"
                "#30=IFCWALL('2O2Fr$t4X7Zf8NOew3FLOH',$,'w',$,$,#31,#40,$,$);\n"
                "#31=IFCLOCALPLACEMENT($,#12);\n#40=IFCPRODUCTDEFINITIONSHAPE($,$,(#41));\n"
                "#41=IFCSHAPEREPRESENTATION(#11,'Body','SweptSolid',(#42));\n"
                "#42=IFCEXTRUDEDAREASOLID(#43,#12,#45,3.);\n#43=IFCRECTANGLEPROFILEDEF(.AREA.,$,$,20.,10.);\n"
                "#45=IFCDIRECTION((0.,0.,1.));\nENDSEC;\nEND-ISO-10303-21;\n")
        (tmp_path / "ft.ifc").write_text(text)
        placed.append(align_plan(read_ifc(tmp_path / "ft.ifc"), o).enu_from_plan)
    assert np.allclose(placed[0], placed[1], atol=1e-4), (placed[0][:3, 3], placed[1][:3, 3])


def test_the_millimetre_plan_gives_the_metre_plans_decisions_end_to_end(site, tmp_path, capsys):
    assert _progress(site, site["plan"], tmp_path / "m") == 0
    p = _mm(site["plan"], tmp_path / "plan_mm.ifc")
    assert _progress(site, p, tmp_path / "mm") == 0, capsys.readouterr().err
    (d0, T0), (d1, T1) = _decisions(tmp_path / "m"), _decisions(tmp_path / "mm")
    truth = {e["guid"]: e["built"] for e in site["written"]}
    assert d0 == d1 and np.allclose(T0, T1, atol=1e-5)
    decided = [g for g, s in d0.items() if s != "not_observed"]
    assert len(decided) >= 20 and all((d0[g] == "built") == truth[g] for g in decided)


def test_a_georeference_off_its_crs_domain_is_one_line_naming_the_file_and_entity(site, tmp_path, capsys):
    o = EnuOrigin(*ORIGIN)
    far = _edit(site["plan"], tmp_path / "far.ifc", r"(IFCMAPCONVERSION\(#\d+,#\d+,)[0-9.E+-]+,",
                r"\g<1>3.86322E+10,")
    with pytest.raises(FormatError, match=r"far\.ifc: IfcMapConversion .*no finite place"):
        align_plan(read_ifc(far), o)
    high = _edit(site["plan"], tmp_path / "high.ifc", r"^(#\d+=IFCSITE\(.*\(13,11,27,\d+\),)[0-9.E+-]+,",
                 r"\g<1>1.E+300,")
    with pytest.raises(FormatError, match=r"high\.ifc: IfcSite .*no finite place"):
        align_plan(dataclasses.replace(read_ifc(high), map_conversion=None), o)
    capsys.readouterr()
    assert _progress(site, far, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "far.ifc: IfcMapConversion" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


# 2. a dangling reference (an entity deleted) is refused, naming the file and the missing #id

def test_a_dangling_reference_is_refused_naming_the_missing_id(site, tmp_path, capsys):
    import ifcopenshell

    text = site["plan"].read_text()
    wall = re.search(r"^#(\d+)=IFCWALL\('[^']*',\$,'B1 south wall',\$,\$,#(\d+),#(\d+)", text, re.M)
    place = wall.group(2)
    cut = _edit(site["plan"], tmp_path / "cut.ifc", rf"^#{place}=IFCLOCALPLACEMENT\(.*\n", "")
    with pytest.raises(FormatError, match=rf"cut\.ifc: #{wall.group(1)}=IFCWALL refers to #{place} \(ObjectPlacement\)"):
        read_ifc(cut)
    solid = re.search(r"^#(\d+)=IFCEXTRUDEDAREASOLID", text, re.M).group(1)
    noshape = _edit(site["plan"], tmp_path / "noshape.ifc", rf"^#{solid}=IFCEXTRUDEDAREASOLID\(.*\n", "")
    with pytest.raises(FormatError, match=rf"noshape\.ifc: #\d+=IFCSHAPEREPRESENTATION refers to #{solid} "):
        read_ifc(noshape)
    # what another file left in ifcopenshell's (process-wide) log is not this file's
    ifcopenshell.open(str(cut))
    assert len(read_ifc(site["plan"]).elements) == 26
    capsys.readouterr()
    assert _progress(site, cut, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"refers to #{place}" in err and not (tmp_path / "out").exists()


# 4. schedule dates are YYYY-MM-DD only, a header names each column once; --as-of likewise

def test_schedule_dates_are_yyyy_mm_dd_only_and_columns_are_not_named_twice(site, tmp_path, capsys):
    plan = read_ifc(site["plan"])
    g = plan.elements[0].guid
    f = tmp_path / "s.csv"
    f.write_text(f"guid,planned_finish\n{g},2026-05-04\n")
    assert read_schedule(f, plan) == {g: date(2026, 5, 4)}
    for bad in ("20260504", "2026-W19-1", "2026W191", "2026-5-4", "２０２６-05-04"):
        f.write_text(f"guid,planned_finish\n{g},{bad}\n", encoding="utf-8")
        with pytest.raises(FormatError, match=r"s\.csv:2: planned_finish .* is not a date \(YYYY-MM-DD\)"):
            read_schedule(f, plan)
    f.write_text(f"guid,planned_finish,planned_finish\n{g},2026-05-04,2026-09-01\n")
    with pytest.raises(FormatError, match=r"s\.csv:1: the header names column 'planned_finish' twice"):
        read_schedule(f, plan)
    f.write_text(f"guid,guid,planned_finish\n{g},x,2026-05-04\n")
    with pytest.raises(FormatError, match=r"'guid' twice"):
        read_schedule(f, plan)
    for bad in ("20260504", "2026-W19-1", "2026W191"):
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            main(["progress", str(site["model"]), str(site["plan"]), "--as-of", bad])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert f"--as-of: expected a date YYYY-MM-DD, got '{bad}'" in err and "Traceback" not in err


# 5. the ICP note names the count that is short

def test_the_icp_note_names_the_count_that_is_short():
    many, few = np.zeros((61687, 3)), np.zeros((40, 3))
    r = refine_icp(many, many, few)
    assert not r.accepted and "40 as-built points" in r.note and "61687" not in r.note and "(need 50)" in r.note
    r = refine_icp(few, few, many)
    assert "40 samples of the plan's surfaces" in r.note and "61687" not in r.note
    r = refine_icp(few[:3], few[:3], few)
    assert "3 samples" in r.note and "40 as-built points" in r.note


# 6. elements left out for want of triangulable geometry are told of on stderr

def test_elements_without_geometry_are_warned_of(site, tmp_path, caplog):
    import ifcopenshell
    import ifcopenshell.api as api

    f = ifcopenshell.open(str(site["plan"]))
    body = next(c for c in f.by_type("IfcGeometricRepresentationSubContext") if c.ContextIdentifier == "Body")
    storey = f.by_type("IfcBuildingStorey")[0]
    guids = []
    for i in range(7):          # a wall whose only shape is a line: nothing to triangulate
        w = api.run("root.create_entity", f, ifc_class="IfcWall", name=f"axis wall {i}")
        line = f.createIfcPolyline([f.createIfcCartesianPoint((0.0, 0.0, 0.0)), f.createIfcCartesianPoint((5.0, 0.0, 0.0))])
        rep = f.createIfcShapeRepresentation(body, "Body", "Curve", [line])
        w.Representation = f.createIfcProductDefinitionShape(None, None, [rep])
        api.run("spatial.assign_container", f, products=[w], relating_structure=storey)
        guids.append(w.GlobalId)
    p = tmp_path / "axis.ifc"
    f.write(str(p))
    with caplog.at_level(logging.WARNING, logger="sitelens.progress.pipeline"):
        assert _progress(site, p, tmp_path / "out") == 0
    err = caplog.text
    assert re.search(r"axis\.ifc: 7 elements have no triangulable body geometry and are not assessed: "
                     + re.escape(guids[0]) + r" \(IfcWall\)", err), err
    assert "and 2 more" in err and guids[6] not in err
    rep = json.loads((tmp_path / "out" / "progress.json").read_text())
    assert rep["elements_skipped"] == {"IfcWall": 7} and len(rep["elements"]) == 26
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sitelens.progress.pipeline"):
        assert _progress(site, site["plan"], tmp_path / "out2") == 0
    assert "triangulable" not in caplog.text


# 7. a damaged points.ply is refused, not read as padding and stale memory

@pytest.mark.parametrize("body, says", [
    ("1 2 3\n4 5 6\n", "truncated: header says 10 vertices, read 2"),
    ("1 2 3\n1 2 abc\n" + "4 5 6\n" * 8, "vertex 1: z = 'abc' is not a number"),
    ("1 2 3\n1 2\n" + "4 5 6\n" * 8, "vertex 1 has 2 values, the header gives 3"),
    ("1 2 3\n1 2 nan\n" + "4 5 6\n" * 8, "vertex 1: z = 'nan' is not a finite number"),
    ("1 2 3\n" * 9 + "4 5 inf\n", "vertex 9: z = 'inf' is not a finite number"),
])
def test_a_damaged_ascii_points_ply_is_refused(site, tmp_path, capsys, body, says):
    import shutil

    model = tmp_path / "model"
    shutil.copytree(site["model"], model)
    (model / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n" + body)
    capsys.readouterr()
    rc = main(["progress", str(model), str(site["plan"]), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "points.ply: damaged (" in err and says in err and not (tmp_path / "out").exists()


def test_a_binary_points_ply_with_a_nan_is_refused(site, tmp_path):
    from sitelens.progress.pipeline import read_model

    model = tmp_path / "model"
    model.mkdir()
    (model / "cameras.json").write_bytes((site["model"] / "cameras.json").read_bytes())
    pts = site["points"][:100].copy()
    pts[7, 2] = np.nan
    _write_ply(model / "points.ply", pts)
    with pytest.raises(FormatError, match=r"points\.ply: damaged \(1 of 100 vertices have NaN or infinite coordinates \(the first: vertex 7\)"):
        read_model(model)
    _write_ply(model / "points.ply", site["points"][:100])
    assert len(read_model(model).points) == 100
    # an ASCII file that is whole reads as before
    (model / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n1 2 3\n4 5 6\n")
    assert read_model(model).points.tolist() == [[1, 2, 3], [4, 5, 6]]
