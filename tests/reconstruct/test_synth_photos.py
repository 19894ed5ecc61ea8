"""Synthetic photo site: renderer geometry, EXIF/truth files, and SfM accuracy against the truth."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.io.exif import read_photo_meta
from sitelens.reconstruct.georegister import EnuOrigin
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions
from sitelens.synth.photos import Quad, SiteRenderer, look_at, site_quads, write_photo_site


def test_renderer_depth_matches_projection():
    rng = np.random.default_rng(0)
    quads = site_quads(rng)
    r = SiteRenderer(quads, 0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    wall = next(q for q in quads if q.texture == "facade_brick_lund12.jpg")
    X = wall.corners[0] + 0.3 * (wall.corners[1] - wall.corners[0]) + [0, 0, 5.0]   # building 2's south wall
    c = np.array([X[0] + 8.0, -25.0, 2.0])          # east of building 3, which would hide it
    R = look_at(c, X + [0.0, 0.0, 0.3])
    t = -R @ c
    rgb, depth = r.render(K, R, t, 320, 240)
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
    xc = R @ X + t
    u, v = (K @ xc)[:2] / xc[2]
    assert 0 <= u < 320 and 0 <= v < 240
    # the pixel whose centre is nearest the projection sees the wall at the projected depth
    d = depth[int(v), int(u)]
    assert d == pytest.approx(xc[2], rel=0.03)


def test_bad_arguments(tmp_path):
    with pytest.raises(InputError, match="views"):
        write_photo_site(tmp_path / "x", n_views=2)
    for sigma in (-1.0, float("nan")):
        with pytest.raises(InputError, match="--gps-sigma-m: a GPS noise σ of 0 m or more"):
            write_photo_site(tmp_path / "x", gps_sigma_m=sigma)


def test_a_portrait_site_states_its_focal_length_rightly(tmp_path):
    """The sensor's 6.4 mm lie along the photo's longer side, as the EXIF reader takes them: a
    portrait site's focal was written a third too long (272 px for 204), and reconstruct held it."""
    s = write_photo_site(tmp_path / "p", seed=2, n_views=3, width=240, height=320)
    truth = json.loads(open(s["truth"]).read())
    m = read_photo_meta(s["images"] + "/" + truth["views"][0]["image"])
    assert m.focal_px == pytest.approx(truth["camera"]["fx"], rel=1e-3) and m.focal_source == "exif_sensor_table"


def test_the_same_seed_writes_the_same_site(tmp_path):
    """Photos, truth.json (with the plan's GlobalIds), schedule.csv and plan.ifc alike, byte for
    byte; another seed another plan (ifcopenshell drew random GlobalIds and stamped the time)."""
    a = write_photo_site(tmp_path / "a", seed=4, n_views=3, width=96, height=64)
    b = write_photo_site(tmp_path / "b", seed=4, n_views=3, width=96, height=64)
    c = write_photo_site(tmp_path / "c", seed=5, n_views=3, width=96, height=64)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert {"truth.json", "schedule.csv", "plan.ifc"} <= {str(f) for f in files}
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    ga = [e["guid"] for e in json.loads(open(a["truth"]).read())["plan"]["elements"]]
    gc = [e["guid"] for e in json.loads(open(c["truth"]).read())["plan"]["elements"]]
    assert len(set(ga)) == len(ga) and not set(ga) & set(gc)
    assert b and "2026-05-04T09:00:00" in (tmp_path / "a" / "plan.ifc").read_text()[:2000]


@pytest.mark.parametrize("w, h", [(64, 48), (48, 64), (2000, 64)])
def test_a_size_reconstruct_would_not_read_is_refused(tmp_path, w, h):
    with pytest.raises(InputError, match=r"--width/--height: at least 64 pixels each and at most 20:1"):
        write_photo_site(tmp_path / "x", n_views=3, width=w, height=h)
    assert not (tmp_path / "x").exists()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "site"
    s = write_photo_site(out, seed=3, n_views=30, width=400, height=300, gps_sigma_m=2.0)
    return s


