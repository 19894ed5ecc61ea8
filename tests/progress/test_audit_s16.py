"""Audit s16: aggregates named in a schedule by name, incomplete or out-of-range georeferences,
degenerate transform pairs and duplicate GlobalIds, each refused with one line naming the file."""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from datetime import date

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.ifc import read_ifc
from sitelens.progress.align import align_plan
from sitelens.progress.schedule import read_schedule
from sitelens.synth.photos import site_boxes
from sitelens.synth.plan import write_plan_ifc

ORIGIN = (55.704, 13.191, 40.0)


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory):
    """The synthetic site's plan (IFC4, IfcMapConversion and IfcSite reference) and what it holds."""
    p = tmp_path_factory.mktemp("plan") / "plan.ifc"
    written = write_plan_ifc(p, site_boxes(np.random.default_rng(1)), ORIGIN)
    return p, written


def _variant(plan_file, tmp_path, name: str, pattern: str, repl: str) -> Path:
    text = plan_file[0].read_text()
    out, n = re.subn(pattern, repl, text, flags=re.M)
    assert n == 1, f"{pattern!r} matched {n} times"
    p = tmp_path / name
    p.write_text(out)
    return p


# 1. a schedule row naming an aggregate by its name dates its parts, as a row with its GlobalId does

def test_a_schedule_row_naming_an_aggregate_by_name_dates_its_parts(plan_file, tmp_path):
    import ifcopenshell
    import ifcopenshell.api as api

    f = ifcopenshell.open(str(plan_file[0]))
    slabs = {e.Name: e for e in f.by_type("IfcSlab")}
    roof = api.run("root.create_entity", f, ifc_class="IfcRoof", name="Roofs")
    api.run("aggregate.assign_object", f, relating_object=roof, products=[slabs["B1 roof"], slabs["B2 roof"]])
    shared = api.run("root.create_entity", f, ifc_class="IfcRoof", name="B3 roof")   # named as its one part (Revit)
    api.run("aggregate.assign_object", f, relating_object=shared, products=[slabs["B3 roof"]])
    p = tmp_path / "roofs.ifc"
    f.write(str(p))
    plan = read_ifc(p)
    assert plan.aggregate_names["Roofs"] == (roof.GlobalId,)
    parts = {slabs["B1 roof"].GlobalId, slabs["B2 roof"].GlobalId}
    assert set(plan.parts[roof.GlobalId]) == parts

    sched = tmp_path / "s.csv"
    sched.write_text("name,planned_finish\nRoofs,2026-03-01\n")
    assert read_schedule(sched, plan) == {g: date(2026, 3, 1) for g in parts}
    sched.write_text(f"guid,planned_finish\n{roof.GlobalId},2026-03-01\n")    # the same by GlobalId
    assert read_schedule(sched, plan) == {g: date(2026, 3, 1) for g in parts}
    # a row of a part wins over its aggregate's, in any order
    for rows in ("Roofs,2026-03-01\nB1 roof,2026-05-01\n", "B1 roof,2026-05-01\nRoofs,2026-03-01\n"):
        sched.write_text("name,planned_finish\n" + rows)
        due = read_schedule(sched, plan)
        assert due[slabs["B1 roof"].GlobalId] == date(2026, 5, 1) and due[slabs["B2 roof"].GlobalId] == date(2026, 3, 1)
    sched.write_text("name,planned_finish\nB3 roof,2026-04-01\n")
    assert read_schedule(sched, plan) == {slabs["B3 roof"].GlobalId: date(2026, 4, 1)}
    sched.write_text("name,planned_finish\nRoofs,2026-03-01\nRoofs,2026-04-01\n")
    with pytest.raises(FormatError, match=r"s.csv:3: .* is also on line 2 with another date"):
        read_schedule(sched, plan)
    sched.write_text("name,planned_finish\nNo such roof,2026-03-01\n")
    with pytest.raises(FormatError, match=r"s.csv:2: no element named 'No such roof' in roofs.ifc"):
        read_schedule(sched, plan)


# 2. IfcMapConversion with a required attribute unset ($)

def _placed_by_georef_or_transform(p: Path, msg: str) -> None:
    """The file is read; placing it by its georeference is refused, naming the file, entity and
    attribute and pointing to --transform; a --transform places it all the same."""
    from sitelens.reconstruct.georegister import EnuOrigin

    plan = read_ifc(p)
    assert plan.map_conversion is None or plan.site is None
    with pytest.raises(FormatError, match=rf"{p.name}: {msg}: the IFC's georeference cannot place the plan; "
                                          r"fix it, or give --transform$"):
        align_plan(plan, EnuOrigin(*ORIGIN))
    t = p.with_suffix(".json")
    t.write_text(json.dumps({"enu_from_plan": np.eye(4).tolist()}))
    assert align_plan(plan, EnuOrigin(*ORIGIN), transform=t).method == "transform"


