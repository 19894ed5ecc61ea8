"""``sitelens progress`` end to end: a synthetic photo log reconstructed with GPS only, its plan
and schedule, against the ground truth of which elements were built."""
from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest

from sitelens.cli import main


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    from sitelens.reconstruct.pipeline import reconstruct
    from sitelens.reconstruct.sfm import SfmOptions
    from sitelens.synth.photos import write_photo_site

    root = tmp_path_factory.mktemp("progress")
    write_photo_site(root / "site", seed=2, n_views=30, width=640, height=480)
    m = reconstruct(root / "site" / "images", root / "model", SfmOptions(max_num_features=2000, seed=1, num_threads=1))
    assert m.report["georegistration"]["method"] == "gps"
    return {"root": root, "plan": root / "site" / "plan.ifc", "schedule": root / "site" / "schedule.csv",
            "model": root / "model", "truth": json.loads((root / "site" / "truth.json").read_text())}


def test_progress_against_truth(site, capsys):
    rc = main(["progress", str(site["model"]), str(site["plan"]), "--schedule", str(site["schedule"])])
    out = capsys.readouterr().out
    assert rc == 0 and "placed by map_conversion+icp" in out and "against the schedule on 2026-05-04" in out
    d = site["model"] / "progress"
    rep = json.loads((d / "progress.json").read_text())
    truth = {e["guid"]: e["built"] for e in site["truth"]["plan"]["elements"]}
    decided = [e for e in rep["elements"] if e["status"] != "not_observed"]
    assert len(decided) >= 24
    assert all((e["status"] == "built") == truth[e["guid"]] for e in decided)
    states = {e["name"]: e["state"] for e in rep["elements"]}
    assert states["B2 roof"] == "ahead" and states["B3 level 2 south wall"] == "behind"
    assert states["B1 south wall"] == "on_schedule" and states["B4 south wall"] in ("not_due", "not_observed")
    icp = rep["alignment"]["icp"]
    assert icp["accepted"] and icp["rms_after_m"] < icp["rms_before_m"]
    # the plan's placement against the truth (plan frame = the truth's ENU frame): the true camera
    # centres placed like the plan should land on the model's cameras, much closer than by the
    # georeference alone (what the GPS-aligned model is off by)
    from sitelens.io.ifc import read_ifc
    from sitelens.progress.align import align_plan
    from sitelens.reconstruct.georegister import EnuOrigin

    cams = json.loads((site["model"] / "cameras.json").read_text())
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in site["truth"]["views"]}
    c_true = np.array([tc[e["image"]] for e in cams["images"]])
    c_model = np.array([e["center_m"] for e in cams["images"]])
    T = np.array(rep["alignment"]["enu_from_plan"])
    T0 = align_plan(read_ifc(site["plan"]), EnuOrigin(**cams["origin"])).enu_from_plan
    err = np.linalg.norm(c_true @ T[:3, :3].T + T[:3, 3] - c_model, axis=1).mean()
    err0 = np.linalg.norm(c_true @ T0[:3, :3].T + T0[:3, 3] - c_model, axis=1).mean()
    assert err < 0.5 * err0 and err < 0.3
    # plan.ply lies in the model's frame: each element's vertices are the plan's, placed by T
    import open3d as o3d

    v = np.asarray(o3d.io.read_triangle_mesh(str(d / "plan.ply")).vertices)
    plan_el = {e.guid: e for e in read_ifc(site["plan"]).elements}
    for e in rep["elements"][:5]:
        a, b = e["plan_ply_vertices"]
        want = plan_el[e["guid"]].vertices @ T[:3, :3].T + T[:3, 3]
        assert np.allclose(v[a:b], want, atol=1e-4)
    rows = list(csv.DictReader((d / "progress.csv").read_text().splitlines()))
    assert len(rows) == 26 and {r["state"] for r in rows} == set(states.values())
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(d / "plan.ply"))
    assert len(mesh.triangles) > 26 * 8 and mesh.has_vertex_colors()
    assert rep["overlays"] and all((d / o).is_file() for o in rep["overlays"])
    import cv2

    pic = cv2.imread(str(d / "progress.png"))
    assert pic is not None and pic.shape[1] >= 960
    # one BCF topic per element behind schedule, seen from the photo that shows it, in plan coordinates
    import zipfile
    from xml.etree import ElementTree as ET

    behind = {e["guid"] for e in rep["elements"] if e["state"] == "behind"}
    z = zipfile.ZipFile(d / "issues.bcfzip")
    vps = [ET.fromstring(z.read(n)) for n in z.namelist() if n.endswith("viewpoint.bcfv")]
    assert rep["issues"]["topics"] == len(vps) == len(behind) - rep["issues"]["elements_behind_unseen"] > 0
    assert {vp.find("Components/Selection/Component").get("IfcGuid") for vp in vps} <= behind
    true_centres = np.array([v["center_enu_m"] for v in site["truth"]["views"]])
    for vp in vps:                                   # plan frame = truth frame: at a true camera centre
        p = np.array([float(vp.find(f"PerspectiveCamera/CameraViewPoint/{a}").text) for a in "XYZ"])
        assert np.linalg.norm(true_centres - p, axis=1).min() < 1.0


