"""Placing the plan (georeference chains, transform files, ICP) and the per-element status rule,
on the synthetic site's plan with exact as-built points."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.ifc import read_ifc
from sitelens.progress.align import align_plan, refine_icp
from sitelens.progress.schedule import progress_state, read_schedule
from sitelens.progress.status import StatusOptions, ViewCamera, element_status, observed_surface
from sitelens.reconstruct.georegister import EnuOrigin
from sitelens.synth.photos import FOCAL_OVER_WIDTH, camera_poses, site_boxes, site_quads
from sitelens.synth.plan import write_plan_ifc, write_schedule

ORIGIN = (55.704, 13.191, 40.0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The plan, its truth, 36 cameras round the site and as-built points sampled on what the
    photos show (buildings, ground, scaffold), 3 per m², 3 cm noise."""
    rng = np.random.default_rng(1)
    boxes = site_boxes(rng)
    quads = site_quads(rng, boxes)
    root = tmp_path_factory.mktemp("plan")
    written = write_plan_ifc(root / "plan.ifc", boxes, ORIGIN)
    write_schedule(root / "schedule.csv", written)
    poses = camera_poses(36, rng)
    w, h = 800, 600
    f = FOCAL_OVER_WIDTH * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    cams = [ViewCamera(f"v{i}", K, w, h, R, -R @ c) for i, (c, R) in enumerate(poses)]
    pts, scaffold = [], []
    for k, q in enumerate(quads):
        a, b, _, d = q.corners
        n = rng.poisson(np.linalg.norm(np.cross(b - a, d - a)) * 3.0)
        u, v = rng.random(n), rng.random(n)
        pts.append(a + u[:, None] * (b - a) + v[:, None] * (d - a))
        scaffold.append(np.full(n, k >= 16))         # quads: ground, 3 × (4 walls + roof), then the scaffold
    pts = np.concatenate(pts) + rng.normal(0, 0.03, (sum(len(p) for p in pts), 3))
    plan = read_ifc(root / "plan.ifc")
    return {"root": root, "plan": plan, "truth": {e["guid"]: e["built"] for e in written}, "cams": cams,
            "points": pts, "scaffold": np.concatenate(scaffold)}


def _meshes(plan, T=np.eye(4)):
    return [dataclasses.replace(e, vertices=e.vertices @ T[:3, :3].T + T[:3, 3]) for e in plan.elements]


def test_georeference_chains_agree_with_pyproj(world):
    plan = world["plan"]
    o = EnuOrigin(*ORIGIN)
    for p in (plan, dataclasses.replace(plan, map_conversion=None)):
        a = align_plan(p, o)
        assert a.method == ("map_conversion" if p.map_conversion else "site_reference")
        assert np.allclose(a.enu_from_plan, np.eye(4), atol=2e-4) and a.linearisation_m < 1e-3
    # another model origin 20 m away: the plan lands where pyproj puts the site origin in that frame
    o2 = EnuOrigin(55.7042, 13.1913, 37.0)
    expect = o2.to_enu(o.to_wgs84(np.zeros((1, 3))))[0]
    for p in (plan, dataclasses.replace(plan, map_conversion=None)):
        a = align_plan(p, o2)
        assert a.apply(np.zeros((1, 3)))[0] == pytest.approx(expect, abs=0.01)
    with pytest.raises(InputError, match="not georeferenced"):
        align_plan(plan, None)
    with pytest.raises(InputError, match="no georeference"):
        align_plan(dataclasses.replace(plan, map_conversion=None, site=None), o)


