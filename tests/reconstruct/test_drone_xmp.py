"""DJI XMP (drone-dji namespace): an RTK drone's fix accuracy and the factory focal calibration,
read into PhotoMeta and used as GPS weights and the alignment's inlier distance."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sitelens.errors import InputError
from sitelens.io.exif import RTK_FIXED_SIGMA_M, dji_xmp, read_photo_meta
from sitelens.reconstruct import pipeline, sfm
from sitelens.synth.photos import dji_rtk_xmp, exif_bytes

NS = 'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"'


def _packet(attrs: dict[str, str], elements: dict[str, str] | None = None) -> bytes:
    a = " ".join(f'drone-dji:{k}="{v}"' for k, v in attrs.items())
    e = "".join(f"<drone-dji:{k}>{v}</drone-dji:{k}>" for k, v in (elements or {}).items())
    return (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
            f'<rdf:Description rdf:about="" {NS} {a}>{e}</rdf:Description></rdf:RDF></x:xmpmeta>').encode()


def _photo(path: Path, xmp: bytes | None, size=(400, 300), gps=True) -> Path:
    """A JPEG with EXIF (DJI-like: 4.5 mm on the synthetic 6.4 mm table camera, GPS) and the XMP packet."""
    from datetime import datetime
    ex = exif_bytes(size[0], size[1], 4.5, datetime(2026, 5, 4, 9), 55.7, 13.2, 120.0) if gps else b""
    kw = {"xmp": xmp} if xmp is not None else {}
    Image.new("RGB", size, (120, 110, 100)).save(path, quality=90, exif=ex, **kw)
    return path


def test_dji_xmp_reads_attributes_and_elements():
    x = dji_xmp(b"\xff\xd8junk" + _packet({"RtkFlag": "50", "GimbalPitchDegree": "-89.90"},
                                          {"RtkStdHgt": " 0.031 "}) + b"more")
    assert x == {"RtkFlag": "50", "GimbalPitchDegree": "-89.90", "RtkStdHgt": "0.031"}
    assert dji_xmp(b"\xff\xd8 no packet here") == {}


def test_an_rtk_fixed_photo_states_its_sigmas(tmp_path):
    m = read_photo_meta(_photo(tmp_path / "a.jpg", dji_rtk_xmp(0.02, 0.03)))
    assert m.gps_rtk == "fixed" and m.gps_accuracy_m == pytest.approx(0.02) and m.gps_accuracy_v_m == pytest.approx(0.03)
    assert sfm.gps_sigmas_m(m) == pytest.approx((0.02, 0.03))
    # the larger of the two horizontal σ's; below 1 cm is taken as 1 cm
    m = read_photo_meta(_photo(tmp_path / "b.jpg", _packet({"RtkFlag": "50", "RtkStdLon": "0.004",
                                                            "RtkStdLat": "0.002", "RtkStdHgt": "0.006"})))
    assert m.gps_accuracy_m == pytest.approx(0.004) and sfm.gps_sigmas_m(m) == pytest.approx((0.01, 0.01))
    # fixed without stated σ's: RTK-grade all the same
    m = read_photo_meta(_photo(tmp_path / "c.jpg", _packet({"RtkFlag": "50"})))
    assert (m.gps_accuracy_m, m.gps_accuracy_v_m) == RTK_FIXED_SIGMA_M


def test_a_single_solution_or_a_phone_keeps_consumer_weights(tmp_path, caplog):
    m = read_photo_meta(_photo(tmp_path / "s.jpg", _packet({"RtkFlag": "16", "RtkStdLon": "0.01", "RtkStdLat": "0.01"})))
    assert m.gps_rtk == "single" and m.gps_accuracy_m is None and sfm.gps_sigmas_m(m) == (sfm.GPS_SIGMA_H_M, sfm.GPS_SIGMA_V_M)
    m = read_photo_meta(_photo(tmp_path / "p.jpg", None))
    assert m.gps_rtk is None and m.gps_accuracy_m is None
    m = read_photo_meta(_photo(tmp_path / "bad.jpg", _packet({"RtkFlag": "yes", "RtkStdLon": "0.01", "RtkStdLat": "0.01"})))
    assert m.gps_rtk is None and m.gps_accuracy_m is None
    assert "bad.jpg: XMP drone-dji:RtkFlag 'yes' unreadable" in caplog.text
    # RTK σ's are no fix without GPS
    m = read_photo_meta(_photo(tmp_path / "nogps.jpg", dji_rtk_xmp(0.02, 0.03), gps=False))
    assert not m.has_gps and m.gps_rtk is None and m.gps_accuracy_m is None


def test_factory_focal_calibration_wins_and_follows_a_resize(tmp_path, caplog):
    full = _packet({"CalibratedFocalLength": "330.5", "CalibratedOpticalCenterX": "200.2", "CalibratedOpticalCenterY": "149.8"})
    m = read_photo_meta(_photo(tmp_path / "f.jpg", full))
    assert m.focal_source == "xmp_calibrated" and m.focal_px == pytest.approx(330.5)
    # a copy at half size: the calibration (of the full-size photo) is halved with it
    half = _packet({"CalibratedFocalLength": "661", "CalibratedOpticalCenterX": "400", "CalibratedOpticalCenterY": "300"})
    m = read_photo_meta(_photo(tmp_path / "h.jpg", half))
    assert m.focal_source == "xmp_calibrated" and m.focal_px == pytest.approx(330.5)
    # a crop (the centre does not fit the shape) or an implausible focal: the EXIF prior stands
    crop = _packet({"CalibratedFocalLength": "661", "CalibratedOpticalCenterX": "400", "CalibratedOpticalCenterY": "400"})
    m = read_photo_meta(_photo(tmp_path / "c.jpg", crop))
    assert m.focal_source == "exif_sensor_table" and m.focal_px == pytest.approx(4.5 / 6.4 * 400)
    silly = _packet({"CalibratedFocalLength": "5"})
    assert read_photo_meta(_photo(tmp_path / "s.jpg", silly)).focal_source == "exif_sensor_table"
    assert "c.jpg: XMP CalibratedOpticalCenter 400,400 does not fit a 400x300 photo" in caplog.text
    assert "s.jpg: XMP CalibratedFocalLength 5 px is implausible" in caplog.text


def _scan(metas) -> sfm.PhotoScan:
    names = tuple(f"p{i}.jpg" for i in range(len(metas)))
    return sfm.PhotoScan(Path("."), tuple(metas), names, (), (), names)


def _threshold(scan: sfm.PhotoScan) -> float:
    return pipeline.gps_threshold_for(pipeline.rtk_sigmas_h_m(scan))


def test_the_gps_inlier_distance_follows_rtk_sigmas(tmp_path):
    rtk = read_photo_meta(_photo(tmp_path / "r.jpg", dji_rtk_xmp(0.02, 0.03)))
    phone = read_photo_meta(_photo(tmp_path / "p.jpg", None))
    loose = read_photo_meta(_photo(tmp_path / "l.jpg", dji_rtk_xmp(0.3, 0.5)))
    assert _threshold(_scan([rtk] * 3 + [phone])) == pytest.approx(pipeline.RTK_MIN_THRESHOLD_M)
    assert _threshold(_scan([loose] * 3)) == pytest.approx(3.0)
    assert _threshold(_scan([rtk] * 2 + [phone] * 2)) == pipeline.GPS_THRESHOLD_M
    assert _threshold(_scan([phone] * 4)) == pipeline.GPS_THRESHOLD_M


def test_rtk_summary_counts_solutions_and_names_far_fixes(tmp_path):
    fixed = read_photo_meta(_photo(tmp_path / "f.jpg", dji_rtk_xmp(0.02, 0.03)))
    single = read_photo_meta(_photo(tmp_path / "s.jpg", dji_rtk_xmp(1.5, 3.0, flag=16)))
    phone = read_photo_meta(_photo(tmp_path / "p.jpg", None))
    assert (fixed.gps_rtk, single.gps_rtk, phone.gps_rtk) == ("fixed", "single", None)
    metas = {"a": fixed, "b": fixed, "c": single, "d": phone}
    res = {"a": 0.03, "b": 2.4, "c": 3.0, "d": 8.0}          # only b is a fixed fix far off
    r = pipeline.rtk_summary(metas, res, 0.5)
    assert r["solutions"] == {"fixed": 2, "single": 1}
    assert [(x["image"], x["solution"], x["distance_m"], x["stated_sigma_m"]) for x in r["suspect_fixes"]] == [
        ("b", "fixed", 2.4, pytest.approx(0.02))]
    assert pipeline.rtk_summary(metas, res, None)["suspect_fixes"] == []      # on control points: not checked
    assert pipeline.rtk_summary({"d": phone}, {"d": 8.0}, 0.5) is None
    # add-photos: the new photos join the model's summary
    more = pipeline.rtk_summary({"e": fixed, "f": single}, {"e": 1.1}, 0.5, before=r)
    assert more["solutions"] == {"fixed": 3, "single": 2}
    assert [x["image"] for x in more["suspect_fixes"]] == ["b", "e"]


def test_rtk_faults_spoil_only_the_photos_they_name():
    """Lost and false fixes are drawn apart from the site: every other photo's GPS error, and the
    site itself, stay those of the same seed without faults."""
    from sitelens.synth.photos import RTK_FALSE_FIX_M, draw_site, rtk_faults

    f = rtk_faults(4, 24, 3, 2)
    assert len(f.single) == 3 and len(f.false_fix) == 2 and not set(f.single) & set(f.false_fix)
    assert set(f.noise_m) == set(f.single) | set(f.false_fix)
    for i in f.false_fix:
        assert RTK_FALSE_FIX_M[0] <= np.linalg.norm(f.noise_m[i][:2]) <= RTK_FALSE_FIX_M[1]
    again = rtk_faults(4, 24, 3, 2)
    assert (again.single, again.false_fix) == (f.single, f.false_fix)
    assert all(np.array_equal(again.noise_m[i], f.noise_m[i]) for i in f.noise_m)
    assert rtk_faults(5, 24, 3, 2).single != f.single
    a, b = draw_site(np.random.default_rng(4), 24, 0.02, 0.03), draw_site(np.random.default_rng(4), 24, 0.02, 0.03)
    np.testing.assert_array_equal(a.gps_noise_m, b.gps_noise_m)
    with pytest.raises(InputError, match="--rtk-single/--rtk-false-fix"):
        rtk_faults(4, 24, 20, 5)


def test_synth_faults_need_an_rtk_flight(tmp_path, capsys):
    from sitelens.cli import main

    assert main(["synth", "photos", str(tmp_path / "s"), "--views", "4", "--rtk-single", "1"]) == 2
    assert "give --rtk too" in capsys.readouterr().err and not (tmp_path / "s").exists()
    assert main(["synth", "photos", str(tmp_path / "s"), "--views", "4", "--rtk", "--rtk-false-fix", "5"]) == 2
    assert "0 to 4 photos" in capsys.readouterr().err and not (tmp_path / "s").exists()


def test_synthetic_rtk_site_is_aligned_to_centimetres_and_false_fixes_are_named(tmp_path):
    """An RTK drone's log (σ 2 cm / 3 cm, stated in its XMP) on which 3 photos lost the fix
    (single solution, metre noise) and 2 state a fixed solution 1–3 m off: the cameras land
    within 0.1 % of the site's extent (0.016 % measured at 36 views of 800×600 with 6 lost and
    2 false, 0.018 % without faults: ``benchmarks/reconstruct.py``), and report.json counts the
    solutions and names exactly the false fixes as suspect."""
    from sitelens.reconstruct.georegister import EnuOrigin
    from sitelens.synth.photos import write_photo_site

    s = write_photo_site(tmp_path / "site", seed=4, n_views=24, width=400, height=300,
                         gps_sigma_m=0.02, gps_sigma_v_m=0.03, rtk=True, rtk_single=3, rtk_false_fix=2)
    truth = json.loads(Path(s["truth"]).read_text())
    false = {v["image"] for v in truth["views"] if v.get("gps_fault") == "false_fix"}
    assert len(false) == 2 and sum(v["gps_rtk"] == "single" for v in truth["views"]) == 3
    r = pipeline.reconstruct(Path(s["images"]), tmp_path / "m", sfm.SfmOptions(max_num_features=2000, seed=1))
    g = r.report["georegistration"]
    assert r.report["images_registered"] >= 22 and g["method"] == "gps"
    assert g["gps_sigma_source"] == "rtk" and g["gps_threshold_m"] == pytest.approx(pipeline.RTK_MIN_THRESHOLD_M)
    rtk = r.report["gps_rtk"]
    assert rtk["solutions"] == {"fixed": 21, "single": 3}
    registered = {e["image"] for e in json.loads((tmp_path / "m" / "cameras.json").read_text())["images"]}
    assert {x["image"] for x in rtk["suspect_fixes"]} == false & registered
    assert all(x["solution"] == "fixed" and x["distance_m"] > 0.5 for x in rtk["suspect_fixes"])
    cams = json.loads((tmp_path / "m" / "cameras.json").read_text())
    mo, to = EnuOrigin(**cams["origin"]), EnuOrigin(**truth["origin"])
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in truth["views"]}
    c = to.to_enu(mo.to_wgs84(np.array([e["center_m"] for e in cams["images"]])))
    err = np.linalg.norm(c - np.array([tc[e["image"]] for e in cams["images"]]), axis=1)
    assert err.mean() / truth["scene_extent_m"] < 0.001
