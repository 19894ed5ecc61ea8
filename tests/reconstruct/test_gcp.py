"""gcp.json format and errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.reconstruct.gcp import check_images, load_gcp


def _write(tmp_path, doc) -> object:
    p = tmp_path / "gcp.json"
    p.write_text(json.dumps(doc))
    return p


def test_enu_and_wgs84_forms(tmp_path):
    g = load_gcp(_write(tmp_path, {"crs": "enu", "origin": {"lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30},
                                   "points": [{"name": "A", "enu_m": [1, 2, 3],
                                               "observations": [{"image": "a.jpg", "px": [10.5, 20]}]}]}))
    assert g.points[0].name == "A" and np.allclose(g.points[0].world_enu_m, [1, 2, 3])
    assert g.points[0].observations == (("a.jpg", (10.5, 20.0)),)
    g = load_gcp(_write(tmp_path, {"crs": "wgs84", "points": [
        {"name": "A", "lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30, "observations": []},
        {"name": "B", "lat_deg": 55.701, "lon_deg": 13.2, "alt_m": 30, "observations": []}]}))
    d = np.linalg.norm(g.points[0].world_enu_m - g.points[1].world_enu_m)
    assert d == pytest.approx(111.34, abs=0.1)
    # the keywords in any case: "WGS84" was taken for a PROJ name and failed on 'xyz'
    up = load_gcp(_write(tmp_path, {"crs": " WGS84", "points": [
        {"name": "A", "lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30, "observations": []},
        {"name": "B", "lat_deg": 55.701, "lon_deg": 13.2, "alt_m": 30, "observations": []}]}))
    assert up.crs == "wgs84" and np.allclose(up.points[1].world_enu_m, g.points[1].world_enu_m)
    e = load_gcp(_write(tmp_path, {"crs": "ENU", "origin": {"lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30},
                                   "points": [{"name": "A", "enu_m": [1, 2, 3], "observations": []}]}))
    assert e.crs == "enu" and np.allclose(e.points[0].world_enu_m, [1, 2, 3])


@pytest.mark.parametrize("doc, match", [
    ({"crs": 7, "points": []}, "crs"),
    ({"crs": "enu", "points": [{"name": "A", "enu_m": [1, 2], "observations": []}],
      "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3}}, "enu_m"),
    ({"crs": "enu", "points": [{"name": "A", "enu_m": [1, 2, 3], "observations": []}]}, "origin"),
    ({"crs": "wgs84", "points": [{"name": "A", "lat_deg": "x", "lon_deg": 2, "alt_m": 3, "observations": []}]},
     "lat_deg"),
    ({"crs": "enu", "extra": 1, "points": []}, "unknown keys"),
    ({"crs": "enu", "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3},
      "points": [{"name": "A", "enu_m": [1, 2, 3], "observations": [], "check": "yes"}]}, "'check' must be true or false"),
    ({"crs": "enu", "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3},
      "points": [{"name": "A", "enu_m": [1, 2, 3], "observations": [], "chek": True}]}, r"point 'A': unknown keys \['chek'\]"),
])
def test_bad_files_name_the_field(tmp_path, doc, match):
    with pytest.raises(FormatError, match=match):
        load_gcp(_write(tmp_path, doc))


def test_unknown_photo_and_missing_file(tmp_path):
    g = load_gcp(_write(tmp_path, {"crs": "enu", "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3}, "points": [
        {"name": "A", "enu_m": [1, 2, 3], "observations": [{"image": "ghost.jpg", "px": [1, 2]}]}]}))
    with pytest.raises(InputError, match="ghost.jpg.*not among the photos"):
        check_images(g, {"a.jpg"})
    with pytest.raises(InputError, match=r"ghost.jpg', which cannot be read \(truncated\)"):
        check_images(g, {"a.jpg"}, {"ghost.jpg": "truncated"})
    with pytest.raises(InputError, match="no such"):
        load_gcp(tmp_path / "none.json")
    g = load_gcp(_write(tmp_path, {"crs": "enu", "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3}, "points": [
        {"name": "A", "enu_m": [1, 2, 3], "observations": [{"image": "a.jpg", "px": [-5000, 99999]}]}]}))
    check_images(g, {"a.jpg"})                                            # sizes unknown: not judged
    with pytest.raises(InputError, match=r"point 'A' in photo 'a.jpg': px \[-5000, 99999\] lies outside the 640×480"):
        check_images(g, {"a.jpg"}, sizes={"a.jpg": (640, 480)})


def _lla(g) -> np.ndarray:
    return g.origin.to_wgs84(np.array([p.world_enu_m for p in g.points]))


def test_odm_gcp_list_in_utm_gives_the_same_points_as_gcp_json(tmp_path):
    """A survey in UTM 33N as ODM's gcp_list.txt: the same WGS84 positions as the gcp.json it was
    written from; one line per observation, grouped by name; ODM's pixels get COLMAP's +0.5."""
    from pyproj import Transformer

    doc = {"crs": "enu", "origin": {"lat_deg": 55.7, "lon_deg": 13.19, "alt_m": 30.0}, "points": [
        {"name": "A", "enu_m": [0.0, 0.0, 0.0], "observations": [{"image": "a.jpg", "px": [10.5, 20.5]},
                                                                  {"image": "b.jpg", "px": [30.5, 40.5]}]},
        {"name": "B", "enu_m": [120.0, -35.5, 4.25], "observations": [{"image": "a.jpg", "px": [300.5, 200.5]}]},
        {"name": "C", "enu_m": [-60.0, 80.0, -2.0], "observations": [{"image": "b.jpg", "px": [5.5, 6.5]}]}]}
    g_json = load_gcp(_write(tmp_path, doc))
    lla = _lla(g_json)
    e, n = Transformer.from_crs(4326, 32633, always_xy=True).transform(lla[:, 1], lla[:, 0])
    lines = ["WGS84 UTM 33N", "# surveyed 2026-05-04"]
    for k, p in enumerate(doc["points"]):
        for o in p["observations"]:
            lines.append(f"{e[k]:.4f} {n[k]:.4f} {lla[k, 2]:.4f} {o['px'][0] - 0.5:g} {o['px'][1] - 0.5:g} "
                         f"{o['image']} {p['name']} extra")
    txt = tmp_path / "gcp_list.txt"
    txt.write_text("\n".join(lines) + "\n")
    g = load_gcp(txt)
    assert g.crs == "WGS 84 / UTM zone 33N" and [p.name for p in g.points] == ["A", "B", "C"]
    assert [p.observations for p in g.points] == [p.observations for p in g_json.points]
    d_json = g_json.origin.to_enu(lla)
    d_txt = g_json.origin.to_enu(_lla(g))
    assert np.abs(d_txt - d_json).max() < 2e-3          # 0.1 mm in the file, PROJ both ways


def test_odm_gcp_list_unnamed_points_group_by_coordinates_and_wgs84_is_lon_lat(tmp_path):
    txt = tmp_path / "gcp_list.txt"
    txt.write_text("EPSG:4326\n13.19 55.70 30 100 200 a.jpg\n13.19 55.70 30 110 210 b.jpg\n"
                   "13.191 55.70 31 10 20 a.jpg\n")
    g = load_gcp(txt)
    assert [(p.name, len(p.observations)) for p in g.points] == [("GCP01", 2), ("GCP02", 1)]
    assert np.allclose(_lla(g)[0], [55.70, 13.19, 30.0], atol=1e-9)
    assert g.points[0].observations[1] == ("b.jpg", (110.5, 210.5))
    # 0.001° of longitude east at 55.7° N ≈ 62.8 m, 1 m up
    assert np.allclose(g.points[1].world_enu_m - g.points[0].world_enu_m, [62.8, 0.0, 1.0], atol=0.1)


def test_survey_crs_in_gcp_json_converts_feet(tmp_path):
    """A state-plane survey in US feet (EPSG:2227): positions and heights become metres."""
    doc = {"crs": "EPSG:2227", "points": [
        {"name": "A", "xyz": [6_000_000.0, 2_100_000.0, 100.0], "observations": []},
        {"name": "B", "xyz": [6_000_328.0, 2_100_000.0, 200.0], "observations": []}]}
    g = load_gcp(_write(tmp_path, doc))
    d = g.points[1].world_enu_m - g.points[0].world_enu_m
    ft = 1200 / 3937
    assert d[2] == pytest.approx(100 * ft, abs=1e-3)
    assert np.hypot(d[0], d[1]) == pytest.approx(328 * ft, rel=2e-4)     # grid scale factor ≈ 1
    assert g.crs.startswith("NAD83 / California zone 3")


@pytest.mark.parametrize("text, match", [
    ("", "empty"),
    ("EPSG:99999999\n1 2 3 4 5 a.jpg\n", "not a coordinate system PROJ knows"),
    ("WGS84 UTM 61N\n1 2 3 4 5 a.jpg\n", "UTM zone must be 1–60"),
    ("EPSG:32633\n1 2 3 4 a.jpg\n", "line 2: expected"),
    ("EPSG:32633\n1 2 x 4 5 a.jpg\n", "line 2: the first five fields must be numbers"),
    ("EPSG:32633\n375000 6174000 5 4 5 a.jpg G1\n375001 6174000 5 4 5 b.jpg G1\n", "'G1' has other coordinates"),
    ("EPSG:32633\n", "no control point lines"),
    ("EPSG:4326\n55.7 13.19 30 1 2 a.jpg\n13.19 95.0 30 1 2 b.jpg\n", "fall outside"),
])
def test_bad_gcp_list_names_the_line(tmp_path, text, match):
    txt = tmp_path / "gcp_list.txt"
    txt.write_text(text)
    with pytest.raises(FormatError, match=match):
        load_gcp(txt)


def test_odm_gcp_list_swapped_axes_and_far_surveys_are_refused(tmp_path):
    """Easting and northing swapped fall outside UTM 33N's area; a lat-first EPSG:4326 list is
    inside the world but 4000 km from the photos: both named before any work is done."""
    from sitelens.reconstruct.gcp import check_near_photos

    txt = tmp_path / "gcp_list.txt"
    txt.write_text("EPSG:32633\n6174436.8 375012.3 55.1 10 20 a.jpg P1\n6174500.0 375100.0 55.3 30 40 a.jpg P2\n")
    with pytest.raises(FormatError, match=r"2 control points \(P1, P2\) fall outside the area of 'WGS 84 / UTM zone 33N'"):
        load_gcp(txt)
    txt.write_text("EPSG:4326\n55.70 13.19 30 10 20 a.jpg P1\n55.70 13.191 30 30 40 a.jpg P2\n")
    g = load_gcp(txt)                              # lon 55.70, lat 13.19: in the Arabian Sea
    with pytest.raises(InputError, match=r"P1, P2 lie \d+ km from the GPS of the photos .*swapped"):
        check_near_photos(g, {"a.jpg": (55.6985, 13.195)})
    check_near_photos(g, {})                                                # photos without GPS: not judged
    check_near_photos(g, {"b.jpg": (55.6985, 13.195)})                      # nor points seen in none of them
    txt.write_text("EPSG:4326\n13.19 55.70 30 10 20 a.jpg P1\n")
    check_near_photos(load_gcp(txt), {"a.jpg": (55.6985, 13.195)})


def test_odm_gcp_list_photos_resolve_as_odm_does(tmp_path):
    """Names as ODM writes them (file names): a photo in a subfolder is found by its name, one
    not in the folder (the list covers the whole flight) is skipped; "#" starts a comment only
    at the start of a line; the header may be quoted."""
    from sitelens.reconstruct.gcp import resolve_photos

    txt = tmp_path / "gcp_list.txt"
    txt.write_text('"EPSG:32633"\n# a comment\n375012.3 6174436.8 55.1 10 20 IMG_1.jpg CP#1\n'
                   "375012.3 6174436.8 55.1 30 40 IMG_9.jpg CP#1\n375100.0 6174500.0 55.3 5 6 IMG_2.jpg CP#2\n")
    g = resolve_photos(load_gcp(txt), ["day1/IMG_1.jpg", "IMG_2.jpg", "day2/IMG_3.jpg"])
    assert [(p.name, p.observations) for p in g.points] == [
        ("CP#1", (("day1/IMG_1.jpg", (10.5, 20.5)),)), ("CP#2", (("IMG_2.jpg", (5.5, 6.5)),))]
    with pytest.raises(InputError, match=r"names photo 'IMG_1.jpg', which the folder holds 2 times "
                                         r"\(day1/IMG_1.jpg, day2/IMG_1.jpg\): give its path"):
        resolve_photos(load_gcp(txt), ["day1/IMG_1.jpg", "day2/IMG_1.jpg", "IMG_2.jpg"])
    # a photo of the folder that cannot be read, named by its file name: said, not skipped
    with pytest.raises(InputError, match=r"names photo 'IMG_1.jpg', which cannot be read \(truncated\)"):
        resolve_photos(load_gcp(txt), ["IMG_2.jpg"], {"day1/IMG_1.jpg": "truncated"})


def test_a_gcp_list_of_photos_not_in_the_folder_is_refused_before_sfm(tmp_path):
    """ODM's list of another flight: every observation skipped, and reconstruct learnt it only
    after mapping ("only 0 control points could be triangulated"). Now said at once, naming
    the file and the photos skipped; a list with 3 points seen twice passes."""
    from sitelens.reconstruct.gcp import check_enough_seen, resolve_photos

    txt = tmp_path / "gcp_list.txt"
    rows = [f"{375000 + 10 * k} 6174400 55 {10 + k} 20 {img} P{k}" for k in range(3) for img in ("g1.jpg", "g2.jpg")]
    txt.write_text("EPSG:32633\n" + "\n".join(rows) + "\n")
    g = resolve_photos(load_gcp(txt), ["IMG_1.jpg", "IMG_2.jpg"])
    assert g.skipped_photos == ("g1.jpg", "g2.jpg")
    with pytest.raises(InputError, match=r"gcp_list.txt: only 0 control points are seen in 2 or more of the photos "
                                         r"\(need 3 to align the model; its observations of 2 photos not in the "
                                         r"folder were skipped: g1.jpg, g2.jpg\)"):
        check_enough_seen(g)
    check_enough_seen(resolve_photos(load_gcp(txt), ["g1.jpg", "g2.jpg"]))


def test_photo_names_spelt_in_another_unicode_form_are_the_folder_photos(tmp_path):
    """"é08.jpg" as one code point in the list, as e + accent on disk (macOS): they print alike,
    and the observations were dropped as naming photos not in the folder."""
    import unicodedata

    from sitelens.reconstruct.gcp import resolve_photos, with_folder_spelling

    nfc, nfd = unicodedata.normalize("NFC", "é08.jpg"), unicodedata.normalize("NFD", "é08.jpg")
    assert nfc != nfd
    txt = tmp_path / "gcp_list.txt"
    txt.write_text(f"EPSG:32633\n375012.3 6174436.8 55.1 10 20 {nfc} CP1\n", encoding="utf-8")
    g = resolve_photos(with_folder_spelling(load_gcp(txt), [nfd, "09.jpg"]), [nfd, "09.jpg"])
    assert g.points[0].observations == ((nfd, (10.5, 20.5)),)
    check_images(g, {nfd, "09.jpg"})


def test_repeated_names_are_named(tmp_path):
    doc = {"crs": "wgs84", "points": [{"name": n, "lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 3, "observations": []}
                                      for n in ("A", "B", "A")]}
    with pytest.raises(FormatError, match="control point names repeat: A$"):
        load_gcp(_write(tmp_path, doc))


@pytest.mark.parametrize("doc, match", [
    ({"crs": "enu", "origin": {"lat_deg": 255, "lon_deg": 2, "alt_m": 3}, "points": [
        {"name": "A", "enu_m": [1, 2, 3], "observations": []}]}, "origin lat_deg: must lie in"),
    ({"crs": "wgs84", "points": [{"name": "A", "lat_deg": 200, "lon_deg": 2, "alt_m": 3, "observations": []}]},
     "point 'A' lat_deg: must lie in"),
    ({"crs": "wgs84", "points": [{"name": "A", "lat_deg": 20, "lon_deg": 200, "alt_m": 3, "observations": []}]},
     "point 'A' lon_deg: must lie in"),
    ({"crs": "EPSG:32633", "points": [{"name": "A", "enu_m": [1, 2, 3], "observations": []}]}, "'xyz' must be"),
    ({"crs": "no such crs", "points": [{"name": "A", "xyz": [1, 2, 3], "observations": []}]}, "crs: 'no such crs'"),
])
def test_coordinates_out_of_range_name_the_file_and_field(tmp_path, doc, match):
    with pytest.raises(FormatError, match=match) as e:
        load_gcp(_write(tmp_path, doc))
    assert "gcp.json" in str(e.value)


# --- control points in the bundle adjustment (synthetic site, pycolmap) ---------------------------

N_BASE = 27      # photos in the gcp model; the other 3 of 30 are added with add-photos


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    from sitelens.synth.photos import write_photo_site

    root = tmp_path_factory.mktemp("gcp-ba")
    write_photo_site(root / "site", seed=3, n_views=30, width=400, height=300)
    photos = sorted((root / "site" / "images").glob("*.jpg"))
    base = root / "base"
    base.mkdir()
    for p in photos[:N_BASE]:
        (base / p.name).symlink_to(p)
    # the survey of the whole site: it also names the photos of later days, not in base/
    return {"root": root, "base": base, "gcp": root / "site" / "gcp.json", "new": photos[N_BASE:],
            "truth": json.loads((root / "site" / "truth.json").read_text())}


@pytest.fixture(scope="module")
def gcp_model(site):
    from sitelens.reconstruct.pipeline import reconstruct
    from sitelens.reconstruct.sfm import SfmOptions

    return reconstruct(site["base"], site["root"] / "model", SfmOptions(max_num_features=2000, seed=1),
                       gcp_path=site["gcp"])


def _centres(rec) -> dict:
    return {rec.images[i].name: rec.images[i].projection_center() for i in rec.reg_image_ids()}


def _assert_points2d_match_database(model_dir) -> None:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir / "sparse"))
    db = pycolmap.Database.open(str(model_dir / "database.db"))
    try:
        for i in rec.reg_image_ids():
            assert rec.images[i].num_points2D() == db.num_keypoints_for_image(i), rec.images[i].name
    finally:
        db.close()


def test_a_survey_naming_photos_of_other_days_serves_todays(site, gcp_model):
    """One gcp.json for the whole project: observations in photos this folder does not hold
    are skipped, as ODM does, and listed in the report (they were an error)."""
    doc = json.loads(site["gcp"].read_text())
    named = {o["image"] for p in doc["points"] for o in p["observations"]}
    later = sorted(named - {p.name for p in site["base"].iterdir()})
    assert later
    geo = gcp_model.report["georegistration"]
    assert geo["method"] == "gcp" and geo["gcp_skipped_photos"] == later


def test_gcp_in_bundle_adjustment_places_cameras(site, gcp_model):
    from sitelens.reconstruct.georegister import EnuOrigin

    truth, rep = site["truth"], gcp_model.report
    g = rep["georegistration"]
    assert rep["images_registered"] >= N_BASE - 1
    assert g["method"] == "gcp" and g["gcp_in_ba"] is True and g["gcp_ba"]["used"] is True
    assert g["gcp_crs"] == "enu" and "control points" in rep["las_crs"]["z"]
    ba = g["gcp_ba"]
    assert g["residual_median_m"] == pytest.approx(ba["residual_median_after_m"])
    assert ba["residual_median_after_m"] <= ba["residual_median_before_m"]
    assert g["residual_median_similarity_m"] == pytest.approx(ba["residual_median_before_m"], rel=0.05)
    assert ba["observations_rejected"] == 0 and ba["observations_used"] > 3 * 3
    assert ba["tie_reproj_after_px"] < 1.0
    assert all(v["reproj_after_px"] < 2.0 for v in ba["per_point"].values())
    assert json.loads((gcp_model.model_dir / "georef.json").read_text()) == json.loads(json.dumps(g))
    cams = json.loads((gcp_model.model_dir / "cameras.json").read_text())
    mo, to = EnuOrigin(**cams["origin"]), EnuOrigin(**truth["origin"])
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in truth["views"]}
    c = to.to_enu(mo.to_wgs84(np.array([e["center_m"] for e in cams["images"]])))
    err = np.linalg.norm(c - np.array([tc[e["image"]] for e in cams["images"]]), axis=1)
    assert err.mean() / truth["scene_extent_m"] < 0.002


def test_gcp_model_keeps_database_keypoints_and_add_photos_runs(site, gcp_model, tmp_path):
    import shutil

    from testutil import add_photos   # one thread: the same model every run

    _assert_points2d_match_database(gcp_model.model_dir)
    m = tmp_path / "model"
    shutil.copytree(gcp_model.model_dir, m, symlinks=True)
    res = add_photos(m, site["new"])
    assert len(res.report["added"]) >= 2
    _assert_points2d_match_database(m)


def _edited(gcp, name: str, image: str, du_px: float | None):
    """gcp with point ``name``'s observation in ``image`` moved du_px to the right (None: dropped)."""
    from sitelens.reconstruct.gcp import ControlPoint, GcpSet

    pts = []
    for p in gcp.points:
        obs = p.observations
        if p.name == name:
            obs = tuple((n, uv if n != image else (uv[0] + du_px, uv[1])) for n, uv in obs
                        if n != image or du_px is not None)
        pts.append(ControlPoint(p.name, p.world_enu_m, obs))
    return GcpSet(gcp.path, gcp.origin, tuple(pts))


