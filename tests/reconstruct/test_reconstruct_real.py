"""End to end on 8 real Lund photos (tests/fixtures/photos_small): reconstruct, outputs, add-photos, bad input."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import laspy
import numpy as np
import pycolmap
import pytest

from sitelens.cli import main
from sitelens.errors import InputError
from testutil import add_photos   # one thread: the same model every run
from sitelens.reconstruct.georegister import EnuOrigin
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"
OPTS = SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1)   # one thread: the same model every run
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
    assert r["unregistered"][0]["reason"].startswith("corrupt JPEG (Premature end of JPEG file)")   # truncated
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


def _gcp_from_model(m: Path, path: Path, n: int = 5, dz: float = 0.0) -> Path:
    """gcp.json of the n longest tracks of a GPS model (ENU, heights shifted by dz m), observed
    where the model saw them."""
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    pts = sorted(rec.points3D.values(), key=lambda p: -p.track.length())[:n]
    doc = {"crs": "enu", "origin": json.loads((m / "georef.json").read_text())["origin"], "points": [
        {"name": f"G{k}", "enu_m": [float(p.xyz[0]), float(p.xyz[1]), float(p.xyz[2]) + dz],
         "observations": [{"image": rec.images[e.image_id].name,
                           "px": list(map(float, rec.images[e.image_id].points2D[e.point2D_idx].xy))}
                          for e in p.track.elements]} for k, p in enumerate(pts)]}
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("dz", [0.0, 60.0])
def test_gcp_run_keeps_the_photos_gps_in_mapping_and_checks_it(model, tmp_path, dz):
    """With control points the photos' GPS still holds the mapping together and still tells a
    mis-registered photo: every camera lands within phone-GPS error of its fix, as in the GPS
    run (with the GPS prior left out of a --gcp run, 05.jpg registered 33 m off, in front of
    10.jpg, and the control points, aligned afterwards, did not tell). The check is horizontal:
    survey heights 60 m off the GPS's (another vertical datum) flag no photo."""
    root, _ = model
    gcp = _gcp_from_model(root / "model", tmp_path / "gcp.json", dz=dz)
    doc = json.loads(gcp.read_text())          # and one point seen in one photo only: listed, not lost
    doc["points"].append(dict(doc["points"][0], name="ONE", observations=doc["points"][0]["observations"][:1]))
    gcp.write_text(json.dumps(doc))
    r = reconstruct(root / "photos", tmp_path / "g", dataclasses.replace(OPTS, seed=0, num_threads=1), gcp_path=gcp).report
    assert r["georegistration"]["method"] == "gcp" and r["gps_prior_in_ba"] is True
    assert r["georegistration"]["not_used"] == {"ONE": "seen in 1 registered photo (needs 2)"}
    cams = json.loads((tmp_path / "g" / "cameras.json").read_text())
    o = EnuOrigin(**cams["origin"])
    off = {e["image"]: float(np.linalg.norm(np.subtract(e["center_m"], o.to_enu(
        [[e["gps"]["lat_deg"], e["gps"]["lon_deg"], e["gps"]["alt_m"]]])[0])[:2])) for e in cams["images"]}
    assert len(off) == 6 and max(off.values()) < 10.0, off


def test_odm_gcp_list_in_a_national_grid_gives_a_las_in_that_grid(model, tmp_path):
    """Control points surveyed in SWEREF 99 TM (EPSG:3006, Sweden's grid) as ODM's gcp_list.txt:
    the model is aligned to them and its LAS comes out in SWEREF 99 TM, as ODM writes its
    outputs in the GCPs' CRS; its points are the PLY's ENU points there (to a few mm)."""
    from pyproj import Transformer

    from sitelens.geo.earth import EnuFrame

    root, _ = model
    doc = json.loads(_gcp_from_model(root / "model", tmp_path / "gcp.json").read_text())
    o = doc["origin"]
    frame = EnuFrame(o["lat_deg"], o["lon_deg"], o["alt_m"])
    to_grid = Transformer.from_crs(4326, 3006, always_xy=True)
    lines = ["EPSG:3006"]
    for p in doc["points"]:
        lat, lon, h = (float(v[0]) for v in frame.to_geodetic(np.array(p["enu_m"])))
        e, n = to_grid.transform(lon, lat)
        lines += [f"{e:.4f} {n:.4f} {h:.4f} {ob['px'][0] - 0.5:.3f} {ob['px'][1] - 0.5:.3f} {ob['image']} {p['name']}"
                  for ob in p["observations"]]
    txt = tmp_path / "gcp_list.txt"
    txt.write_text("\n".join(lines) + "\n")
    r = reconstruct(root / "photos", tmp_path / "g", OPTS, gcp_path=txt).report
    g = r["georegistration"]
    assert g["method"] == "gcp" and g["gcp_crs"] == "SWEREF99 TM" and g["residual_median_m"] < 0.05
    assert r["las_crs"]["epsg"] == 3006
    las = laspy.read(tmp_path / "g" / "points.las")
    # WKT1 (LAS 1.4's) names the grid by its EPSG code; its axes are LAS's x easting, y northing
    # (EPSG:3006 itself is northing first, so pyproj matches it only loosely)
    crs = las.header.parse_crs()
    assert crs.name == "SWEREF99 TM" and crs.to_epsg(min_confidence=20) == 3006
    assert [a.direction for a in crs.axis_info] == ["east", "north"]
    cams = json.loads((tmp_path / "g" / "cameras.json").read_text())
    lon, lat = Transformer.from_crs(3006, 4326, always_xy=True).transform(np.asarray(las.x), np.asarray(las.y))
    o2 = cams["origin"]
    enu_las = EnuFrame(o2["lat_deg"], o2["lon_deg"], o2["alt_m"]).to_enu(lat, lon, np.asarray(las.z))
    import open3d as o3d
    enu_ply = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "g" / "points.ply")).points)
    assert np.abs(enu_las - enu_ply).max() < 3e-3