def test_bad_input_leaves_outputs_alone(site, tmp_path, capsys):
    out = tmp_path / "p"
    notifc = tmp_path / "plan.ifc"
    notifc.write_text("hello")
    assert main(["progress", str(site["model"]), str(notifc), "--out", str(out)]) == 2
    assert "plan.ifc: not an IFC" in capsys.readouterr().err and not out.exists()
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(out), "--overlays", "0"]) == 0
    before = (out / "progress.json").read_bytes()
    bad = tmp_path / "s.csv"
    bad.write_text("guid,planned_finish\nnot-a-guid,2026-01-01\n")
    capsys.readouterr()
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(out), "--schedule", str(bad)]) == 2
    assert "s.csv:2: no element with GlobalId 'not-a-guid'" in capsys.readouterr().err
    assert (out / "progress.json").read_bytes() == before
    assert main(["progress", str(tmp_path), str(site["plan"])]) == 2
    assert "not a sitelens model folder" in capsys.readouterr().err
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(out), "--tolerance-m", "0"]) == 2
    # --out that is not a progress folder (the model itself, a file) is never replaced
    capsys.readouterr()
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(site["model"])]) == 2
    assert "is not a sitelens progress folder" in capsys.readouterr().err
    assert (site["model"] / "sparse" / "images.bin").is_file()
    # a plan its placement puts far from every photo: told so, not assessed as 'not observed'
    far = tmp_path / "far.json"
    far.write_text(json.dumps({"enu_from_plan": [[1, 0, 0, 5000], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}))
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(tmp_path / "q"),
                 "--transform", str(far), "--refine"]) == 2
    assert re.search(r"the --transform file puts the plan \d+\.\d km from the nearest photo", capsys.readouterr().err)
    assert not (tmp_path / "q").exists()


def test_classes_pick_what_is_reported_not_what_the_plan_is(site, tmp_path):
    """--classes IfcWall: only walls are reported, but the slabs still place the plan (the height),
    hide what is behind them and keep their own points off the walls."""
    out = tmp_path / "walls"
    assert main(["progress", str(site["model"]), str(site["plan"]), "--classes", "IfcWall", "--out", str(out),
                 "--overlays", "1"]) == 0
    rep = json.loads((out / "progress.json").read_text())
    truth = {e["guid"]: e["built"] for e in site["truth"]["plan"]["elements"]}
    assert len(rep["elements"]) == 21 and rep["elements_not_assessed"] == 5
    assert {e["ifc_class"] for e in rep["elements"]} == {"IfcWall"}
    decided = [e for e in rep["elements"] if e["status"] != "not_observed"]
    assert len(decided) >= 19 and all((e["status"] == "built") == truth[e["guid"]] for e in decided)
    assert rep["alignment"]["icp"]["shift_m"] < 2.0
    assert main(["progress", str(site["model"]), str(site["plan"]), "--classes", "IfcColumn", "--out", str(out)]) == 2
    assert (out / "progress.json").read_text() == json.dumps(rep, indent=1)       # left as it was