@pytest.mark.parametrize("position, attr", [(0, "Eastings"), (1, "Northings"), (2, "OrthogonalHeight")])
def test_a_map_conversion_without_a_required_attribute_is_named(plan_file, tmp_path, position, attr):
    pattern = r"^(#\d+=IFCMAPCONVERSION\(#\d+,#\d+,)([^,]+),([^,]+),([^,]+),"
    repl = ["\\2", "\\3", "\\4"]
    repl[position] = "$"
    p = _variant(plan_file, tmp_path, "mc_null.ifc", pattern, "\\1" + ",".join(repl) + ",")
    assert "$" in next(ln for ln in p.read_text().splitlines() if "IFCMAPCONVERSION" in ln)
    _placed_by_georef_or_transform(p, rf"IfcMapConversion #\d+ has no {attr}")


# 3. IfcSite reference angles out of range

@pytest.mark.parametrize("old, new, msg", [
    (r"\(55,42,14,400000\)", "(95,0,0,0)", r"IfcSite #\d+ RefLatitude 95.0° is outside \[-90, 90\]"),
    (r"\(13,11,27,600000\)", "(-190,0,0,0)", r"IfcSite #\d+ RefLongitude -190.0° is outside \[-180, 180\]")])
def test_a_site_reference_out_of_range_names_the_file_and_attribute(plan_file, tmp_path, old, new, msg):
    p = _variant(plan_file, tmp_path, "site_bad.ifc", old, new)
    _placed_by_georef_or_transform(p, msg)


# 4. transform pairs: non-finite numbers and point sets that fix no transform

@pytest.fixture(scope="module")
def plan(plan_file):
    return read_ifc(plan_file[0])


def _pairs(src, dst, **extra) -> dict:
    return {**extra, "pairs": [{"plan_m": list(a), "enu_m": list(b)} for a, b in zip(src, dst)]}


SRC = [[0, 0, 0], [10, 0, 0], [0, 8, 0], [3, 3, 6.0]]


@pytest.mark.parametrize("doc, match", [
    (_pairs(SRC[:3], [[0, 0, 0], [1, 0, 0], [0, 1, float("nan")]]), r"t.json: pair 3: enu_m must be finite numbers"),
    (_pairs([[0, 0, 0], [float("inf"), 0, 0], [0, 1, 0]], SRC[:3]), r"t.json: pair 2: plan_m must be finite numbers"),
    (_pairs(SRC[:3], [[5, 5, 0]] * 3, scale=True), r"t.json: the pairs' enu_m points are all in one place: they fix no"),
    (_pairs(SRC[:3], [[5, 5, 0]] * 3), r"t.json: the pairs' enu_m points are all in one place"),
    (_pairs(SRC, [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], scale=True),
     r"t.json: the pairs' enu_m points are collinear \(on one line\): they fix no transform"),
    (_pairs([[i, 0, 0] for i in range(3)], SRC[:3]), r"t.json: the pairs' plan_m points are collinear"),
    (_pairs(SRC, [[1e300 * x for x in p] for p in SRC], scale=True),
     r"t.json: the pairs' enu_m points lie too far apart to be metres on one site")])
def test_transform_pairs_that_fix_no_transform_are_refused(plan, tmp_path, doc, match):
    f = tmp_path / "t.json"
    f.write_text(json.dumps(doc))          # NaN and Infinity as Python's json writes (and reads) them
    with pytest.raises(InputError, match=match):
        align_plan(plan, None, transform=f)


@pytest.mark.parametrize("scale", [0.0, -1.0, float("nan")])
def test_a_fitted_scale_that_is_not_positive_and_finite_is_refused(plan, tmp_path, monkeypatch, scale):
    import sitelens.progress.align as align

    monkeypatch.setattr(align, "umeyama", lambda src, dst, with_scale: np.diag([scale, scale, scale, 1.0]))
    f = tmp_path / "t.json"
    f.write_text(json.dumps(_pairs(SRC, SRC, scale=True)))
    with pytest.raises(InputError, match=r"t.json: the pairs fit no transform \(scale"):
        align_plan(plan, None, transform=f)


def test_transform_pairs_with_scale_still_fit(plan, tmp_path):
    T = np.array([[0, -2.0, 0, 1], [2.0, 0, 0, 2], [0, 0, 2.0, 3], [0, 0, 0, 1]])
    src = np.array(SRC)
    f = tmp_path / "t.json"
    f.write_text(json.dumps(_pairs(src.tolist(), (src @ T[:3, :3].T + T[:3, 3]).tolist(), scale=True)))
    a = align_plan(plan, None, transform=f)
    assert np.allclose(a.enu_from_plan, T, atol=1e-9) and max(a.residuals_m) < 1e-9