def _with_gps(src: Path, dst: Path, lat: float, lon: float) -> Path:
    import piexif

    ex = piexif.load(str(src))
    ex["GPS"][piexif.GPSIFD.GPSLatitude] = ((int(lat), 1), (int(lat % 1 * 60), 1), (0, 1))
    ex["GPS"][piexif.GPSIFD.GPSLatitudeRef] = b"N"
    ex["GPS"][piexif.GPSIFD.GPSLongitude] = ((int(lon), 1), (int(lon % 1 * 60), 1), (0, 1))
    ex["GPS"][piexif.GPSIFD.GPSLongitudeRef] = b"E"
    piexif.insert(piexif.dump(ex), src.read_bytes(), str(dst))
    return dst


def test_add_photos_leaves_a_photo_of_another_place_out_everywhere(model, tmp_path):
    """A new photo whose GPS is in Paris is reported not added, and it is not in the model
    either (it was matched with the other new photos and registered behind the report's back)."""
    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    paris = _with_gps(FIX / "12.jpg", tmp_path / "12_paris.jpg", 48.8566, 2.3522)
    r = add_photos(m, [FIX / "11.jpg", paris]).report
    assert [a["image"] for a in r["added"]] == ["11.jpg"]
    assert [(a["image"], "5 km" in a["reason"]) for a in r["not_added"]] == [("12_paris.jpg", True)]
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    assert sorted(rec.images[i].name for i in rec.reg_image_ids()) == sorted(FIRST + ["11.jpg"])
    cams = json.loads((m / "cameras.json").read_text())
    assert "12_paris.jpg" not in {e["image"] for e in cams["images"]}
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_registered"] == 7 and [u["image"] for u in rep["unregistered"]] == ["broken.jpg", "12_paris.jpg"]


def test_add_photos_without_exif_refines_only_the_new_cameras_focal(model, tmp_path):
    """Photos with no EXIF get a camera of their own with a guessed focal (1.2 × the larger
    side): it is refined while they are added, and the model's own cameras stay as they were.
    (With the guess held fixed, 12.jpg was not added and 11.jpg landed 3.7 m off.)"""
    import piexif

    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    before = {c: np.asarray(cam.params).copy() for c, cam in pycolmap.Reconstruction(str(m / "sparse")).cameras.items()}
    bare = []
    for n in ("11.jpg", "12.jpg"):
        piexif.remove(str(FIX / n), str(tmp_path / n.replace(".jpg", "_noexif.jpg")))
        bare.append(tmp_path / n.replace(".jpg", "_noexif.jpg"))
    r = add_photos(m, bare).report
    assert sorted(a["image"] for a in r["added"]) == ["11_noexif.jpg", "12_noexif.jpg"], r["not_added"]
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    for c, p in before.items():
        assert np.array_equal(np.asarray(rec.cameras[c].params), p)          # held, focal and distortion
    new = {rec.images[i].camera_id for i in rec.reg_image_ids() if "noexif" in rec.images[i].name}
    assert not new & set(before)
    exif_f = before[rec.images[next(i for i in rec.reg_image_ids() if rec.images[i].name == "10.jpg")].camera_id][0]
    for c in new:
        f = rec.cameras[c].params[0]
        assert abs(f - exif_f) / exif_f < 0.1, (f, exif_f)                 # the guess was 23 % too long