def test_files_and_exif(site):
    truth = json.loads(open(site["truth"]).read())
    assert len(truth["views"]) == 30 and site["control_points"] >= 3
    v = truth["views"][5]
    m = read_photo_meta(site["images"] + "/" + v["image"])
    assert m.focal_px == pytest.approx(truth["K"][0][0]) and m.focal_source == "exif_sensor_table"
    assert m.lat_deg == pytest.approx(v["gps_lat"], abs=1e-8) and m.capture_time.startswith("2026-05-04")
    o = EnuOrigin(**truth["origin"])
    gps = o.to_enu([[m.lat_deg, m.lon_deg, m.alt_m]])[0]
    assert np.linalg.norm(gps - v["center_enu_m"]) == pytest.approx(v["gps_error_m"], abs=0.01)
    R = np.array(v["R_cam_from_world"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def _centre_error(model, truth) -> np.ndarray:
    cams = json.loads((model / "cameras.json").read_text())
    mo, to = EnuOrigin(**cams["origin"]), EnuOrigin(**truth["origin"])
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in truth["views"]}
    c = to.to_enu(mo.to_wgs84(np.array([e["center_m"] for e in cams["images"]])))
    return np.linalg.norm(c - np.array([tc[e["image"]] for e in cams["images"]]), axis=1)


def test_reconstruct_accuracy_gps_and_gcp(site, tmp_path):
    from pathlib import Path

    import pycolmap

    from sitelens.reconstruct.gcp import load_gcp, register_to_gcp

    truth = json.loads(open(site["truth"]).read())
    ext = truth["scene_extent_m"]
    opts = SfmOptions(max_num_features=2000, seed=1)
    g = reconstruct(Path(site["images"]), tmp_path / "gps", opts)
    assert g.report["images_registered"] >= 27                       # ≥ 90 % of 30
    assert g.report["georegistration"]["method"] == "gps"
    assert g.report["mean_reprojection_error_px"] < 1.0
    err = _centre_error(tmp_path / "gps", truth)
    assert err.mean() / ext < 0.02         # σ 2 m / 3 m GPS, 30 photos: 1.32 % measured (benchmark: 36 views)
    assert g.report["georegistration"]["fit"] == "sim3_upright"
    # against the limit of GPS alignment itself: the true centres aligned to the same noisy fixes
    from sitelens.reconstruct.georegister import align_similarity
    o = EnuOrigin(**truth["origin"])
    tc = np.array([v["center_enu_m"] for v in truth["views"]])
    fixes = o.to_enu(np.array([[v["gps_lat"], v["gps_lon"], v["gps_alt"]] for v in truth["views"]]))
    exact = align_similarity(tc, fixes, threshold_m=15.0,
                             x_axes_model=np.array([np.array(v["R_cam_from_world"])[0] for v in truth["views"]]))
    floor = np.linalg.norm(exact.apply(tc) - tc, axis=1).mean()
    assert err.mean() < 1.15 * floor + 0.05    # the SfM adds (almost) nothing to the GPS-limited error
    # control points: triangulated in the (GPS-aligned) model, then a similarity onto the survey
    rec = pycolmap.Reconstruction(str(tmp_path / "gps" / "sparse"))
    gcp = load_gcp(Path(site["gcp"]))
    reg = register_to_gcp(rec, gcp, known_images={v["image"] for v in truth["views"]})
    assert reg.method == "gcp" and reg.alignment.inliers.sum() >= 3
    assert reg.alignment.residual_median_m < 0.1
    cams = json.loads((tmp_path / "gps" / "cameras.json").read_text())
    mo = EnuOrigin(**cams["origin"])
    to = EnuOrigin(**truth["origin"])
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in truth["views"]}
    names = [rec.images[i].name for i in rec.reg_image_ids()]
    c_model = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()])
    c = to.to_enu(gcp.origin.to_wgs84(reg.alignment.apply(c_model)))
    err_c = np.linalg.norm(c - np.array([tc[n] for n in names]), axis=1)
    assert err_c.mean() / ext < 0.002 and err_c.mean() < err.mean()
    assert mo.lat_deg == pytest.approx(to.lat_deg, abs=1e-3)