@pytest.mark.parametrize("doc, match", [
    (_pairs(SRC, SRC, scale="false"), r"t.json: 'scale' must be true or false, got 'false'"),
    (_pairs(SRC, SRC, scales=True), r"t.json: unknown key 'scales' beside 'pairs' \(it takes 'pairs', 'scale'\)"),
    ({"enu_from_plan": np.eye(4).tolist(), "scale": True}, r"t.json: unknown key 'scale' beside 'enu_from_plan'"),
    ({"enu_from_plan": np.eye(4).tolist(), "metod": "pairs"}, r"t.json: unknown key 'metod' beside 'enu_from_plan'"),
    (_pairs(SRC, SRC, enu_from_plan=np.eye(4).tolist()), r"t.json: give one of 'enu_from_plan' .* not both"),
    ({"scale": True}, r"t.json: give one of 'enu_from_plan' .* got neither")])
def test_a_transform_file_says_what_it_cannot_take(plan, tmp_path, doc, match):
    """"scale": "false" fitted a scale (a string is truthy), and a misspelt key was passed over:
    the fit then was rigid, unsaid."""
    f = tmp_path / "t.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=match):
        align_plan(plan, None, transform=f)


def test_an_earlier_runs_alignment_serves_as_a_transform(plan, tmp_path):
    T = np.array([[0, -1.0, 0, 1], [1.0, 0, 0, 2], [0, 0, 1.0, 3], [0, 0, 0, 1]])
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"method": "pairs+icp", "enu_from_plan": T.tolist(), "residuals_m": [0.01], "note": "",
                             "linearisation_m": None, "icp": None, "local_origin_m": [0, 0, 0]}))
    a = align_plan(plan, None, transform=f)
    assert a.method == "transform" and np.allclose(a.enu_from_plan, T)


def test_a_transform_pair_far_from_the_fit_is_warned_of(plan, tmp_path, caplog):
    """Pairs that disagree by metres (a point matched to the wrong corner) were taken without a
    word; the residuals were only in progress.json."""
    dst = [list(p) for p in SRC]
    dst[3] = [3, 3 + 6.0, 6.0]                # the fourth pair's enu_m 6 m off
    f = tmp_path / "t.json"
    f.write_text(json.dumps(_pairs(SRC, dst)))
    with caplog.at_level(logging.WARNING, logger="sitelens.progress.align"):
        a = align_plan(plan, None, transform=f)
    assert max(a.residuals_m) > 2 and re.search(r"t.json: pair \d lies [\d.]+ m \(on the plan\) from where the "
                                                r"fitted transform puts it", caplog.text), caplog.text
    caplog.clear()
    f.write_text(json.dumps(_pairs(SRC, SRC)))
    with caplog.at_level(logging.WARNING, logger="sitelens.progress.align"):
        align_plan(plan, None, transform=f)
    assert "lies" not in caplog.text
    # a model in SfM units (10 to the metre, placed with a scale): judged in plan metres, so a pair
    # 0.2 m off on the plan (2 units in the model) is no warning, and one 3 m off is
    for off, warned in ((0.2, False), (3.0, True)):
        caplog.clear()
        dst = [[10 * c for c in p] for p in SRC]
        dst[3] = [dst[3][0], dst[3][1] + 10 * off, dst[3][2]]
        f.write_text(json.dumps(_pairs(SRC, dst, scale=True)))
        with caplog.at_level(logging.WARNING, logger="sitelens.progress.align"):
            align_plan(plan, None, transform=f)
        assert ("lies" in caplog.text) == warned, (off, caplog.text)


# 5. duplicate GlobalIds, refused when the IFC is read (they were a failure at the very end)

def test_two_elements_with_one_globalid_are_refused_when_read(plan_file, tmp_path):
    g0, g1 = plan_file[1][0]["guid"], plan_file[1][1]["guid"]
    p = _variant(plan_file, tmp_path, "dupguid.ifc", "'" + re.escape(g1) + "'", f"'{g0}'")
    with pytest.raises(FormatError, match=rf"dupguid.ifc: GlobalId '{re.escape(g0)}' is used by 2 elements "
                                          r"\(#\d+, #\d+\)$"):
        read_ifc(p)


def test_a_shared_globalid_among_elements_not_read_does_not_refuse_the_file(plan_file, tmp_path):
    """Only the elements read (and the aggregates of their parts) are keyed by GlobalId: two
    walls sharing one do not stop a reading of the slabs alone."""
    walls = [w["guid"] for w in plan_file[1] if w["ifc_class"] == "IfcWall"]
    p = _variant(plan_file, tmp_path, "dupwalls.ifc", "'" + re.escape(walls[1]) + "'", f"'{walls[0]}'")
    assert read_ifc(p, classes=("IfcSlab",)).elements
    with pytest.raises(FormatError, match="is used by 2 elements"):
        read_ifc(p, classes=("IfcWall",))