def test_add_photos_without_gps_finds_neighbours_by_retrieval(model, tmp_path):
    """New photos without GPS into a model too big to match whole (--neighbors 1: 6 photos > 3):
    retrieval must rank the photos they overlap first. With the earlier 128-word tf-idf on each
    photo's first (finest-scale) features, both ranked 06.jpg first and neither was added."""
    import piexif

    from sitelens.reconstruct.extend import retrieval_neighbours

    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    bare = []
    for n in ("11.jpg", "12.jpg"):
        ex = piexif.load(str(FIX / n))
        ex["GPS"] = {}
        piexif.insert(piexif.dump(ex), (FIX / n).read_bytes(), str(tmp_path / n))
        bare.append(tmp_path / n)
    r = add_photos(m, bare, neighbors=1, new_neighbors=1).report
    assert {a["image"]: a["neighbours_by"] for a in r["added"]} == {"11.jpg": "retrieval", "12.jpg": "retrieval"}, r["not_added"]
    db = pycolmap.Database.open(str(m / "database.db"))
    ids = {i.name: i.image_id for i in db.read_all_images()}
    db.close()
    old = [ids[n] for n in FIRST]
    nb = retrieval_neighbours(m / "database.db", [ids["11.jpg"], ids["12.jpg"]], old, 2)
    name = {v: k for k, v in ids.items()}
    for q in ("11.jpg", "12.jpg"):                            # the street is walked in order: 10 nearest
        first, second = (name[i] for i in nb[ids[q]])
        assert first == "10.jpg" and second in ("08.jpg", "09.jpg"), (q, first, second)
    # fewer photos than asked for: what there is
    assert retrieval_neighbours(m / "database.db", [ids["11.jpg"]], old[:1], 3) == {ids["11.jpg"]: old[:1]}


def test_add_photos_gives_another_device_a_camera_of_its_own(model, tmp_path):
    """A photo of the same size from another make/model (or the same phone at another EXIF focal)
    is not forced onto the model's camera, whose calibration add-photos holds fixed; one from the
    model's own phone is."""
    import piexif

    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    old_cams = set(pycolmap.Reconstruction(str(m / "sparse")).cameras)
    ex = piexif.load(str(FIX / "11.jpg"))
    ex["0th"][piexif.ImageIFD.Make] = b"OtherMaker"
    ex["0th"][piexif.ImageIFD.Model] = b"Cam 2"
    piexif.insert(piexif.dump(ex), (FIX / "11.jpg").read_bytes(), str(tmp_path / "other_11.jpg"))
    r = add_photos(m, [tmp_path / "other_11.jpg", FIX / "12.jpg"]).report
    assert sorted(a["image"] for a in r["added"]) == ["12.jpg", "other_11.jpg"], r["not_added"]
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    cam = {rec.images[i].name: rec.images[i].camera_id for i in rec.reg_image_ids()}
    assert cam["12.jpg"] in old_cams and cam["other_11.jpg"] not in old_cams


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
    total = json.loads((m / "report.json").read_text())["images_total"]
    heic = nogps / "IMG_0001.HEIC"          # a photo sitelens cannot read: counted and listed, not skipped
    heic.write_bytes(b"\x00" * 16)
    (nogps / "12.HEIC").write_bytes(b"\x00" * 16)      # an export's HEIC beside its JPEG: skipped, as reconstruct does
    res = add_photos(m, [FIX / "11.jpg", nogps / "12.jpg", root / "photos" / "README.txt", heic, heic,
                         nogps / "12.HEIC"])
    r = res.report
    assert sorted(a["image"] for a in r["added"]) == ["11.jpg", "12.jpg"]
    assert {a["image"]: a["neighbours_by"] for a in r["added"]} == {"11.jpg": "gps", "12.jpg": "all_registered"}
    assert [a["reason"] for a in r["not_added"]][0].startswith("not an image")
    assert [a.get("skipped") for a in r["not_added"]] == [True, None, True, True]    # the HEIC's second time skipped
    assert r["not_added"][3]["reason"] == "an HEIC photo (.HEIC), beside a photo of its name that is read"
    assert r["not_added"][1]["reason"].startswith("an HEIC photo (.HEIC), which sitelens does not read")
    # new photos get the model's own SIFT settings, not the defaults
    assert r["extraction"] == {"max_num_features": OPTS.max_num_features, "max_image_size": OPTS.max_image_size,
                               "first_octave": OPTS.first_octave}
    after = {e["image"]: e["center_m"] for e in json.loads((m / "cameras.json").read_text())["images"]}
    assert len(after) == 8
    moved = max(np.linalg.norm(np.subtract(after[k], before[k])) for k in before)
    assert moved < 1e-6                                                  # old cameras held fixed
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_registered"] == 8 and rep["additions"][0]["added"] == ["11.jpg", "12.jpg"]
    assert rep["images_total"] == total + 3 and rep["unregistered"][-1]["file"] == str(heic.absolute())
    assert set(rep["additions"][0]["seconds_per_stage"]) == {"copy", "extract", "match", "map", "export"}
    # the viewer's "GPS residual": each camera's distance from its fix, the new photo's too
    doc = json.loads((m / "cameras.json").read_text())
    res = {e["image"]: e["gps_residual_m"] for e in doc["images"]}
    assert doc["gps_residual"] == "3d" and res["12.jpg"] is None              # its GPS taken out
    assert 0 < res["11.jpg"] < 50 and res["11.jpg"] == pytest.approx(
        next(a["gps_residual_m"] for a in r["added"] if a["image"] == "11.jpg"))
    fit = rep["georegistration"]["per_item_residual_m"]
    assert all(res[n] == pytest.approx(fit[n], abs=1e-6) for n in before)      # the fit's, for the old ones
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
    for flag, value in (("--max-image-size", "50"), ("--max-features", "0"), ("--threads", "-7"),
                        ("--gps-threshold-m", "0"), ("--gps-threshold-m", "nan"),
                        # past COLMAP's 32-bit ints: pycolmap's TypeError, or a disk check of petabytes
                        ("--max-image-size", "999999999999"), ("--max-features", "99999999999"),
                        ("--threads", "99999999999")):
        assert main(["reconstruct", str(FIX), "--out", str(tmp_path / "m"), flag, value]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"sitelens: error: {flag}: "), err
    assert not (tmp_path / "m").exists()