def test_wrong_observation_is_rejected_not_bending_the_model(site, gcp_model):
    import pycolmap

    from sitelens.reconstruct.gcp import adjust_to_gcps, register_to_gcp

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))      # in ENU
    gcp = load_gcp(site["gcp"])
    reg = {rec.images[i].name for i in rec.reg_image_ids()}
    p = max(gcp.points, key=lambda q: sum(n in reg for n, _ in q.observations))
    image = next(n for n, _ in p.observations if n in reg)

    def adjust(g, **kw):
        return adjust_to_gcps(rec, g, register_to_gcp(rec, g), refine_focal=gcp_model.report["refine_focal"], **kw)

    bad, dropped = _edited(gcp, p.name, image, 200.0), _edited(gcp, p.name, image, None)
    adj, ref = adjust(bad), adjust(dropped)
    assert adj.used and ref.used
    assert [(o.point, o.image) for o in adj.rejected] == [(p.name, image)] and not ref.rejected
    assert 190 < adj.rejected[0].error_px < 210
    d = adj.to_dict()
    assert d["observations_rejected"] == 1 and d["rejected"][0]["image"] == image
    assert d["per_point"][p.name]["observations"] == ref.to_dict()["per_point"][p.name]["observations"]
    a, b = _centres(adj.reconstruction), _centres(ref.reconstruction)
    assert max(np.linalg.norm(a[n] - b[n]) for n in a) < 1e-6          # as if it had not been there
    # accepted, the same observation pulls its camera (≈ 4 cm here, soft-L1 loss) and stays 10+ px off
    forced = adjust(bad, max_reproj_px=1e4)
    assert not forced.rejected and forced.reproj_after_px[p.name] > 10.0
    assert np.linalg.norm(_centres(forced.reconstruction)[image] - b[image]) > 0.01