def test_as_of_leaves_out_later_photos_and_their_points(site, tmp_path):
    """A log of two days: reported as of the first, only its photos and the points they see count."""
    import shutil

    m = tmp_path / "model"
    shutil.copytree(site["model"], m, symlinks=True)
    doc = json.loads((m / "cameras.json").read_text())
    later = sorted(e["image"] for e in doc["images"])[::2]            # every other photo: the next day
    for e in doc["images"]:
        if e["image"] in later:
            e["capture_time"] = "2026-05-05" + e["capture_time"][10:]
    (m / "cameras.json").write_text(json.dumps(doc))
    assert main(["progress", str(m), str(site["plan"]), "--as-of", "2026-05-04", "--overlays", "0"]) == 0
    rep = json.loads((m / "progress" / "progress.json").read_text())
    assert rep["photos_used"] == len(doc["images"]) - len(later) and rep["photos_after_as_of"] == len(later)
    import open3d as o3d

    n_all = len(o3d.io.read_point_cloud(str(m / "points.ply")).points)
    assert 0.2 * n_all < rep["points_total"] < n_all
    truth = {e["guid"]: e["built"] for e in site["truth"]["plan"]["elements"]}
    decided = [e for e in rep["elements"] if e["status"] != "not_observed"]
    assert len(decided) >= 20 and all((e["status"] == "built") == truth[e["guid"]] for e in decided)
    assert main(["progress", str(m), str(site["plan"]), "--as-of", "2026-05-05", "--overlays", "0"]) == 0
    assert json.loads((m / "progress" / "progress.json").read_text())["photos_after_as_of"] == 0
    assert main(["progress", str(m), str(site["plan"]), "--as-of", "2026-05-01"]) == 2     # no photo that old


def test_a_plan_in_national_grid_coordinates_reads_the_same(site, tmp_path, monkeypatch):
    """The same plan drawn 2 600 km out (as IFCs in national-grid coordinates are), placed by the
    matching transform: the same statuses (float32 ray casting works near the plan, not near the
    IFC's origin), and ICP accepted (its limits are taken about the plan, not the IFC's origin)."""
    import dataclasses

    import sitelens.progress.pipeline as pp
    from sitelens.io.ifc import read_ifc
    from sitelens.progress.align import align_plan
    from sitelens.reconstruct.georegister import EnuOrigin

    cams = json.loads((site["model"] / "cameras.json").read_text())
    T0 = align_plan(read_ifc(site["plan"]), EnuOrigin(**cams["origin"])).enu_from_plan
    D = np.array([2.6e6, 1.2e6, 400.0])
    back = np.eye(4)
    back[:3, 3] = -D
    for name, M in (("near.json", T0), ("far.json", T0 @ back)):
        (tmp_path / name).write_text(json.dumps({"enu_from_plan": M.tolist()}))
    near = pp.run_progress(site["model"], site["plan"], out_dir=tmp_path / "a", transform=tmp_path / "near.json",
                           refine=False, overlays=0).report
    real = pp.read_ifc
    monkeypatch.setattr(pp, "read_ifc", lambda p: dataclasses.replace(
        real(p), elements=tuple(dataclasses.replace(e, vertices=e.vertices + D) for e in real(p).elements)))
    far = pp.run_progress(site["model"], site["plan"], out_dir=tmp_path / "b", transform=tmp_path / "far.json",
                          refine=False, overlays=0).report
    assert np.allclose(far["alignment"]["local_origin_m"], np.add(near["alignment"]["local_origin_m"], D))
    assert [e["status"] for e in far["elements"]] == [e["status"] for e in near["elements"]]
    assert [e["points"] for e in far["elements"]] == [e["points"] for e in near["elements"]]
    # ICP is not refused for the distance to the IFC's origin (it was: "61986 m" of shift). Its
    # result itself is only held to decimetres on a GPS-only model: moving its input by 1e-7 m
    # moves the placement by up to 0.3 m (walls seen from the ground barely hold height and scale)
    refined = pp.run_progress(site["model"], site["plan"], out_dir=tmp_path / "c", transform=tmp_path / "far.json",
                              refine=True, overlays=0).report
    assert refined["alignment"]["icp"]["accepted"] and refined["alignment"]["icp"]["shift_m"] < 2