def test_cli_reads_photos_at_the_size_asked(model, tmp_path, capsys):
    root, _ = model
    out = tmp_path / "m"
    assert main(["reconstruct", str(root / "photos"), "--out", str(out), "--max-image-size", "640",
                 "--max-features", "2500", "--threads", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["extraction"]["max_image_size"] == 640 and rep["images_registered"] == len(FIRST)
    assert json.loads((out / "report.json").read_text())["extraction"]["max_image_size"] == 640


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


def test_sequential_pairs_follow_quadratic_overlap():
    from sitelens.reconstruct.sfm import sequential_pairs

    names = [f"{k}.jpg" for k in range(10)]
    pairs = sequential_pairs(names, 2)
    assert pairs[:3] == [("0.jpg", "1.jpg"), ("0.jpg", "2.jpg"), ("1.jpg", "2.jpg")]   # 1, 2 and 2^0, 2^1
    assert len(pairs) == 9 + 8 and len(set(pairs)) == len(pairs)
    assert len(sequential_pairs(names, 4)) == len({(a, b) for a, b in sequential_pairs(names, 4)})
    assert ("0.jpg", "8.jpg") in sequential_pairs(names, 4)                               # 2^3 further on


def test_a_photo_whose_gps_only_colmap_reads_holds_no_prior(tmp_path):
    """05.jpg's latitude has a zero denominator: sitelens drops the fix, COLMAP reads one; its
    pose prior must not stay WGS84 beside the others' ENU ones (the mapper refused mixed
    coordinate systems with a traceback)."""
    import piexif
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        shutil.copy(FIX / n, photos / n)
    e = piexif.load(str(photos / "05.jpg"))
    e["GPS"][piexif.GPSIFD.GPSLatitude] = ((55, 0), (41, 1), (5390, 100))
    piexif.insert(piexif.dump(e), str(photos / "05.jpg"))
    rep = reconstruct(photos, tmp_path / "model", OPTS).report
    assert "05.jpg" in rep["photos_without_gps"]
    assert rep["images_registered"] >= 5 and rep["georegistration"]["method"] == "gps"


def test_a_photo_whose_gps_only_sitelens_reads_gets_a_prior(tmp_path):
    """Priors follow sitelens' reading of the GPS: where COLMAP wrote none (here all are
    cleared, as for a tag only sitelens parses), each photo with a fix gets an ENU prior of its
    own, at its fix, with its σ's; a photo without a fix gets none."""
    import piexif

    from sitelens.reconstruct import sfm

    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST[:3]:
        shutil.copy(FIX / n, photos / n)
    e = piexif.load(str(photos / "07.jpg"))
    e["GPS"] = {}
    piexif.insert(piexif.dump(e), str(photos / "07.jpg"))
    scan = sfm.scan_photos(photos)
    db_path = tmp_path / "database.db"
    sfm.extract(db_path, photos, scan, list(scan.names), dataclasses.replace(OPTS, max_num_features=200))
    db = pycolmap.Database.open(str(db_path))
    db.clear_pose_priors()
    db.close()
    origin = sfm.set_priors(db_path, scan, list(scan.names))
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {i.image_id: i.name for i in db.read_all_images()}
        priors = {names[p.corr_data_id.id]: p for p in db.read_all_pose_priors()}
    finally:
        db.close()
    assert sorted(priors) == ["05.jpg", "06.jpg"]
    for n, p in priors.items():
        m = scan.meta(n)
        assert p.coordinate_system == pycolmap.PosePriorCoordinateSystem.CARTESIAN
        assert np.allclose(p.position, origin.to_enu([[m.lat_deg, m.lon_deg, m.alt_m]])[0], atol=1e-6)
        assert np.allclose(np.diag(p.position_covariance), np.square(np.repeat(sfm.gps_sigmas_m(m), [2, 1])))


def test_new_photos_of_two_cameras_get_priors_in_one_frame_in_a_model_without_gps(tmp_path):
    """A model whose photos carry no GPS has no prior origin: new photos of two cameras (two
    extraction groups) used to get an origin each, every group's priors around its own median.
    Now they share one (kept in report.json for the next additions), so the priors lie as far
    apart as the photos' fixes."""
    import piexif
    from PIL import Image

    from sitelens.reconstruct.georegister import EnuOrigin

    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        e = piexif.load(str(FIX / n))
        e["GPS"] = {}
        piexif.insert(piexif.dump(e), (FIX / n).read_bytes(), str(photos / n))
    model = tmp_path / "model"
    reconstruct(photos, model, OPTS)
    new = tmp_path / "new"
    new.mkdir()
    shutil.copy(FIX / "11.jpg", new / "11.jpg")
    with Image.open(FIX / "12.jpg") as im:                 # another size: another camera
        im.resize((600, 450)).save(new / "12.jpg", quality=95, exif=im.info["exif"])
    add_photos(model, [new / "11.jpg", new / "12.jpg"])
    db = pycolmap.Database.open(str(model / "database.db"))
    try:
        names = {i.image_id: i.name for i in db.read_all_images()}
        prior = {names[p.corr_data_id.id]: np.asarray(p.position) for p in db.read_all_pose_priors() if p.has_position()}
    finally:
        db.close()
    assert sorted(prior) == ["11.jpg", "12.jpg"]
    from sitelens.io.exif import read_photo_meta
    fix = {n: (lambda m: [m.lat_deg, m.lon_deg, m.alt_m])(read_photo_meta(new / n)) for n in prior}
    enu = EnuOrigin(*fix["11.jpg"]).to_enu(np.array([fix["11.jpg"], fix["12.jpg"]]))
    apart = float(np.linalg.norm(enu[1] - enu[0]))
    assert apart > 1.0 and np.linalg.norm(prior["11.jpg"] - prior["12.jpg"]) == pytest.approx(apart, abs=0.01)
    origin = EnuOrigin(**json.loads((model / "report.json").read_text())["pose_prior_origin"])
    for n in prior:
        assert np.allclose(prior[n], origin.to_enu([fix[n]])[0], atol=1e-6)


def test_cli_add_photos_exit_code_says_whether_any_was_added(model, tmp_path, capsys):
    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    berlin = Path(__file__).resolve().parents[1] / "fixtures" / "features" / "berlin_01_640.jpg"
    assert main(["add-photos", str(m), str(berlin), str(FIX)]) == 1          # nothing added: not a success
    out = capsys.readouterr().out
    assert f"not added: {FIX}: a folder, not a photo" in out
    assert f"not added: {berlin}: no verified matches" in out                # the file as given


@pytest.mark.parametrize("content", [b"garbage, not SQLite", b""])
def test_add_photos_to_a_model_with_a_broken_database_names_it(model, tmp_path, content):
    from sitelens.errors import FormatError

    root, _ = model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    (m / "database.db").write_bytes(content)
    with pytest.raises(FormatError, match=r"database\.db: (not a COLMAP database|holds 0 of the model's)"):
        add_photos(m, [FIX / "11.jpg"])
    assert (m / "database.db").read_bytes() == content and not list(tmp_path.glob(".model.*"))


def test_one_blank_photo_without_exif_does_not_free_every_focal(tmp_path):
    """Focal refinement is all cameras or none in COLMAP: one featureless photo without EXIF
    among photos with it keeps its guess, and the set still registers (it failed whole)."""
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        shutil.copy(FIX / n, photos / n)
    Image.new("RGB", (640, 480), (128, 128, 128)).save(photos / "blank photo.jpg")
    rep = reconstruct(photos, tmp_path / "model", OPTS).report
    assert rep["refine_focal"] is False and rep["images_registered"] >= 5
    # listed under its model name, and its file (a space in it: the model name is another)
    assert any(u["image"] == "blank_photo.jpg" and u["file"] == "blank photo.jpg"
               and "too few SIFT features" in u["reason"] for u in rep["unregistered"])


def test_copies_of_a_photo_under_other_names_are_one_photo(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        shutil.copy(FIX / n, photos / n)
    shutil.copy(FIX / "07.jpg", photos / "IMG_0007 copy.jpg")
    from sitelens.reconstruct.sfm import file_sha1, scan_photos

    scan = scan_photos(photos)
    assert "IMG_0007 copy.jpg" not in scan.files
    assert dict(scan.ignored)["IMG_0007 copy.jpg"] == "a copy of 07.jpg (the same bytes)"
    # add-photos: a copy of a registered photo, and one photo given twice under two names
    m = tmp_path / "model"
    res = reconstruct(photos, m, SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1))
    assert res.report["images_total"] == len(FIRST) and "07.jpg" in res.report["photo_sha1"]
    shutil.copy(FIX / "11.jpg", tmp_path / "a.jpg")
    shutil.copy(FIX / "11.jpg", tmp_path / "b.jpg")
    r = add_photos(m, [photos / "IMG_0007 copy.jpg", tmp_path / "a.jpg", tmp_path / "b.jpg"]).report
    why = {Path(a["image"]).name: a["reason"] for a in r["not_added"]}
    assert why["IMG_0007 copy.jpg"] == "already in the model as 07.jpg"
    assert why["b.jpg"] == f"given twice (also as {tmp_path / 'a.jpg'})" and [a["image"] for a in r["added"]] == ["a.jpg"]
    sha1 = json.loads((m / "report.json").read_text())["photo_sha1"]
    assert sha1["a.jpg"] == file_sha1(FIX / "11.jpg") and sha1["07.jpg"] == res.report["photo_sha1"]["07.jpg"]


def _stored_sideways(src: Path, dst: Path) -> Path:
    """src as a phone stores a portrait photo: pixels turned 90° anticlockwise, EXIF Orientation 6
    (turn them 90° clockwise to show), the rest of its EXIF kept."""
    import piexif
    from PIL import Image
    ex = piexif.load(str(src))
    ex["0th"][piexif.ImageIFD.Orientation] = 6
    ex["1st"], ex["thumbnail"] = {}, None
    with Image.open(src) as im:
        im.transpose(Image.Transpose.ROTATE_90).save(dst, quality=95, exif=piexif.dump(ex))
    return dst


def test_portrait_photos_stored_sideways_are_levelled_as_shown(model):
    """COLMAP does not apply EXIF Orientation: a photo stored sideways (6) has a camera frame
    rolled 90° from the photo as shown, whose up is then the camera's −x axis, not −y. The same
    model with every camera so rolled must be geo-registered as the upright one is."""
    from scipy.spatial.transform import Rotation

    from sitelens.io.exif import read_photo_meta, visual_up_camera
    from sitelens.reconstruct.georegister import register_to_gps
    root, _ = model
    rec = pycolmap.Reconstruction(str(root / "model" / "sparse"))
    metas = {n: read_photo_meta(FIX / n) for n in FIRST}
    fixes = {n: (m.lat_deg, m.lon_deg, m.alt_m) for n, m in metas.items()}
    upright = register_to_gps(rec, fixes)
    roll = Rotation.from_euler("z", -90, degrees=True).as_matrix()       # stored from shown, for 6
    for i in rec.reg_image_ids():
        cw = rec.images[i].cam_from_world()
        rec.frames[rec.images[i].frame_id].rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(roll @ cw.rotation.matrix()), roll @ np.asarray(cw.translation))
    turned = register_to_gps(rec, fixes, orientations={n: 6 for n in FIRST})
    assert turned.alignment.method == upright.alignment.method
    assert np.allclose(turned.alignment.enu_from_model, upright.alignment.enu_from_model, atol=1e-6)

    def shown_up_z(geo) -> np.ndarray:      # each photo's top as shown, after the alignment, ENU z
        R = geo.alignment.enu_from_model[:3, :3] / geo.alignment.scale
        return np.array([(R @ rec.images[i].cam_from_world().rotation.matrix().T @ visual_up_camera(6))[2]
                         for i in rec.reg_image_ids()])
    assert shown_up_z(turned).min() > 0.9
    assert shown_up_z(register_to_gps(rec, fixes)).min() < 0.5               # read as stored upright


def test_a_photo_stored_sideways_gets_a_thumbnail_as_shown(model, tmp_path):
    from PIL import Image

    from sitelens.io.exif import read_photo_meta
    from sitelens.reconstruct.export import camera_entries
    root, _ = model
    rec = pycolmap.Reconstruction(str(root / "model" / "sparse"))
    meta = read_photo_meta(_stored_sideways(FIX / "05.jpg", tmp_path / "05.jpg"))
    assert meta.orientation == 6 and (meta.width, meta.height) == (480, 640)
    e = next(e for e in camera_entries(rec, {"05.jpg": meta}, frame="enu", thumbs_dir=tmp_path / "thumbs",
                                       model_dir=tmp_path) if e["image"] == "05.jpg")
    assert e["exif_orientation"] == 6 and e["thumbnail"] != e["thumbnail_shown"]
    with Image.open(tmp_path / e["thumbnail"]) as t, Image.open(tmp_path / e["thumbnail_shown"]) as ts, \
            Image.open(FIX / "05.jpg") as orig:
        assert t.size == (192, 256) and ts.size == (256, 192)     # the stored pixels (frustum), as shown
        want = np.asarray(orig.convert("L").resize(ts.size), float)
        assert np.corrcoef(np.asarray(ts.convert("L"), float).ravel(), want.ravel())[0, 1] > 0.95
    plain = next(e for e in camera_entries(rec, {"06.jpg": read_photo_meta(FIX / "06.jpg")}, frame="enu",
                                           thumbs_dir=tmp_path / "thumbs", model_dir=tmp_path) if e["image"] == "06.jpg")
    assert plain["exif_orientation"] == 1 and plain["thumbnail_shown"] == plain["thumbnail"]


def test_thumbnail_file_names_of_photos_in_folders_do_not_collide():
    from sitelens.reconstruct.export import flat_file_name
    names = ["day1/IMG_1.JPG", "day2/IMG_1.JPG", "day1__IMG_1.JPG", "day1/IMG_1.png", "IMG_1.JPG", "a b/c#?.jpg"]
    files = [flat_file_name(n) for n in names]
    assert len(set(files)) == len(names)
    assert all(f.endswith(".jpg") and "/" not in f for f in files)
    assert files[0].startswith("IMG_1-") and flat_file_name(names[0]) == files[0]      # readable, stable
    import re
    assert re.fullmatch(r"[A-Za-z0-9._-]+", files[-1])                              # nothing to URL-encode


def test_control_points_judge_upside_down_by_the_photos_top_as_shown(model):
    """A camera mounted upside down (EXIF Orientation 3) has its top along +y: read as −y, a
    correct control-point fit was refused as turning the model over."""
    from scipy.spatial.transform import Rotation

    from sitelens.reconstruct.gcp import upside_down
    root, _ = model
    rec = pycolmap.Reconstruction(str(root / "model" / "sparse"))      # in ENU: the identity is right
    assert not upside_down(rec, np.eye(3))
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()   # stored from shown, for 3
    for i in rec.reg_image_ids():
        cw = rec.images[i].cam_from_world()
        rec.frames[rec.images[i].frame_id].rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(flip @ cw.rotation.matrix()), flip @ np.asarray(cw.translation))
    assert upside_down(rec, np.eye(3))
    assert not upside_down(rec, np.eye(3), {rec.images[i].name: 3 for i in rec.reg_image_ids()})