def test_a_click_limit_widens_by_what_the_point_residual_spans(site, gcp_model):
    """A point the similarity leaves r metres off (the model bent there) reprojects up to about
    f·r/depth px from its clicks: those stay in the adjustment (a fixed 10 px turned away every
    click of a point 0.2 m off in a 5472 px drone photo from 60 m); a click farther still is a
    mis-click."""
    import pycolmap

    from sitelens.reconstruct.gcp import observation_limit_px, select_observations

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))      # in ENU
    gcp = load_gcp(site["gcp"])
    reg = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    p = max(gcp.points, key=lambda q: sum(n in reg for n, _ in q.observations))
    image = next(n for n, _ in p.observations if n in reg)
    im = reg[image]
    z = float((im.cam_from_world() * np.asarray(p.world_enu_m, float))[2])
    f = float(im.camera.mean_focal_length())
    assert observation_limit_px(im, p.world_enu_m, 10.0, 0.0) == 10.0
    lim = observation_limit_px(im, p.world_enu_m, 10.0, 0.5)
    assert lim == pytest.approx(10.0 + f * 0.5 / z) and lim > 14.0
    moved = next(q for q in _edited(gcp, p.name, image, 10.0 + (lim - 10.0) * 0.6).points if q.name == p.name)
    kept, rejected = select_observations(rec, moved, 10.0, residual_m=0.5)
    assert image in dict(kept.observations) and not rejected
    kept, rejected = select_observations(rec, moved, 10.0, residual_m=0.0)
    assert image not in dict(kept.observations) and [o.image for o in rejected] == [image]


