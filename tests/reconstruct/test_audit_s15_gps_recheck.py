"""Audit s15: the mis-registration check after the GPS fit: its limit follows the fit's inlier
distance (a flipped camera 43 m off with consumer GPS was kept at a fixed 50 m), and a photo the
mapper puts at the same spot twice, whose GPS fix lies off the site, keeps its place and loses
its fix (a stale GPS tag 1.1 km away cost two photos)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import piexif

from sitelens.reconstruct.georegister import GeoRegistration
from sitelens.reconstruct.pipeline import (GPS_THRESHOLD_M, gps_fix_taken_for_wrong, misregistration_limits_m,
                                           reconstruct)
from testutil import FIRST6, PHOTOS_SMALL, one_model_opts, photos_folder


def _geo(threshold_m: float | None, names=("a", "b")) -> GeoRegistration:
    return GeoRegistration("gps" if threshold_m else "gcp", None, None, {},
                           fixes_enu={n: np.zeros(3) for n in names}, threshold_m=threshold_m)


def test_limit_follows_the_fit_threshold():
    consumer = misregistration_limits_m(_geo(GPS_THRESHOLD_M), {"a": 5.0, "b": 5.0})
    assert consumer == {"a": 30.0, "b": 30.0}
    assert consumer["a"] < 42.6          # the synthetic set's flipped view_006, 42.6 m off its fix
    rtk = misregistration_limits_m(_geo(0.5), {"a": 0.02, "b": 5.0})   # b: a phone's fix in a drone set
    assert rtk == {"a": 1.0, "b": 30.0}
    assert misregistration_limits_m(_geo(GPS_THRESHOLD_M), {"a": 20.0})["a"] == 120.0   # stated 20 m
    assert misregistration_limits_m(_geo(None), {})["a"] == 50.0       # control points: no GPS fit


def test_fix_taken_for_wrong_only_when_vision_agrees_and_the_fix_is_off_site():
    assert gps_fix_taken_for_wrong(0.0, 1108.0, 30.0)          # stale tag 1.1 km away, same spot twice
    assert not gps_fix_taken_for_wrong(0.0, 18.0, 30.0)       # a fix among the cameras: the vision erred
    assert not gps_fix_taken_for_wrong(12.0, 1108.0, 30.0)    # placed elsewhere the second time
    assert not gps_fix_taken_for_wrong(0.8, 5.0, 1.0)         # RTK: agreement within half a metre only
    assert gps_fix_taken_for_wrong(0.3, 5.0, 1.0)


def _set_fix(path: Path, lat: float, lon: float, alt: float) -> None:
    def dms(x):
        x = abs(x)
        d = int(x)
        m = int((x - d) * 60)
        return (d, 1), (m, 1), (round(((x - d) * 60 - m) * 60 * 10000), 10000)
    ex = piexif.load(str(path))
    ex["GPS"].update({piexif.GPSIFD.GPSLatitudeRef: b"N", piexif.GPSIFD.GPSLatitude: dms(lat),
                      piexif.GPSIFD.GPSLongitudeRef: b"E", piexif.GPSIFD.GPSLongitude: dms(lon),
                      piexif.GPSIFD.GPSAltitude: (int(alt * 100), 100)})
    piexif.insert(piexif.dump(ex), str(path))


def test_stale_gps_tags_keep_their_photos(tmp_path: Path):
    photos = photos_folder(tmp_path / "photos", FIRST6, PHOTOS_SMALL)
    stale = ["06.jpg", "09.jpg"]
    for n in stale:                       # a fix ~1.1 km north of the Lund street
        _set_fix(photos / n, 55.7083, 13.1951, 40.0)
    r = reconstruct(photos, tmp_path / "model", one_model_opts())
    report = json.loads((tmp_path / "model" / "report.json").read_text())
    assert r.report["images_registered"] == 6, report["unregistered"]
    geo = report["georegistration"]
    assert set(stale) <= set(geo["outliers"])
    assert all(geo["per_item_residual_m"][n] > 500 for n in stale)
    assert any("GPS fix taken for wrong" in note for note in geo["notes"])
    # the fit's figures count the stale fixes as its outliers, not its inliers
    assert geo["pairs"] == 6 and geo["inliers"] == 4, geo
    assert geo["residual_max_inlier_m"] < geo["gps_threshold_m"]


def test_the_fit_figures_after_the_recheck_are_of_the_photos_kept():
    """A photo removed by the re-check left the fit's pairs and inliers counting it, and filtering
    outliers by the residuals kept dropped those of "another place" (> 5 km, never a pair)."""
    from sitelens.reconstruct.georegister import Alignment
    from sitelens.reconstruct.pipeline import after_recheck

    names = ["a", "b", "c", "d", "e"]
    r0 = np.array([2.0, 3.0, 40.0, 31.0, 4.0])        # c and d far off their fixes at first
    a = Alignment(np.eye(4), r0, r0 < 15.0, "sim3_ransac")
    geo = GeoRegistration("gps", None, a, dict(zip(names, r0.tolist())), outliers=("far", "c", "d"),
                          threshold_m=15.0, fixes_enu={n: np.zeros(3) for n in names})
    # c removed (a mis-registration), d registered again 5 m from its fix, e's fix taken for wrong
    res = {"a": 2.0, "b": 3.0, "d": 5.0, "e": 4.0}
    out = after_recheck(geo, res, ["e"]).to_dict()
    assert out["pairs"] == 4 and out["inliers"] == 3
    assert out["outliers"] == ["far", "e"]
    assert out["residual_median_m"] == 3.0 and out["residual_max_inlier_m"] == 5.0
    assert out["per_item_residual_m"] == res
    assert any(n.startswith("GPS fix taken for wrong") and "e 4 m" in n for n in out["notes"])
    assert geo.alignment.inliers.sum() == 3 and len(geo.per_item_residual_m) == 5   # the one given is not changed


def test_two_photos_removed_in_the_recheck_leave_no_pose_behind(tmp_path: Path):
    """A photo removed by the recheck stayed among the "other cameras" of the next photo checked:
    its centre was asked of a frame with no pose (pycolmap: "Frame does not have a valid pose"),
    and reconstruct ended in a traceback (synthetic seed 3, 24 views: eight photos registered
    30–44 m from their fixes, five removed)."""
    from sitelens.reconstruct.sfm import SfmOptions
    from sitelens.synth.photos import write_photo_site

    write_photo_site(tmp_path / "site", seed=3, n_views=24, width=640, height=480)
    r = reconstruct(tmp_path / "site" / "images", tmp_path / "model",
                    SfmOptions(max_num_features=2000, seed=1, num_threads=1))
    rep = r.report
    removed = [u["image"] for u in rep["unregistered"] if "mis-registration): removed" in u["reason"]]
    assert len(removed) >= 2, rep["unregistered"]          # the path of the defect: more than one removed
    assert rep["images_total"] == 24 == rep["images_registered"] + len(rep["unregistered"])
    cams = json.loads((tmp_path / "model" / "cameras.json").read_text())["images"]
    assert len(cams) == rep["images_registered"] and not set(removed) & {c["image"] for c in cams}