def test_a_street_walked_along_is_mapped_from_a_forward_moving_pair(tmp_path):
    """Photos taken walking along a street, looking ahead, offer only initial pairs that COLMAP's
    forward-motion limit (0.95) turns away: with this seed the first model held 2 of 8 photos
    and relaxing the initial pair's angle did not help. A poor first model is mapped again with
    forward-moving pairs allowed."""
    opts = SfmOptions(max_num_features=2500, max_image_size=640, seed=3, num_threads=1)
    r = reconstruct(FIX, tmp_path / "m", opts).report
    assert r["images_registered"] == 8, r["mapping_attempts"]
    first, second = r["mapping_attempts"][:2]
    assert first["init_max_forward_motion"] == pytest.approx(0.95) and first["images_registered"] < 4
    assert second["init_max_forward_motion"] == 1.0 and second["images_registered"] == 8


def test_a_gps_fix_without_altitude_holds_its_photo_horizontally_only(model):
    """A fix with latitude and longitude but no altitude says nothing of its height. It used to
    be given the median altitude of the others, which on this climbing street (40 → 36 m) tilted
    the fit by 6.2° (05.jpg alone without altitude) and 7.6° (08–10). Its height now comes from
    the fit, which is then refitted until the heights settle: 1.2° and 3.5° from the fit with
    every altitude."""
    from sitelens.io.exif import read_photo_meta
    from sitelens.reconstruct.georegister import register_to_gps
    root, _ = model
    rec = pycolmap.Reconstruction(str(root / "model" / "sparse"))
    fixes = {n: (m.lat_deg, m.lon_deg, m.alt_m) for n in FIRST for m in [read_photo_meta(FIX / n)]}
    full = register_to_gps(rec, fixes)
    R0 = full.alignment.enu_from_model[:3, :3] / full.alignment.scale
    for drop, most_deg in ((["05.jpg"], 2.5), (["08.jpg", "09.jpg", "10.jpg"], 4.5)):
        g = register_to_gps(rec, {n: (la, lo, None if n in drop else al) for n, (la, lo, al) in fixes.items()})
        R = g.alignment.enu_from_model[:3, :3] / g.alignment.scale
        assert np.degrees(np.arccos(np.clip((np.trace(R0.T @ R) - 1) / 2, -1, 1))) < most_deg, drop
        assert g.alignment.notes[-1] == f"{len(drop)} GPS fixes without altitude: held horizontally only"
        c = {rec.images[i].name: g.alignment.apply(rec.images[i].projection_center()[None])[0] for i in rec.reg_image_ids()}
        for n in drop:                       # no vertical residual: the fix's height is the camera's
            assert abs(g.fixes_enu[n][2] - c[n][2]) < 0.05
    none = register_to_gps(rec, {n: (la, lo, None) for n, (la, lo, _) in fixes.items()})
    assert none.alignment.notes[-1].startswith("no GPS fix has an altitude: heights are relative")