def test_progress_holds_the_model_folder_while_it_runs(site, tmp_path):
    """An add-photos into the model (which swaps the whole folder, MODEL/progress in it) and a
    progress run into MODEL/progress must not overlap: while one holds the model folder, the
    other is refused at once, naming it. A progress run into a folder elsewhere only reads the
    model; two runs into one output folder refuse each other."""
    import shutil

    from sitelens.errors import InputError
    from sitelens.outdir import folder_lock
    from sitelens.progress import pipeline as pp
    from sitelens.reconstruct.pipeline import check_replaceable_model

    m = tmp_path / "model"
    shutil.copytree(site["model"], m, symlinks=True, ignore=shutil.ignore_patterns("progress"))
    with folder_lock(m):
        with pytest.raises(InputError, match="model: another sitelens run is writing this folder now"):
            pp.run_progress(m, site["plan"], overlays=0)
        assert not (m / "progress").exists()
        r = pp.run_progress(m, site["plan"], out_dir=tmp_path / "p", overlays=0)     # elsewhere: read only
        assert (tmp_path / "p" / "progress.json").is_file() and r.report["elements"]
    with folder_lock(tmp_path / "q"):
        with pytest.raises(InputError, match=r"q: another sitelens run"):
            pp.run_progress(m, site["plan"], out_dir=tmp_path / "q", overlays=0)
    pp.run_progress(m, site["plan"], overlays=0)
    assert (m / "progress" / "progress.json").is_file()
    assert not list(tmp_path.glob(".*.lock")) and not list(m.glob(".*.lock"))
    # a progress run killed (SIGKILL) leaves its lock in the model: not the user's, so no bar
    (m / ".progress.lock").write_text("")
    check_replaceable_model(m, {}, warn=False)