def test_too_few_observations_keep_the_similarity_model(site, gcp_model):
    import dataclasses

    import pycolmap

    from sitelens.reconstruct.gcp import adjust_to_gcps, register_to_gcp

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))
    gcp = load_gcp(site["gcp"])
    geo = register_to_gcp(rec, gcp)
    exact = dataclasses.replace(geo, per_item_residual_m={n: 0.0 for n in geo.per_item_residual_m})
    adj = adjust_to_gcps(rec, gcp, exact, refine_focal=False, max_reproj_px=1e-3)
    assert not adj.used and adj.reconstruction is None and "control points keep" in adj.reason
    d = adj.to_dict()
    assert d["used"] is False and d["observations_used"] == 0 and d["observations_rejected"] > 10


def test_pipeline_keeps_similarity_model_when_ba_is_not_used(site, gcp_model, monkeypatch):
    import dataclasses

    import pycolmap

    from sitelens.reconstruct import pipeline
    from sitelens.reconstruct.gcp import adjust_to_gcps, register_to_gcp

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))
    gcp = load_gcp(site["gcp"])
    geo = register_to_gcp(rec, gcp)

    def refuse(*a, **k):
        return dataclasses.replace(adjust_to_gcps(*a, **k), used=False, reconstruction=None, reason="worse")

    monkeypatch.setattr(pipeline, "adjust_to_gcps", refuse)
    out, doc = pipeline._gcp_bundle_adjust(rec, gcp, geo, geo.to_dict(), False)
    assert out is rec and doc["gcp_in_ba"] is False and doc["gcp_ba"]["reason"] == "worse"
    assert doc["residual_median_m"] == geo.to_dict()["residual_median_m"]