def test_photos_without_any_gps_altitude_give_a_las_of_relative_heights(tmp_path):
    import piexif

    from sitelens.reconstruct.export import RELATIVE_HEIGHT
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        ex = piexif.load(str(FIX / n))
        for tag in (piexif.GPSIFD.GPSAltitude, piexif.GPSIFD.GPSAltitudeRef):
            ex["GPS"].pop(tag, None)
        piexif.insert(piexif.dump(ex), (FIX / n).read_bytes(), str(photos / n))
    r = reconstruct(photos, tmp_path / "m", OPTS).report
    assert r["georegistration"]["method"] == "gps" and r["las_crs"]["z"] == RELATIVE_HEIGHT
    assert r["georegistration"]["notes"][-1].startswith("no GPS fix has an altitude")


def test_a_folded_model_is_mapped_again_with_focals_refined(tmp_path, monkeypatch):
    """When most photos come out upside down after the GPS fit (a folded model:
    8 Lund photos, half zoomed, mapped so with their focals held), the photos are mapped again
    with the focals refined and that model is kept when it is not folded. The fold is simulated
    here on the first fit (mapping itself is not repeatable enough to fold on cue)."""
    from sitelens.reconstruct import georegister
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        shutil.copy(FIX / n, photos / n)
    real, calls = georegister.upside_down_photos, []

    def first_folded(*a, **k):
        calls.append(1)
        return (5, 6) if len(calls) == 1 else real(*a, **k)
    monkeypatch.setattr(georegister, "upside_down_photos", first_folded)
    r = reconstruct(photos, tmp_path / "m", OPTS).report
    assert len(calls) == 2 and r["refine_focal"] is True
    assert [a.get("refine_focal", False) for a in r["mapping_attempts"]][-1] is True
    assert not any("come out upside down" in n for n in r["georegistration"]["notes"])
    assert r["images_registered"] == 6