def test_a_progress_folder_with_the_users_files_or_the_inputs_is_not_replaced(site, tmp_path, capsys):
    """A folder holding progress.json and a file of the user's was replaced whole (the file lost),
    and a plan or schedule inside the output folder was deleted by the run that read it."""
    import shutil

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "progress.json").write_text("{}")
    (mine / "thesis.docx").write_text("precious")
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(mine), "--overlays", "0"]) == 2
    assert "is not a sitelens progress folder" in capsys.readouterr().err
    assert (mine / "thesis.docx").read_text() == "precious"
    out = tmp_path / "p"
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(out), "--overlays", "0"]) == 0
    shutil.copy(site["plan"], out / "plan.ifc")
    shutil.copy(site["schedule"], out / "schedule.csv")
    for args, flag in (([str(out / "plan.ifc")], "PLAN"),
                       ([str(site["plan"]), "--schedule", str(out / "schedule.csv")], "--schedule")):
        capsys.readouterr()
        assert main(["progress", str(site["model"]), *args, "--out", str(out), "--overlays", "0"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"sitelens: error: {flag} ") and "lies inside the output folder" in err, err
    assert (out / "plan.ifc").is_file() and (out / "schedule.csv").is_file()


def test_a_damaged_model_folder_is_named(site, tmp_path, capsys):
    """A cut points.ply was read as thousands of points at (0, 0, 0) and a report written;
    malformed cameras.json entries and georef.json were tracebacks."""
    import shutil

    def copy(name):
        m = tmp_path / name
        shutil.copytree(site["model"], m, symlinks=True, ignore=shutil.ignore_patterns("progress", "database.db"))
        return m

    cut = copy("cut")
    data = (cut / "points.ply").read_bytes()
    (cut / "points.ply").write_bytes(data[:len(data) // 3])
    notes = {}
    nul = copy("nul")
    cams = json.loads((nul / "cameras.json").read_text())
    cams["images"].append(None)
    (nul / "cameras.json").write_text(json.dumps(cams))
    geo = copy("geo")
    (geo / "georef.json").write_text("[1, 2]")
    when = copy("when")
    cams = json.loads((when / "cameras.json").read_text())
    cams["images"][0]["capture_time"] = 20260504
    (when / "cameras.json").write_text(json.dumps(cams))
    for m, needle in ((cut, "points.ply: damaged"), (nul, "cameras.json: 'images' must be a list"),
                      (geo, "georef.json: expected a JSON object")):
        capsys.readouterr()
        rc = main(["progress", str(m), str(site["plan"]), "--out", str(tmp_path / f"o-{m.name}"), "--overlays", "0"])
        notes[m.name] = capsys.readouterr().err
        assert rc == 2 and needle in notes[m.name], notes[m.name]
    # a capture time that is no text is no date: the photo is kept, as one without a date is
    assert main(["progress", str(when), str(site["plan"]), "--out", str(tmp_path / "o-when"), "--overlays", "0",
                 "--as-of", "2026-05-04"]) == 0


@pytest.mark.parametrize("field, value, needle", [
    ("width", 0, "intrinsics width and height must be ≥ 1 px"),
    ("params", [600, 400, 300], "intrinsics params must be"),
    ("K", [[0, 0, 1], [0, 0, 1], [0, 0, 1]], "focal lengths must be positive"),
])
def test_camera_entries_that_cannot_be_projected_through_are_named(site, tmp_path, capsys, field, value, needle):
    """A 0 px width divided by zero in the overlay, and SIMPLE_RADIAL params short of k indexed
    past their end: tracebacks."""
    import shutil

    m = tmp_path / "m"
    shutil.copytree(site["model"], m, symlinks=True, ignore=shutil.ignore_patterns("progress", "database.db"))
    cams = json.loads((m / "cameras.json").read_text())
    cams["images"][0]["intrinsics"][field] = value
    (m / "cameras.json").write_text(json.dumps(cams))
    rc = main(["progress", str(m), str(site["plan"]), "--out", str(tmp_path / "o"), "--overlays", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0] and cams["images"][0]["image"] in err[0], err
    assert not (tmp_path / "o").exists()


def test_a_class_that_matches_nothing_beside_one_that_does_is_named(site, tmp_path, capsys):
    assert main(["progress", str(site["model"]), str(site["plan"]), "--out", str(tmp_path / "c"),
                 "--classes", "IfcWall,IfcSlabb", "--overlays", "0"]) == 2
    assert "--classes: no element of class IfcSlabb" in capsys.readouterr().err


def test_a_photo_replaced_since_the_reconstruction_gets_no_overlay(site, tmp_path, caplog):
    """The plan was drawn over another picture, without a word, when a photo's file had been
    replaced (a memory card re-used) since the model was made."""
    import shutil

    m = tmp_path / "swap"
    shutil.copytree(site["model"], m, symlinks=False, ignore=shutil.ignore_patterns("progress", "database.db"))
    names = sorted(p.name for p in (m / "images").iterdir())
    for n in names:                           # every photo is now another one: no overlay at all
        shutil.copy(m / "images" / names[(names.index(n) + 1) % len(names)], m / "images" / (n + ".new"))
    for n in names:
        (m / "images" / (n + ".new")).replace(m / "images" / n)
    assert main(["progress", str(m), str(site["plan"]), "--out", str(tmp_path / "o"), "--overlays", "3"]) == 0
    rep = json.loads((tmp_path / "o" / "progress.json").read_text())
    assert rep["overlays"] == [] and "holds another photo than the one reconstructed" in caplog.text


def test_a_plan_placed_beside_the_reconstruction_is_refused_with_the_offset(site, tmp_path, capsys):
    """A Revit plan with RefElevation 0 lay 44 m below its site's photos: every element came out
    "not observed", exit 0. Placed 45 m down (or 60 m east) by --transform, it is now refused,
    naming the offset; placed right, it runs."""
    from sitelens.io.ifc import read_ifc
    from sitelens.progress.align import align_plan
    from sitelens.reconstruct.georegister import EnuOrigin

    cams = json.loads((site["model"] / "cameras.json").read_text())
    plan = read_ifc(site["plan"])
    T0 = align_plan(plan, EnuOrigin(**cams["origin"])).enu_from_plan
    v = np.concatenate([e.vertices for e in plan.elements])
    c = (v.min(0) + v.max(0)) / 2
    turn = np.eye(4)                  # the plan turned 90° about its centre (in its own frame)
    turn[:2, :2] = [[0, -1], [1, 0]]
    turn[:3, 3] = c - turn[:3, :3] @ c
    # turned, the points lie along the plan's own -y: the message still names the compass (west)
    for name, shift, spin, words in (("down.json", [0, 0, -45.0], np.eye(4), "above"),
                                     ("east.json", [60.0, 0, 0], np.eye(4), "west of"),
                                     ("turned.json", [60.0, 0, 0], turn, "west of")):
        M = np.eye(4)
        M[:3, 3] = shift
        (tmp_path / name).write_text(json.dumps({"enu_from_plan": (M @ T0 @ spin).tolist()}))
        rc = main(["progress", str(site["model"]), str(site["plan"]), "--transform", str(tmp_path / name),
                   "--out", str(tmp_path / name.replace(".json", "")), "--overlays", "0"])
        err = capsys.readouterr().err
        assert rc == 2 and "does not meet the reconstruction" in err and words in err, err
        assert "north" not in err and "south" not in err, err
        m = re.search(r"points lie ([\d.]+) m", err)
        assert m and 20 < float(m.group(1)) < 60, err
        assert not (tmp_path / name.replace(".json", "")).exists()
    (tmp_path / "right.json").write_text(json.dumps({"enu_from_plan": T0.tolist()}))
    assert main(["progress", str(site["model"]), str(site["plan"]), "--transform", str(tmp_path / "right.json"),
                 "--out", str(tmp_path / "right"), "--overlays", "0"]) == 0


def test_buried_footings_are_not_seen_and_leave_the_rest_alone(site, tmp_path, monkeypatch):
    """Nothing in the plan stood for the ground: footings 0.3 m below grade counted as seen from
    every camera, came out "not built", and as ICP targets lifted the plan 0.68 m, which turned
    built roofs "behind". The ground under the plan (its lowest as-built points) now hides them."""
    import dataclasses

    import sitelens.progress.pipeline as pp

    base = pp.run_progress(site["model"], site["plan"], out_dir=tmp_path / "a", overlays=0).report
    real = pp.read_ifc

    def with_footings(p):
        plan = real(p)
        extra = []
        for k, e in enumerate(plan.elements):
            z = e.vertices[:, 2]
            if e.is_a("IfcWall") and abs(z.min()) < 0.05 and z.max() - z.min() > 1.0:
                v = e.vertices.copy()
                v[:, 2] = -0.8 + 0.5 * (z - z.min()) / (z.max() - z.min())     # 0.3–0.8 m below grade
                extra.append(dataclasses.replace(e, guid=f"footing{k:04d}", ifc_class="IfcFooting",
                                                 name=f"{e.name} footing", vertices=v, types=("IfcFooting",)))
        assert len(extra) >= 4
        return dataclasses.replace(plan, elements=plan.elements + tuple(extra))

    monkeypatch.setattr(pp, "read_ifc", with_footings)
    got = pp.run_progress(site["model"], site["plan"], out_dir=tmp_path / "b", overlays=0).report
    foot = [e for e in got["elements"] if e["guid"].startswith("footing")]
    assert foot and all(e["status"] == "not_observed" and e["visible_area_m2"] == 0 for e in foot), foot
    rest = {e["guid"]: e["status"] for e in got["elements"] if not e["guid"].startswith("footing")}
    assert rest == {e["guid"]: e["status"] for e in base["elements"]}
    shift = np.array(got["alignment"]["enu_from_plan"])[:3, 3] - np.array(base["alignment"]["enu_from_plan"])[:3, 3]
    assert np.abs(shift).max() < 0.3, shift