def test_check_points_are_reported_apart_and_never_fitted(site, tmp_path, capsys):
    from sitelens.cli import main

    doc = json.loads(site["gcp"].read_text())
    checks = [p["name"] for p in doc["points"][::3]]
    for p in doc["points"]:
        p["check"] = p["name"] in checks
    (tmp_path / "gcp.json").write_text(json.dumps(doc))
    g = load_gcp(tmp_path / "gcp.json")
    assert [p.name for p in g.checks] == checks and len(g.control) == len(doc["points"]) - len(checks)
    assert main(["reconstruct", str(site["base"]), "--out", str(tmp_path / "model"), "--max-features", "2000",
                 "--gcp", str(tmp_path / "gcp.json")]) == 0
    out = capsys.readouterr().out
    assert "control points in the bundle adjustment" in out and "check points: " in out, out
    geo = json.loads((tmp_path / "model" / "report.json").read_text())["georegistration"]
    assert geo["gcp_in_ba"] is True
    assert not set(checks) & set(geo["per_item_residual_m"]) and not set(checks) & set(geo["gcp_ba"]["per_point"])
    cp = geo["check_points"]
    seen = set(cp["residual_m"]) | set(cp["not_triangulated"])
    assert seen == set(checks) and len(cp["residual_m"]) >= 3
    # independent of the fit, and centimetre-level on this synthetic site (corners surveyed exactly,
    # clicked with 0.5 px noise)
    assert cp["median_m"] < 0.05 and cp["rmse_m"] < 0.05             # measured 2.0 cm and 2.0 cm
    assert cp["median_m"] < 1.2 * cp["median_similarity_m"]          # similarity alone: 3.0 cm


