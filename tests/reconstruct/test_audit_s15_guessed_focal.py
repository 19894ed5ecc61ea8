"""Audit s15: a photo without EXIF among phone photos. Its guessed focal was no prior, so COLMAP
estimated it from the one photo as it registered it (93 px on 640: no lens) and held it; the
model bent to fit. Now the guess is the prior while focals are held, and a freed focal no lens
has is refused."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pycolmap
from PIL import Image

from sitelens.io.exif import plausible_focal
from sitelens.reconstruct.pipeline import _implausible_intrinsics, reconstruct
from sitelens.reconstruct.sfm import mapper_options
from testutil import FIRST6, PHOTOS_SMALL, one_model_opts


def test_implausible_intrinsics():
    o = mapper_options(one_model_opts(), False)
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=1024, height=768, params=[165, 512, 384, 0.0])
    assert _implausible_intrinsics(cam, o)          # 5.8 mm equivalent: the Lund PNG's freed focal
    cam.params = [1000, 512, 384, 0.0]
    assert not _implausible_intrinsics(cam, o)
    cam.params = [1000, 512, 384, 1.5]              # COLMAP's bogus distortion
    assert _implausible_intrinsics(cam, o)


def test_photo_without_exif_gets_a_lens_focal_and_the_model_holds(tmp_path: Path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in FIRST6:
        if n == "07.jpg":
            Image.open(PHOTOS_SMALL / n).save(photos / "07.png")      # no EXIF: focal guessed
        else:
            shutil.copy(PHOTOS_SMALL / n, photos / n)
    r = reconstruct(photos, tmp_path / "model", one_model_opts())
    assert r.report["images_registered"] == 6
    cams = json.loads((tmp_path / "model" / "cameras.json").read_text())
    png = next(e for e in cams["images"] if e["image"] == "07.png")
    f = png["intrinsics"]["params"][0]
    assert plausible_focal(f, 640) and f > 400, f           # was 93 px (5 mm equivalent)
    geo = r.report["georegistration"]
    assert geo["residual_median_m"] < 3.0 and not geo["outliers"]   # was 3.8 m
    # the database as extraction wrote it: the guessed camera has no focal prior (extend reads it)
    db = pycolmap.Database.open(str(tmp_path / "model" / "database.db"))
    try:
        by_name = {i.name: i.camera_id for i in db.read_all_images()}
        assert db.read_camera(by_name["07.png"]).has_prior_focal_length is False
        assert db.read_camera(by_name["05.jpg"]).has_prior_focal_length is True
    finally:
        db.close()
