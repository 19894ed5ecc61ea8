"""add-photos against the model it is given: a frame its photos' GPS disagrees with, the model's
camera model, heights without a datum, names that are not UTF-8, a hand-edited model folder;
and georegistration of fixes without any altitude."""
from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np
import piexif
import pycolmap
import pytest
from PIL import Image

from sitelens.cli import main
from sitelens.io.exif import read_photo_meta
from sitelens.reconstruct.export import RELATIVE_HEIGHT
from sitelens.reconstruct.extend import extraction_options
from sitelens.reconstruct.georegister import register_to_gps
from sitelens.reconstruct.pipeline import reconstruct
from testutil import FIRST6, PHOTOS_SMALL as FIX, add_photos, copy_model, one_model_opts, photos_folder


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("s15")
    reconstruct(photos_folder(root / "photos", FIRST6, FIX), root / "model", one_model_opts())
    return root / "model"


@pytest.fixture(scope="module")
def no_altitude(tmp_path_factory) -> Path:
    """A model of the six photos with their GPS altitude taken out: heights relative, origin at 0 m."""
    root = tmp_path_factory.mktemp("s15noalt")
    photos = root / "photos"
    photos.mkdir()
    for n in FIRST6:
        ex = piexif.load(str(FIX / n))
        for tag in (piexif.GPSIFD.GPSAltitude, piexif.GPSIFD.GPSAltitudeRef):
            ex["GPS"].pop(tag, None)
        piexif.insert(piexif.dump(ex), (FIX / n).read_bytes(), str(photos / n))
    reconstruct(photos, root / "model", one_model_opts())
    return root / "model"