def test_a_control_point_left_with_one_observation_stays_out_of_the_adjustment(site, gcp_model):
    """COLMAP's bundle adjustment takes no point seen once: such a control point is left out,
    and the others still adjust the model (before, the whole adjustment failed on it)."""
    import pycolmap

    from sitelens.reconstruct.gcp import adjust_to_gcps, register_to_gcp

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))
    gcp = load_gcp(site["gcp"])
    reg = {rec.images[i].name for i in rec.reg_image_ids()}
    p = max(gcp.points, key=lambda q: sum(n in reg for n, _ in q.observations))
    seen = [n for n, _ in p.observations if n in reg]
    geo = register_to_gcp(rec, gcp)                # aligned with all observations as they are
    one = gcp
    for image in seen[2:]:                         # two observations left, one of them 60 px off:
        one = _edited(one, p.name, image, None)    # rejected, which leaves the point seen once
    one = _edited(one, p.name, seen[1], 60.0)
    adj = adjust_to_gcps(rec, one, geo, refine_focal=gcp_model.report["refine_focal"])
    assert [(o.point, o.image) for o in adj.rejected] == [(p.name, seen[1])]
    assert adj.used, adj.reason
    assert p.name not in adj.reproj_after_px and len(adj.reproj_after_px) >= 3
    assert adj.to_dict()["left_out"] == {p.name: "seen in one photo only (the bundle adjustment takes no point "
                                                 "seen once)"}                        # listed, not dropped