def test_transform_files(world, tmp_path):
    plan = world["plan"]
    c, s = np.cos(0.3), np.sin(0.3)
    T = np.array([[c, -s, 0, 5], [s, c, 0, -2], [0, 0, 1, 1.5], [0, 0, 0, 1]])
    src = np.array([[0, 0, 0], [10, 0, 0], [0, 8, 0], [3, 3, 6.0]])
    dst = src @ T[:3, :3].T + T[:3, 3]
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"pairs": [{"plan_m": a.tolist(), "enu_m": b.tolist()} for a, b in zip(src, dst)]}))
    a = align_plan(plan, None, transform=f)
    assert a.method == "pairs" and np.allclose(a.enu_from_plan, T, atol=1e-9) and max(a.residuals_m) < 1e-9
    f.write_text(json.dumps({"enu_from_plan": T.tolist()}))
    assert np.allclose(align_plan(plan, None, transform=f).enu_from_plan, T)
    for doc, err, match in [({"enu_from_plan": [[1, 0], [0, 1]]}, FormatError, "4×4"),
                            ({"pairs": [{"plan_m": [0, 0, 0], "enu_m": [0, 0, 0]}]}, FormatError, "at least 3"),
                            ({"pairs": [{"plan_m": [i, 0, 0], "enu_m": [i, 0, 0]} for i in range(3)]}, InputError,
                             "collinear"),
                            ({"enu_from_plan": "identity"}, FormatError, "4×4"),
                            ({"enu_from_plan": [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, FormatError, "4×4"),
                            ({"enu_from_plan": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.1, 0, 0, 2]]},
                             FormatError, r"last row \[0, 0, 0, 1\]"),
                            ({"enu_from_plan": [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                             FormatError, "similarity"),
                            ({"enu_from_plan": [[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]},
                             FormatError, "similarity"),
                            ({"pairs": [{"plan": [0, 0, 0]}] * 3}, FormatError, "plan_m")]:
        f.write_text(json.dumps(doc))
        with pytest.raises(err, match=match):
            align_plan(plan, None, transform=f)


def test_status_tells_built_from_not_built(world):
    r = element_status(_meshes(world["plan"]), world["points"], world["cams"])
    truth = world["truth"]
    wrong = [e.name for e in r.elements if (e.status == "built") != truth[e.guid]]
    assert wrong == []
    assert r.counts() == {"built": 15, "not_built": 11, "not_observed": 0}
    built_ev = [e.evidence for e in r.elements if truth[e.guid]]
    absent_ev = [e.evidence for e in r.elements if not truth[e.guid]]
    assert min(built_ev) > 0.3 and max(absent_ev) < 0.02
    # the scaffold is in no plan: its points are "unplanned" (all but those touching a wall)
    un = np.zeros(len(world["points"]), bool)
    un[r.unplanned] = True
    assert un[world["scaffold"]].mean() > 0.8


def test_status_follows_the_evidence(world):
    plan, pts = world["plan"], world["points"]
    meshes = _meshes(plan)
    wall = next(m for m in meshes if m.name == "B1 south wall")
    lo, hi = wall.vertices.min(0) - 0.5, wall.vertices.max(0) + 0.5
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    r = element_status(meshes, pts[~inside], world["cams"])          # the wall was taken down
    assert next(e for e in r.elements if e.guid == wall.guid).status == "not_built"
    # cameras that all look away see nothing: nothing can be told not built
    far = [ViewCamera(c.name, c.K, c.width, c.height, c.R, c.R @ np.array([0, 0, 500.0]) + c.t) for c in world["cams"]]
    r = element_status(meshes, pts[~inside], far, StatusOptions(max_range_m=60))
    assert {e.status for e in r.elements} <= {"built", "not_observed"}
    assert next(e for e in r.elements if e.guid == wall.guid).status == "not_observed"


def test_icp_takes_out_a_gps_like_misplacement(world):
    plan, pts = world["plan"], world["points"]
    a = np.radians(1.0)
    T = np.array([[np.cos(a), -np.sin(a), 0, 0.6], [np.sin(a), np.cos(a), 0, -0.4], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    T[:3, :3] *= 1.02
    icp = refine_icp(*observed_surface(_meshes(plan, T), world["cams"]), pts)
    assert icp.accepted and icp.scale == pytest.approx(1.02, abs=0.005)
    fixed = icp.plan_fix @ T                        # should be the identity again
    probe = np.array([[-14, 3, 0], [14, 14, 12], [8, -14, 7.0]])
    before = np.abs(probe @ T[:3, :3].T + T[:3, 3] - probe).max()
    after = np.abs(probe @ fixed[:3, :3].T + fixed[:3, 3] - probe).max()
    # 80 % of these points are ground, in no plan, pulling at the walls' feet: a decimetre is left
    assert before > 0.6 and after < 0.12
    far = np.eye(4)
    far[:3, 3] = [30, 0, 0]
    bad = refine_icp(*observed_surface(_meshes(plan, far), world["cams"]), pts)
    assert not bad.accepted and np.allclose(bad.plan_fix, np.eye(4)) and "refused" in bad.note


def test_schedule_file_and_states(world, tmp_path):
    from datetime import date

    plan = world["plan"]
    due = read_schedule(world["root"] / "schedule.csv", plan)
    assert len(due) == 26
    byname = {e.name: e.guid for e in plan.elements}
    assert due[byname["B2 roof"]] == date(2026, 6, 15) and due[byname["B2 south wall"]] == date(2026, 4, 10)
    f = tmp_path / "s.csv"
    f.write_text("name,planned_finish\nB1 roof,2026-01-02\n")
    assert read_schedule(f, plan) == {byname["B1 roof"]: date(2026, 1, 2)}
    for text, match in [("guid,planned_finish\nnope,2026-01-01\n", r"s.csv:2: no element with GlobalId"),
                        (f"guid,planned_finish\n\n{byname['B1 roof']},2026-01-01\n\nnope,2026-01-01\n",
                         r"s.csv:5: no element"),          # the file's own line, blank lines counted
                        ("name,planned_finish\nB1 roof,soon\n", r"s.csv:2: planned_finish 'soon' is not a date"),
                        ("what,when\n", "needs a header"),
                        ("guid,planned_finish\n", "lists no element"),
                        ("name,planned_finish\nB1 roof,2026-01-02\nB1 roof,2026-01-03\n",
                         r"s.csv:3: .* is also on line 2 with another date")]:
        f.write_text(text)
        with pytest.raises(FormatError, match=match):
            read_schedule(f, plan)
    d = date(2026, 5, 4)
    assert [progress_state("built", date(2026, 5, 1), d), progress_state("built", date(2026, 6, 1), d),
            progress_state("not_built", date(2026, 5, 1), d), progress_state("not_built", date(2026, 6, 1), d),
            progress_state("not_observed", date(2026, 5, 1), d), progress_state("not_built", None, d)] == [
        "on_schedule", "ahead", "behind", "not_due", "not_observed", "not_built"]


def test_schedule_aggregate_listed_twice_with_two_dates_is_refused(world, tmp_path):
    """As for an element of its own: the last row used to win silently for an aggregate."""
    from datetime import date

    plan = world["plan"]
    g = [e.guid for e in plan.elements]
    plan = dataclasses.replace(plan, parts={"ROOF": (g[0], g[1]), "STAIR": (g[1], g[2])})
    f = tmp_path / "s.csv"
    f.write_text("guid,planned_finish\nROOF,2026-05-04\nROOF,2026-05-04\n")   # the same date twice is fine
    assert read_schedule(f, plan) == {g[0]: date(2026, 5, 4), g[1]: date(2026, 5, 4)}
    f.write_text(f"guid,planned_finish\nROOF,2026-05-04\n{g[0]},2026-06-01\nROOF,2026-07-01\n")
    with pytest.raises(FormatError, match=r"s.csv:4: 'ROOF' is also on line 2 with another date \(2026-05-04 against 2026-07-01\)"):
        read_schedule(f, plan)
    f.write_text("guid,planned_finish\nROOF,2026-05-04\nSTAIR,2026-07-01\n")   # a part in both, two dates
    with pytest.raises(FormatError, match=r"s.csv:3: its part .* is also in 'ROOF' on line 2 with another date"):
        read_schedule(f, plan)


def test_site_reference_is_read_in_the_project_frame(world):
    """RefLatitude/RefLongitude sit at the site's placement origin; TrueNorth is a project-frame
    direction, so a rotated site placement must not turn the plan."""
    plan = dataclasses.replace(world["plan"], map_conversion=None)
    o = EnuOrigin(*ORIGIN)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    P = np.array([[c, -s, 0, 4.0], [s, c, 0, -3.0], [0, 0, 1, 0], [0, 0, 0, 1]])   # project from site
    rotated = dataclasses.replace(plan, site=dataclasses.replace(plan.site, placement=P))
    a0, a1 = align_plan(plan, o), align_plan(rotated, o)
    # the same project point is 10 m east of the reference point in both, wherever the site sits
    assert np.allclose(a1.apply(np.array([[14.0, -3.0, 0.0]])), a0.apply(np.array([[10.0, 0.0, 0.0]])), atol=1e-3)


def test_icp_is_not_tried_on_a_plan_nobody_sees(world):
    r = refine_icp(np.zeros((0, 3)), np.zeros((0, 3)), world["points"])
    assert not r.accepted and np.allclose(r.plan_fix, np.eye(4)) and "not tried" in r.note
    assert r.to_dict()["rms_before_m"] is None


def test_status_is_the_same_in_any_model_frame(world):
    """An SfM-frame model (scaled ×0.1, turned on its side, moved) placed by its similarity gives
    the statuses of the metric, z-up one: the comparison runs in the plan's frame."""
    import dataclasses as dc

    from sitelens.progress.pipeline import AsBuilt, in_plan_frame
    from scipy.spatial.transform import Rotation

    ref = element_status(_meshes(world["plan"]), world["points"], world["cams"])
    s, Q, u = 0.1, Rotation.from_euler("xz", [90, 40], degrees=True).as_matrix(), np.array([3.0, -7.0, 2.0])
    model_from_plan = np.eye(4)
    model_from_plan[:3, :3], model_from_plan[:3, 3] = s * Q, u
    pts = world["points"] @ (s * Q).T + u
    # cameras of the same photos in the model frame: x_cam ∝ R x_plan + t  ⇒  R Qᵀ, s t − R Qᵀ u
    cams = [dc.replace(c, R=c.R @ Q.T, t=s * c.t - c.R @ Q.T @ u) for c in world["cams"]]
    m = AsBuilt("sfm", None, pts, tuple(cams), (), None, "none")
    p2, c2 = in_plan_frame(m, model_from_plan)
    assert np.allclose(p2, world["points"], atol=1e-9)
    assert max(np.abs(a.R - b.R).max() + np.abs(a.t - b.t).max() for a, b in zip(c2, world["cams"])) < 1e-9
    r = element_status(_meshes(world["plan"]), p2, c2)
    assert [e.status for e in r.elements] == [e.status for e in ref.elements]


def test_a_storey_not_built_reads_not_built_when_the_plan_sits_low(world):
    """With the plan 0.3 m too low (what GPS-only placement left on one seed), the top of the built
    storey lies on the foot of the storey above, which was not built: its points reach no higher
    than that band, and it reads not built; the built walls reach most of their height."""
    T = np.eye(4)
    T[2, 3] = -0.3
    r = element_status(_meshes(world["plan"], T), world["points"], world["cams"])
    truth = world["truth"]
    assert [e.name for e in r.elements if e.status != "not_observed" and (e.status == "built") != truth[e.guid]] == []
    upper = [e for e in r.elements if "level 2" in e.name and "wall" in e.name]
    assert upper and all(e.status == "not_built" for e in upper)
    assert any(e.points >= 5 for e in upper)                     # it has points: the reach decides
    assert all(e.height_reach is None or e.height_reach < 0.35 for e in upper)
    assert min(e.height_reach for e in r.elements if truth[e.guid] and e.height_reach is not None) > 0.6
    # the rule off: the same plan reads the storey above as built
    loose = element_status(_meshes(world["plan"], T), world["points"], world["cams"], StatusOptions(min_height_reach=0))
    assert any(e.status == "built" for e in loose.elements if "level 2" in e.name and "wall" in e.name)


def test_map_conversion_edge_cases(world):
    """A zero X axis (IFC's default is (1, 0)) was an SVD that did not converge, a geographic
    target CRS the same, and Scale 0 a plan collapsed to a point without a word."""
    plan, o = world["plan"], EnuOrigin(*ORIGIN)
    mc = plan.map_conversion
    def with_axis(x, y):
        return dataclasses.replace(plan, map_conversion=dataclasses.replace(mc, x_axis_abscissa=x, x_axis_ordinate=y))
    assert np.allclose(align_plan(with_axis(0.0, 0.0), o).enu_from_plan, align_plan(with_axis(1.0, 0.0), o).enu_from_plan,
                       atol=1e-9)
    with pytest.raises(InputError, match="not a projected"):
        align_plan(dataclasses.replace(plan, map_conversion=dataclasses.replace(mc, crs="EPSG:4326")), o)
    with pytest.raises(InputError, match="Scale must be a positive"):
        align_plan(dataclasses.replace(plan, map_conversion=dataclasses.replace(mc, scale=0.0)), o)