def test_cli_synth_photos_json(tmp_path, capsys):
    from sitelens.cli import main

    assert main(["synth", "photos", str(tmp_path / "s"), "--seed", "2", "--views", "3", "--width", "96",
                 "--height", "72", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["views"] == 3 and len(list((tmp_path / "s" / "images").glob("*.jpg"))) == 3


def test_two_photos_make_a_two_view_model(site, tmp_path):
    """Two photos 12° apart round the site: a model of both (every track is a two-view track,
    which COLMAP's triangulator leaves out by default), not "no model"; too few for a GPS fit."""
    two = tmp_path / "two"
    two.mkdir()
    for n in ("view_000.jpg", "view_001.jpg"):
        (two / n).symlink_to(os.path.join(site["images"], n))
    r = reconstruct(two, tmp_path / "model", SfmOptions(max_num_features=2000, seed=1)).report
    assert r["images_registered"] == 2 and r["points"] > 30 and r["mean_track_length"] == 2.0
    assert r["georegistration"]["method"] == "none" and "need 3" in r["georegistration"]["reason"]
    # a photo of another place beside them: the same two-view model, the stray listed (it made
    # the pair fail, said to have "too little parallax")
    from testutil import PHOTOS_SMALL
    (two / "lund05.jpg").symlink_to(PHOTOS_SMALL / "05.jpg")
    r = reconstruct(two, tmp_path / "model3", SfmOptions(max_num_features=2000, seed=1)).report
    assert r["images_registered"] == 2 and r["images_total"] == 3 and r["mean_track_length"] == 2.0
    assert [u["image"] for u in r["unregistered"]] == ["lund05.jpg"]
    assert r["unregistered"][0]["reason"].startswith("no verified matches"), r["unregistered"]


def test_sequential_matching_goes_by_capture_time_not_name(site, tmp_path):
    """Two devices' names interleave the loop (cam_a_00, cam_a_02, …, cam_b_01, …): each photo
    is matched with the next five *taken* (12° to 60° on round the site) and the 8th and 16th,
    never with its name neighbours, and the loop registers."""
    import pycolmap

    from sitelens.reconstruct.sfm import sequential_pairs

    photos = tmp_path / "photos"
    photos.mkdir()
    views = sorted(os.listdir(site["images"]))
    names = [f"cam_{'ab'[k % 2]}_{k:02d}.jpg" for k in range(len(views))]
    for v, n in zip(views, names):
        (photos / n).symlink_to(os.path.join(site["images"], v))
    opts = SfmOptions(max_num_features=2000, seed=1, matcher="sequential", sequential_overlap=5)
    r = reconstruct(photos, tmp_path / "model", opts).report
    assert r["matcher"] == "sequential" and r["images_registered"] >= 0.95 * len(names), r["unregistered"]
    db = pycolmap.Database.open(str(tmp_path / "model" / "database.db"))
    try:
        name = {i.image_id: i.name for i in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    matched = {frozenset(name[i] for i in pycolmap.pair_id_to_image_pair(p)) for p in pair_ids}
    assert matched <= {frozenset(p) for p in sequential_pairs(names, 5)} and len(matched) >= len(names)
    assert frozenset(("cam_a_00.jpg", "cam_a_06.jpg")) not in matched       # name neighbours, 6 taken apart


def test_renderer_depth_is_camera_z_across_the_image():
    """A camera square-on to a wall 10 m away sees it at depth 10 m in every pixel; the corner
    pixels read the ray's length (14.1 m at this field of view) before."""
    wall = Quad(np.array([[-100, 10, -100], [100, 10, -100], [100, 10, 100], [-100, 10, 100]], float), None,
                np.zeros((4, 2)))
    r = SiteRenderer([wall], 0)
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])        # looking north (+y), image up = +z
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    _, depth = r.render(K, R, np.zeros(3), 320, 240)
    assert np.isfinite(depth).all() and np.abs(depth - 10.0).max() < 1e-3