def test_control_points_surveyed_at_one_spot_are_refused(site, gcp_model):
    import pycolmap

    from sitelens.reconstruct.gcp import ControlPoint, GcpSet, register_to_gcp

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))
    gcp = load_gcp(site["gcp"])
    same = GcpSet(gcp.path, gcp.origin, tuple(ControlPoint(p.name, np.zeros(3), p.observations) for p in gcp.points))
    geo = register_to_gcp(rec, same)
    assert geo.method == "none" and "coincide" in geo.reason       # was: scale 0, a NaN model


def test_a_survey_with_east_and_north_swapped_is_refused(site, gcp_model):
    """A mirrored survey fits no similarity: a few points agreeing by chance (7 of 18 in the
    bad-input test) must not georeference the model."""
    import pycolmap

    from sitelens.reconstruct.gcp import ControlPoint, GcpSet, register_to_gcp

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))
    gcp = load_gcp(site["gcp"])
    swapped = GcpSet(gcp.path, gcp.origin, tuple(ControlPoint(p.name, np.asarray(p.world_enu_m)[[1, 0, 2]],
                                                              p.observations) for p in gcp.points))
    geo = register_to_gcp(rec, swapped)
    assert geo.method == "none" and "upside down" in geo.reason, geo.reason


def test_fixes_without_any_altitude_are_tilted_by_the_horizons_where_they_can(site, gcp_model):
    """The control-point model is in ENU to centimetres: its photos' GPS fixes, stripped of their
    altitude, align it again east/north only, tilted by the horizons of photos that face every
    way round the site (``horizons_fix_tilt``), about as level as with their altitudes (measured
    0.83° against 0.85°: the photos' GPS and horizons, not the heights, limit it here; a slope,
    which the made-up heights flattened, is in test_georegister)."""
    import pycolmap

    from sitelens.io.exif import read_photo_meta
    from sitelens.reconstruct.georegister import (cameras_horizon_model, cameras_up_model, horizons_fix_tilt,
                                                  register_to_gps)

    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))      # in ENU
    ids = sorted(rec.reg_image_ids())
    rots = [rec.images[i].cam_from_world().rotation.matrix() for i in ids]
    assert horizons_fix_tilt(cameras_horizon_model(rots), cameras_up_model(rots))
    fixes = {}
    for i in ids:
        m = read_photo_meta(site["base"] / rec.images[i].name)
        fixes[rec.images[i].name] = (m.lat_deg, m.lon_deg, None)
    g = register_to_gps(rec, fixes)
    R = g.alignment.enu_from_model[:3, :3] / g.alignment.scale
    tilt = float(np.degrees(np.arccos(np.clip(R[2, 2], -1, 1))))     # the model's up against ENU up
    assert tilt < 1.5, tilt
    assert "no heights" in " ".join(g.alignment.notes) and g.heights_relative
    c = np.array([g.alignment.apply(rec.images[i].projection_center()[None])[0] for i in ids])
    assert abs(float(np.median(c[:, 2]))) < 1e-6                    # heights relative: cameras at 0 m


def test_control_points_on_one_line_are_levelled_by_the_photos_up(site, gcp_model, caplog):
    """Control points along one kerb fix no turn about it: the free similarity turned the model
    66° about the line (camera centres 20 m off, residuals 1 mm, exit 0). The photos' up direction
    levels it, as a straight GPS walk is levelled, and a warning asks for a point off the line."""
    import pycolmap

    from sitelens.reconstruct.gcp import ControlPoint, GcpSet, register_to_gcp

    enu = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))     # the model is in ENU
    truth = _centres(enu)
    line = [np.array([x, 0.0, 0.0]) for x in (-15.0, -5.0, 5.0, 15.0)]
    points = []
    for k, X in enumerate(line):
        obs = []
        for i in enu.reg_image_ids():
            im = enu.images[i]
            if (im.cam_from_world() * X)[2] <= 0.5:
                continue
            uv = enu.cameras[im.camera_id].img_from_cam(im.cam_from_world() * X)
            if uv is not None and 5 < uv[0] < 395 and 5 < uv[1] < 295:
                obs.append((im.name, (float(uv[0]), float(uv[1]))))
        points.append(ControlPoint(f"K{k}", X, tuple(obs)))
    assert all(len(p.observations) >= 3 for p in points)
    rec = pycolmap.Reconstruction(str(gcp_model.model_dir / "sparse"))
    turn = pycolmap.Rotation3d(np.array([0.3, -0.5, 0.7]) / np.linalg.norm([0.3, -0.5, 0.7]) * 0.9)
    rec.transform(pycolmap.Sim3d(0.37, turn, np.array([4.0, -2.0, 9.0])))   # a model frame that is not ENU
    gcp = load_gcp(site["gcp"])
    with caplog.at_level("WARNING"):
        geo = register_to_gcp(rec, GcpSet(gcp.path, gcp.origin, tuple(points)))
    assert geo.method == "gcp" and geo.alignment.method == "levelled_4dof"
    moved = _centres(rec)
    err = [np.linalg.norm(geo.alignment.apply(moved[n][None])[0] - truth[n]) for n in truth]
    assert np.mean(err) < 0.5, np.mean(err)         # 20 m with the free fit
    assert "lie on one line: the turn" in caplog.text and "control points nearly collinear" in " ".join(geo.alignment.notes)