def test_a_camera_of_the_same_device_wins_over_one_only_alike():
    """_camera_for: the camera known to be of the photo's device is taken even where another,
    whose photos can no longer be read, would pass the size-and-focal rule first."""
    from types import SimpleNamespace

    from sitelens.io.exif import read_photo_meta
    from sitelens.reconstruct.extend import _camera_for
    from sitelens.reconstruct.sfm import device_key
    meta = read_photo_meta(FIX / "11.jpg")
    cam = lambda i: SimpleNamespace(camera_id=i, width=meta.width, height=meta.height, has_prior_focal_length=True,
                                    params=[meta.focal_px * 1.05, 320, 240, 0])
    db = SimpleNamespace(read_all_cameras=lambda: [cam(1), cam(2)])
    assert _camera_for(meta, db, {1: None, 2: device_key(meta)}) == 2
    assert _camera_for(meta, db, {1: None, 2: ("Other", "cam", 640, 480, 500.0, "exif_35mm")}) == 1
    assert _camera_for(meta, db, {1: ("Other", "cam", 640, 480, 500.0, "exif_35mm")} | {2: ("x",)}) is None


def test_photos_a_model_leaves_out_though_strongly_linked_are_named(model):
    """``sfm.strongly_linked_out``: the photos the model does not hold that share at least so many
    verified matches with one it holds."""
    from sitelens.reconstruct import sfm
    root, _ = model
    rec = pycolmap.Reconstruction(str(root / "model" / "sparse"))
    by_name = {rec.images[i].name: i for i in rec.reg_image_ids()}
    assert sfm.strongly_linked_out(root / "model" / "database.db", rec, 100) == []
    rec.deregister_frame(rec.images[by_name["07.jpg"]].frame_id)
    assert sfm.strongly_linked_out(root / "model" / "database.db", rec, 100) == ["07.jpg"]
    assert sfm.strongly_linked_out(root / "model" / "database.db", rec, 100_000) == []


