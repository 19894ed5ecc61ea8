"""End to end on 8 real Lund photos (tests/fixtures/photos_small): reconstruct, outputs, add-photos, bad input."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import laspy
import numpy as np
import pycolmap
import pytest

from sitelens.cli import main
from sitelens.errors import InputError
from sitelens.reconstruct.extend import add_photos
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"
OPTS = SfmOptions(max_num_features=2500, max_image_size=640, seed=1)
FIRST = ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "09.jpg", "10.jpg"]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    root = tmp_path_factory.mktemp("lund")
    photos = root / "photos"
    photos.mkdir()
    for n in FIRST:
        shutil.copy(FIX / n, photos / n)
    (photos / "README.txt").write_text("site notes, not a photo")
    (photos / "broken.jpg").write_bytes((FIX / "11.jpg").read_bytes()[:4000])
    res = reconstruct(photos, root / "model", OPTS)
    return root, res


def test_registers_all_and_writes_outputs(model):
    root, res = model
    r = res.report
    m = root / "model"
    assert r["images_registered"] == 6 and r["images_total"] == 7
    assert r["points"] > 50 and 0 < r["mean_reprojection_error_px"] < 1.5 and r["mean_track_length"] >= 2
    assert [u["image"] for u in r["unregistered"]] == ["broken.jpg"]
    assert "readable" in r["unregistered"][0]["reason"]
    assert r["ignored_files"][0]["file"] == "README.txt"
    assert set(r["seconds_per_stage"]) >= {"extract", "match", "map", "georegister", "export"}
    g = r["georegistration"]
    assert g["method"] == "gps" and g["residual_median_m"] < 15          # phone GPS, ±10 m
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    assert rec.num_reg_images() == 6
    # upright phone photos come out upright in ENU (the camera's −y axis points up): GPS along a
    # street alone leaves the roll about it free, and once turned the model upside down
    ups = np.array([-rec.images[i].cam_from_world().rotation.matrix()[1] for i in rec.reg_image_ids()])
    assert ups[:, 2].min() > 0.9, ups[:, 2]
    assert g["fit"] in ("sim3_upright", "levelled_4dof")
    # the model is in ENU metres: camera centres lie within GPS error of their fixes, ~1.6 m apart per step
    cams = json.loads((m / "cameras.json").read_text())
    assert cams["frame"] == "enu" and len(cams["images"]) == 6
    c = np.array([e["center_m"] for e in sorted(cams["images"], key=lambda e: e["image"])])
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert 1.0 < np.median(step) < 12.0
    assert all((m / e["thumbnail"]).is_file() for e in cams["images"])
    # the LAS is georeferenced for GIS tools: Lund's UTM zone 33N in its header, and its points
    # are the PLY's ENU points, there to LAS's 1 mm resolution
    las = laspy.read(m / "points.las")
    assert len(las.points) == r["points"]
    assert las.header.parse_crs().to_epsg() == 32633 and r["las_crs"]["epsg"] == 32633
    from pyproj import Transformer
    from sitelens.geo.earth import EnuFrame
    o = json.loads((m / "georef.json").read_text())["origin"]
    assert o["lat_deg"] == pytest.approx(55.698, abs=0.01)
    lon, lat = Transformer.from_crs(32633, 4326, always_xy=True).transform(np.asarray(las.x), np.asarray(las.y))
    enu_las = EnuFrame(o["lat_deg"], o["lon_deg"], o["alt_m"]).to_enu(lat, lon, np.asarray(las.z))
    import open3d as o3d
    enu_ply = np.asarray(o3d.io.read_point_cloud(str(m / "points.ply")).points)
    assert np.abs(enu_las - enu_ply).max() < 2e-3
    assert np.abs(np.median(enu_ply, axis=0)).max() < 200                # near the site origin, metres


def test_add_photos_keeps_georeference(model):
    root, _ = model
    m = root / "model"
    before = {e["image"]: e["center_m"] for e in json.loads((m / "cameras.json").read_text())["images"]}
    import piexif
    nogps = root / "nogps"
    nogps.mkdir()
    ex = piexif.load(str(FIX / "12.jpg"))
    ex["GPS"] = {}
    piexif.insert(piexif.dump(ex), (FIX / "12.jpg").read_bytes(), str(nogps / "12.jpg"))
    res = add_photos(m, [FIX / "11.jpg", nogps / "12.jpg", root / "photos" / "README.txt"])
    r = res.report
    assert sorted(a["image"] for a in r["added"]) == ["11.jpg", "12.jpg"]
    assert {a["image"]: a["neighbours_by"] for a in r["added"]} == {"11.jpg": "gps", "12.jpg": "all_registered"}
    assert [a["reason"] for a in r["not_added"]][0].startswith("not an image")
    # new photos get the model's own SIFT settings, not the defaults
    assert r["extraction"] == {"max_num_features": OPTS.max_num_features, "max_image_size": OPTS.max_image_size,
                               "first_octave": OPTS.first_octave}
    after = {e["image"]: e["center_m"] for e in json.loads((m / "cameras.json").read_text())["images"]}
    assert len(after) == 8
    moved = max(np.linalg.norm(np.subtract(after[k], before[k])) for k in before)
    assert moved < 1e-6                                                  # old cameras held fixed
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_registered"] == 8 and rep["additions"][0]["added"] == ["11.jpg", "12.jpg"]
    las = laspy.read(m / "points.las")                                   # rewritten, still in UTM 33N
    assert len(las.points) == rep["points"] and las.header.parse_crs().to_epsg() == 32633
    # the new photo's GPS prior is in the model's ENU frame, like the others (metres, not degrees)
    db = pycolmap.Database.open(str(m / "database.db"))
    try:
        priors = [p for p in db.read_all_pose_priors() if p.has_position()]
        names = {i.image_id: i.name for i in db.read_all_images()}
    finally:
        db.close()
    assert {p.coordinate_system for p in priors} == {pycolmap.PosePriorCoordinateSystem.CARTESIAN}
    prior = {names[p.corr_data_id.id]: np.asarray(p.position) for p in priors}
    assert "11.jpg" in prior and np.linalg.norm(prior["11.jpg"][:2]) < 200       # near the site origin


def test_one_photo_is_an_error_and_leaves_model(model, tmp_path):
    root, _ = model
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(FIX / "05.jpg", one / "05.jpg")
    target = root / "model"
    before = (target / "report.json").read_text()
    with pytest.raises(InputError, match="at least 2"):
        reconstruct(one, target, OPTS)
    assert (target / "report.json").read_text() == before               # the good model stays
    assert not [p for p in target.parent.iterdir() if p.name.startswith(".model.tmp")]


def test_cli_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["reconstruct", str(tmp_path / "empty"), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "at least 2 readable photos" in err[0]
    assert main(["add-photos", str(tmp_path / "nomodel"), str(FIX / "05.jpg")]) == 2
    assert "not a sitelens model folder" in capsys.readouterr().err
    assert main(["add-photos", str(tmp_path / "nomodel"), str(FIX / "05.jpg"), "--neighbors", "0"]) == 2
    assert "--neighbors must be" in capsys.readouterr().err


def test_gps_degenerate_cases(model):
    from sitelens.reconstruct.georegister import register_to_gps

    root, _ = model
    rec = pycolmap.Reconstruction(str(root / "model" / "sparse"))
    names = [rec.images[i].name for i in rec.reg_image_ids()]
    same = register_to_gps(rec, {n: (55.7, 13.2, 30.0) for n in names})
    assert same.method == "none" and "coincide" in same.reason
    # one photo claims to be in another city: left out of the fit and listed
    cams = {e["image"]: e for e in json.loads((root / "model" / "cameras.json").read_text())["images"]}
    fixes = {n: (cams[n]["gps"]["lat_deg"], cams[n]["gps"]["lon_deg"], cams[n]["gps"]["alt_m"]) for n in names if n in cams and cams[n]["gps"]}
    odd = sorted(fixes)[0]
    fixes[odd] = (48.85, 2.35, 35.0)
    far = register_to_gps(rec, fixes)
    assert far.method == "gps" and odd in far.outliers and odd not in far.per_item_residual_m


def test_photo_of_another_place_is_listed_with_its_reason(model, tmp_path):
    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    berlin = Path(__file__).resolve().parents[1] / "fixtures" / "features" / "berlin_01_640.jpg"
    res = add_photos(m, [berlin])
    assert res.report["added"] == []
    [why] = res.report["not_added"]
    assert why["image"] == "berlin_01_640.jpg"
    assert why["reason"].startswith("no verified matches with any other photo (another place"), why
    rep = json.loads((m / "report.json").read_text())
    assert any(u["image"] == "berlin_01_640.jpg" for u in rep["unregistered"])