def test_the_summary_names_fixes_left_out_and_the_fits_notes(tmp_path, monkeypatch, capsys):
    """A photo whose GPS was 100 km off showed only as '11/11 inliers' of 12 registered; the
    fit's notes (points on one line) were in report.json alone."""
    import types

    import sitelens.reconstruct.pipeline as pipeline
    from sitelens.cli import main

    report = {"images_registered": 12, "images_total": 12, "points": 900, "mean_reprojection_error_px": 0.5,
              "mean_track_length": 3.0, "seconds_per_stage": {"map": 1.0}, "unregistered": [],
              "georegistration": {"method": "gps", "residual_median_m": 2.9, "inliers": 11, "pairs": 12,
                                  "outliers": ["view_003.jpg"], "per_item_residual_m": {"view_003.jpg": 99812.4},
                                  "notes": ["camera positions nearly collinear: model levelled by the cameras' up direction"]}}
    monkeypatch.setattr(pipeline, "reconstruct", lambda *a, **k: types.SimpleNamespace(model_dir=tmp_path / "m",
                                                                                      report=report))
    (tmp_path / "p").mkdir()
    assert main(["reconstruct", str(tmp_path / "p"), "--out", str(tmp_path / "m")]) == 0
    out = capsys.readouterr().out
    assert "GPS fix left out of the georegistration: view_003.jpg (99812.4 m off the fit)" in out
    assert "georegistration note: camera positions nearly collinear" in out


@pytest.mark.parametrize("two_way", [False, True])
def test_control_points_along_a_corridor_under_nadir_photos_keep_the_free_fit(two_way):
    """Nadir drone photos' tops lie in the horizontal: taken for 'up', they refused a corridor
    survey (lanes flown one way: 'control points disagree') or turned it 31 m off (lanes flown
    both ways); the points themselves fix the turn (the free fit: centres exact)."""
    import pycolmap

    from sitelens.reconstruct.gcp import ControlPoint, GcpSet, register_to_gcp
    from sitelens.reconstruct.georegister import EnuOrigin

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "PINHOLE", 800.0, 1000, 750))
    truth, iid = {}, 1
    for y, heading in ((0.0, 1), (8.0, -1 if two_way else 1)):
        for x in np.arange(-60, 61, 10.0):
            zc, yc = np.array([0, 0, -1.0]), np.array([-heading, 0, 0.0])   # looking down, top along the lane
            R = np.column_stack([np.cross(yc, zc), yc, zc]).T
            C = np.array([x, y, 40.0])
            im = pycolmap.Image(name=f"i{iid:03d}.jpg", camera_id=1, image_id=iid)
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C))
            truth[im.name], iid = C, iid + 1
    rng = np.random.default_rng(0)
    line = [np.array([x, 4.0 + rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5)]) for x in (-50, -25, 0, 25, 50)]
    points = []
    for k, X in enumerate(line):
        obs = [(rec.images[i].name, tuple(float(v) for v in uv)) for i in rec.reg_image_ids()
               if (uv := rec.cameras[1].img_from_cam(rec.images[i].cam_from_world() * X)) is not None
               and 0 < uv[0] < 1000 and 0 < uv[1] < 750]
        points.append(ControlPoint(f"G{k}", X, tuple(obs)))
    rec.transform(pycolmap.Sim3d(0.37, pycolmap.Rotation3d(np.array([0.3, -0.5, 0.7]) * 0.9 / np.linalg.norm([0.3, -0.5, 0.7])),
                                 np.array([4.0, -2.0, 9.0])))
    geo = register_to_gcp(rec, GcpSet(Path("g.json"), EnuOrigin(55.7, 13.2, 0.0), tuple(points)))
    assert geo.method == "gcp", geo.reason
    err = [np.linalg.norm(geo.alignment.apply(rec.images[i].projection_center()[None])[0] - truth[rec.images[i].name])
           for i in rec.reg_image_ids()]
    assert max(err) < 0.01, max(err)