def test_a_model_that_leaves_out_a_strongly_linked_photo_is_mapped_again(tmp_path, monkeypatch):
    """Full-size Lund 01–08 first mapped to 5/8 at 1.01 px, leaving out 04.jpg with 665 verified
    matches to 05.jpg; over half registered, so it was kept. Mapped again from a forward-moving
    pair: 8/8 at 0.64 px. Here the first model is made to leave out a photo strongly linked to it."""
    from sitelens.reconstruct import pipeline
    real_map = pipeline.sfm.map_incremental
    calls = []

    def poor_first_start(db, image_dir, out, mopts, **kw):
        recs = real_map(db, image_dir, out, mopts, **kw)
        if recs and not calls:            # the first model holding 07.jpg leaves it out instead
            rec = max(recs.values(), key=lambda r: r.num_reg_images())
            by_name = {rec.images[i].name: i for i in rec.reg_image_ids()}
            if "07.jpg" in by_name:
                rec.deregister_frame(rec.images[by_name["07.jpg"]].frame_id)
                calls.append(1)
        return recs
    monkeypatch.setattr(pipeline.sfm, "map_incremental", poor_first_start)
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST:
        shutil.copy(FIX / n, photos / n)
    r = reconstruct(photos, tmp_path / "m", OPTS).report
    got = [a["images_registered"] for a in r["mapping_attempts"]]
    assert calls and len(FIRST) - 1 in got, got                # the poor start was made
    assert got.index(len(FIRST)) > got.index(len(FIRST) - 1), got   # and mapped again
    assert r["images_registered"] == len(FIRST) and r["unregistered"] == []