def _edit(path: Path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_add_s15_gps_off_the_models_frame_is_not_used(built, tmp_path, caplog):
    """A model whose frame is not its photos' GPS's (control points of a survey 111 m off: here its
    origin moved 0.001° north) used to turn away every new photo as "registered 111 m from its
    GPS fix" after choosing its neighbours 111 m off. Its own photos lying off their fixes, the
    new photos' GPS is not used: they are added, their neighbours found without GPS."""
    m = copy_model(built, tmp_path / "m")
    _edit(m / "georef.json", lambda g: g["origin"].update(lat_deg=g["origin"]["lat_deg"] + 0.001))
    with caplog.at_level(logging.WARNING, logger="sitelens.reconstruct.extend"):
        r = add_photos(m, [FIX / "11.jpg", FIX / "12.jpg"]).report
    assert [a["image"] for a in r["added"]] == ["11.jpg", "12.jpg"], r["not_added"]
    assert {a["neighbours_by"] for a in r["added"]} <= {"retrieval", "all_registered"}
    warned = [x.getMessage() for x in caplog.records if "from their GPS fix" in x.getMessage()]
    assert len(warned) == 1 and warned[0].startswith("6 of 6 registered photos lie more than 50 m"), warned


def test_add_s15_gps_in_the_models_frame_still_chooses_and_checks(built, tmp_path, caplog):
    m = copy_model(built, tmp_path / "m")
    with caplog.at_level(logging.WARNING, logger="sitelens.reconstruct.extend"):
        r = add_photos(m, [FIX / "11.jpg"]).report
    assert [a["neighbours_by"] for a in r["added"]] == ["gps"]
    assert not [x for x in caplog.records if "from their GPS fix" in x.getMessage()]


def test_add_s15_a_new_devices_camera_has_the_models_camera_model(built, tmp_path):
    """extraction_options left out the model's --camera-model: a new device's camera was
    SIMPLE_RADIAL in an OPENCV model."""
    assert extraction_options({"camera_model": "OPENCV"}, seed=0).camera_model == "OPENCV"
    assert extraction_options({}, seed=0).camera_model == "SIMPLE_RADIAL"
    m = copy_model(built, tmp_path / "m")
    _edit(m / "report.json", lambda r: r.update(camera_model="OPENCV"))
    small = tmp_path / "small.jpg"                     # another size: another device's camera
    with Image.open(FIX / "11.jpg") as im:
        im.resize((600, 450)).save(small, exif=im.info["exif"], quality=95)
    add_photos(m, [small])
    db = pycolmap.Database.open(str(m / "database.db"))
    try:
        cam = next(db.read_camera(i.camera_id) for i in db.read_all_images() if i.name == "small.jpg")
    finally:
        db.close()
    assert (cam.width, cam.height) == (600, 450) and cam.model.name == "OPENCV"


def test_add_s15_fixes_without_any_altitude_give_horizontal_residuals(built):
    """No fix with an altitude: every one was put at 0 m and the residuals (and the inlier test)
    measured to that made-up height. Heights now come from the fit: residuals are horizontal."""
    rec = pycolmap.Reconstruction(str(built / "sparse"))
    fixes = {n: (m.lat_deg, m.lon_deg, None) for n in FIRST6 for m in [read_photo_meta(FIX / n)]}
    g = register_to_gps(rec, fixes)
    assert g.heights_relative and g.alignment.notes[-1].startswith("no GPS fix has an altitude: heights are relative")
    assert "horizontal" in g.alignment.notes[-1]
    c = {rec.images[i].name: g.alignment.apply(rec.images[i].projection_center()[None])[0] for i in rec.reg_image_ids()}
    for n, r in g.per_item_residual_m.items():
        fix = g.origin.to_enu([[fixes[n][0], fixes[n][1], g.origin.alt_m]])[0]
        assert r == pytest.approx(float(np.linalg.norm(c[n][:2] - fix[:2])), abs=0.02), n
        assert abs(g.fixes_enu[n][2] - c[n][2]) < 0.02, n
    assert g.alignment.inliers.all()


def test_add_s15_new_photos_in_a_model_without_altitudes_get_horizontal_residuals(no_altitude, tmp_path):
    """A model of relative heights (no fix had an altitude) took new photos' altitudes (~40 m) as
    heights in its frame: 3-D residuals of ~40 m. They are horizontal now."""
    m = copy_model(no_altitude, tmp_path / "m")
    assert json.loads((m / "report.json").read_text())["las_crs"]["z"] == RELATIVE_HEIGHT
    r = add_photos(m, [FIX / "11.jpg", FIX / "12.jpg"]).report
    assert len(r["added"]) == 2, r["not_added"]
    assert all(read_photo_meta(FIX / a["image"]).alt_m is not None for a in r["added"])
    assert all(a["gps_residual_m"] < 15 for a in r["added"]), r["added"]
    cams = json.loads((m / "cameras.json").read_text())
    assert cams["gps_residual"] == "horizontal"


def test_add_s15_a_name_that_is_not_utf8_is_counted_once(built, tmp_path):
    """Such a photo was listed as unregistered but left out of images_total, and listed again on
    each try; it is one photo of the model now, tried again when given again."""
    m = copy_model(built, tmp_path / "m")
    total = json.loads((m / "report.json").read_text())["images_total"]
    odd = tmp_path / "odd"
    odd.mkdir()
    bad = Path(os.fsdecode(bytes(odd).rstrip(b"/") + b"/caf\xe9.jpg"))
    bad.write_bytes((FIX / "07.jpg").read_bytes() + b"\0")      # bytes of no model photo
    for batch, n in (([FIX / "11.jpg", bad], 2), ([FIX / "12.jpg", bad], 3)):
        r = add_photos(m, batch).report
        assert len(r["added"]) == 1 and [a["image"] for a in r["not_added"]] == [str(odd / "caf\\xe9.jpg")]
        rep = json.loads((m / "report.json").read_text())
        assert rep["images_total"] == total + n
        assert [u["image"] for u in rep["unregistered"]].count(str(odd / "caf\\xe9.jpg")) == 1
        json.dumps(rep, ensure_ascii=False).encode("utf-8")


CORRUPT = [
    ("georef.json", lambda g: g.update(origin={"lat": 1}), "origin"),
    ("georef.json", lambda g: g["origin"].update(lat_deg="x"), "origin.lat_deg"),
    ("georef.json", lambda g: g.update(origin=None), "origin"),
    ("georef.json", lambda g: g.update(method=5), "method"),
    ("georef.json", lambda g: g.update(method="none", origin=None), "method"),
    ("report.json", lambda r: r["extraction"].update(max_num_features="x"), "extraction.max_num_features"),
    ("report.json", lambda r: r.update(unregistered=[{"x": 1}]), "unregistered[0]"),
    ("report.json", lambda r: r.update(unregistered="x"), "unregistered"),
    ("report.json", lambda r: r["las_crs"].update(srs="EPSG:99999"), "las_crs.srs"),
    ("report.json", lambda r: r.update(camera_model="FISHEYE9"), "camera_model"),
    ("report.json", lambda r: r.update(images_total="x"), "images_total"),
    ("report.json", lambda r: r.update(pose_prior_origin={"lat_deg": 1}), "pose_prior_origin"),
]


@pytest.mark.parametrize("file,change,field", CORRUPT, ids=[f"{f}:{x}" for f, _, x in CORRUPT])
def test_add_s15_a_hand_edited_model_is_refused_in_one_line(built, tmp_path, capsys, file, change, field):
    """Fields add-photos reads that are not as sitelens writes them gave tracebacks, or (georef
    origin null, method 5) a new PLY beside the old LAS; now one line naming the file and the
    field, exit 2, and the model as it was."""
    m = copy_model(built, tmp_path / "m")
    _edit(m / file, change)
    before = _digest(m)
    assert main(["add-photos", str(m), str(FIX / "11.jpg")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{m / file}: {field}" in err[0], err
    assert _digest(m) == before
    assert not [p for p in tmp_path.iterdir() if ".add-" in p.name]


@pytest.mark.parametrize("file, keep", [("points3D.bin", 0.5), ("points3D.bin", -700), ("cameras.bin", -7),
                                        ("images.bin", -100), ("frames.bin", -1)])
def test_a_model_file_cut_short_is_one_line_before_pycolmap_reads_it(built, tmp_path, capsys, file, keep):
    """points3D.bin without its last 700 bytes (a copy interrupted) made pycolmap allocate 17 GB
    for two minutes and end in a traceback; cameras.bin 7 bytes short read the distortion from
    nowhere (k = 384) and the run failed naming a deleted temp folder."""
    m = copy_model(built, tmp_path / "m")
    f = m / "sparse" / file
    data = f.read_bytes()
    f.write_bytes(data[:int(len(data) * keep)] if keep > 0 else data[:keep])
    before = _digest(m)
    assert main(["add-photos", str(m), str(FIX / "11.jpg")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sitelens: error: {m}/sparse/{file}: truncated or damaged"), err
    assert _digest(m) == before and not [p for p in tmp_path.iterdir() if ".add-" in p.name]


def test_a_whole_model_passes_the_binary_check(built):
    from sitelens.reconstruct.extend import check_sparse_binary

    check_sparse_binary(built, built / "sparse")      # every record as pycolmap wrote it


def test_one_gps_fix_copied_onto_every_new_photo_is_not_used(built, tmp_path, caplog):
    """Three new photos all carrying one model photo's fix (a stale fix, copied): chosen
    neighbours by it, a walk's photos failed to register (0/3, 3/3 without GPS); now the fixes
    are set aside with a warning, neighbours come as without GPS and no photo is judged by them."""
    from PIL import Image

    m = copy_model(built, tmp_path / "m")
    gps = piexif.load(str(FIX / "05.jpg"))["GPS"]
    new = tmp_path / "new"
    new.mkdir()
    for n, crop in (("11.jpg", 0), ("12.jpg", 0), ("12.jpg", 4)):
        out = new / (n if not crop else "12_cropped.jpg")
        ex = piexif.load(str(FIX / n))
        ex["GPS"] = gps
        im = Image.open(FIX / n)
        if crop:
            im = im.crop((crop, crop, im.width - crop, im.height - crop))
        im.save(out, quality=95, exif=piexif.dump(ex))
    with caplog.at_level("WARNING"):
        r = add_photos(m, sorted(new.iterdir())).report
    assert "the GPS fixes of all 3 new photos lie within 1 m of each other" in caplog.text
    by = {a["image"]: a["neighbours_by"] for a in r["added"]}
    assert {"11.jpg", "12.jpg"} <= set(by) and "gps" not in by.values(), (by, r["not_added"])
    assert not any("from its GPS fix" in a["reason"] for a in r["not_added"])


def test_a_batch_that_adds_nothing_leaves_the_geometry_as_it_was(built, tmp_path, capsys):
    """A photo that does not register changed points3D.bin and points.ply all the same (one point
    moved 2.8 m, two observations dropped) though the CLI says the model is unchanged."""
    import cv2

    m = copy_model(built, tmp_path / "m")
    noise = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    bad = tmp_path / "noise.jpg"
    ok, buf = cv2.imencode(".jpg", noise)
    piexif.insert(piexif.dump(piexif.load(str(FIX / "11.jpg"))), buf.tobytes(), str(bad))
    geometry = ("sparse/points3D.bin", "sparse/images.bin", "sparse/cameras.bin", "points.ply", "points.las")
    before = {k: v for k, v in _digest(m).items() if k in geometry}
    assert main(["add-photos", str(m), str(bad)]) == 1
    assert "not added" in capsys.readouterr().out
    after = _digest(m)
    assert {k: after[k] for k in before} == before and len(before) == 5
    assert json.loads((m / "report.json").read_text())["unregistered"][-1]["image"] == "noise.jpg"
