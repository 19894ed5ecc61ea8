"""The synthetic facade scene: its truth is self-consistent, it is deterministic, the CLI writes it."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import InputError
from sitelens.geo.homography import apply_homography, fit_homography, is_degenerate
from sitelens.synth import FacadeScene, synth_facade
from sitelens.synth.flight import (R_world_from_cam, attitude_from_R, enu_to_geodetic, geodetic_to_enu,
                                   telemetry_errors)

FRAMES = 8
SIZE = (640, 360)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> FacadeScene:
    return synth_facade(tmp_path_factory.mktemp("synth") / "scene", seed=3, frames=FRAMES, size=SIZE, progress=False)


def _load(p: Path):
    return json.loads(p.read_text())


def test_layout_on_disk(scene: FacadeScene):
    s = _load(scene.scene)
    for key in ("px_per_m", "drawing", "geo", "camera", "fps", "frames", "references", "markers", "telemetry", "seed", "texture"):
        assert key in s
    assert len(scene.frames) == FRAMES and all(f.is_file() for f in scene.frames)
    assert 6 <= len(scene.references) <= 10
    cam = _load(scene.camera)
    img = cv2.imread(str(scene.frames[0]))
    assert img.shape == (SIZE[1], SIZE[0], 3) and (cam["width"], cam["height"]) == SIZE
    drawing = cv2.imread(str(scene.drawing))
    assert drawing.shape[:2] == (700, 1200)          # 24 m × 14 m at 50 px/m
    assert not list(scene.root.parent.glob(".scene.*")), "temporary folder left behind"


def test_homography_maps_main_plane_eval_points_exactly(scene: FacadeScene):
    truth = _load(scene.truth)
    n_main = 0
    for f in truth["frames"]:
        H = np.array(f["H_drawing_from_frame"])
        K = np.array(f["K"])
        R = np.array(f["R_cam_from_world"])
        t = np.array(f["t_cam_from_world"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.allclose(-R.T @ t, f["center_enu_m"], atol=1e-6)
        pts = [e for e in f["eval_points"] if e["on_main_plane"]]
        n_main += len(pts)
        if pts:
            px = np.array([e["px"] for e in pts])
            dm = np.array([e["drawing_m"] for e in pts])
            assert np.abs(apply_homography(H, px) - dm).max() < 1e-6
        # off-plane points (relief, windows, ground) are not where the main-plane homography says
        off = [e for e in f["eval_points"] if e["drawing_m"] is not None and not e["on_main_plane"] and abs(e["depth_m"]) > 0.05]
        for e in off:
            assert np.linalg.norm(apply_homography(H, np.array([e["px"]]))[0] - e["drawing_m"]) > 1e-4
        # the truth pose projects the drawing plane as H says
        geo = _load(scene.scene)["geo"]
        az = np.radians(geo["azimuth_deg"])
        a = np.array([np.sin(az), np.cos(az), 0.0])
        for e in pts[:5]:
            X = e["drawing_m"][0] * a + e["drawing_m"][1] * np.array([0, 0, 1.0])
            x = K @ (R @ X + t)
            assert np.allclose(x[:2] / x[2], e["px"], atol=1e-6)
    assert n_main > 100


def test_markers_project_consistently(scene: FacadeScene):
    truth = _load(scene.truth)
    markers = {m["id"]: np.array(m["corners_drawing_m"]) for m in _load(scene.markers)["markers"]}
    ids = truth["markers"]["reference_ids"] + truth["markers"]["test_ids"]
    assert sorted(ids) == sorted(markers) and len(truth["markers"]["reference_ids"]) == 8 * len(truth["markers"]["clusters"])
    seen = 0
    for f in truth["frames"]:
        H_fd = np.linalg.inv(np.array(f["H_drawing_from_frame"]))
        for m in f["markers_visible"]:
            c = np.array(m["corners_px"])
            assert np.abs(apply_homography(H_fd, markers[m["id"]]) - c).max() < 1e-6
            assert (c >= 0).all() and (c[:, 0] < SIZE[0]).all() and (c[:, 1] < SIZE[1]).all()
            seen += 1
    assert seen > 0
    assert any(not f["markers_visible"] for f in truth["frames"]) or FRAMES < 8


def test_rendered_markers_are_detected_where_truth_says(scene: FacadeScene):
    truth = _load(scene.truth)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters())
    p = det.getDetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det.setDetectorParameters(p)
    errs = []
    unlisted = []
    for f in truth["frames"]:
        vis = {m["id"]: np.array(m["corners_px"]) for m in f["markers_visible"]}
        corners, ids, _ = det.detectMarkers(cv2.imread(str(scene.root / f["frame"]), cv2.IMREAD_GRAYSCALE))
        for i, c in zip([] if ids is None else ids.ravel(), corners):
            if int(i) in vis:
                errs.append(np.linalg.norm(c.reshape(4, 2) - vis[int(i)], axis=1))
            else:   # a marker whose edge touches an occluder (truth is conservative) or a mis-decoded one
                unlisted.append((f["frame"], int(i)))
    e = np.concatenate(errs)
    assert len(unlisted) <= max(1, len(errs) // 20), unlisted
    assert len(e) >= 40
    assert np.median(e) < 0.8 and np.percentile(e, 95) < 2.5   # pixels, with blur, noise and JPEG


def test_reference_pairs_carry_click_noise(scene: FacadeScene):
    for img, pairs_path in scene.references:
        pairs = _load(pairs_path)
        assert len(pairs) >= 8
        px = np.array([q["px"] for q in pairs])
        dm = np.array([q["drawing_m"] for q in pairs])
        assert not is_degenerate(px) and not is_degenerate(dm)
        fit = fit_homography(dm, px)
        rms = float(np.sqrt(np.mean(fit.residuals ** 2)))
        dof = 1.0 - 8.0 / (2 * len(pairs))      # a fitted homography absorbs 8 of the 2N degrees of freedom
        assert 0.35 < rms / (0.7 * np.sqrt(2 * dof)) < 1.8, f"{pairs_path.name}: rms {rms:.3f} px"
        assert cv2.imread(str(img)) is not None


def test_telemetry_files_agree_with_truth(scene: FacadeScene):
    truth = _load(scene.truth)
    geo = _load(scene.scene)["geo"]
    lines = scene.csv.read_text().splitlines()
    assert lines[0] == "frame,t_s,lat,lon,abs_alt_m,rel_alt_m,gimbal_yaw_deg,gimbal_pitch_deg,gimbal_roll_deg"
    rows = [list(map(float, l.split(","))) for l in lines[1:]]
    assert len(rows) == FRAMES
    srt = scene.srt.read_text()
    assert srt.count("FrameCnt: ") == FRAMES and "[latitude: " in srt and "[rel_alt: " in srt and "gb_yaw: " in srt
    for r, f in zip(rows, truth["frames"]):
        enu = geodetic_to_enu(np.array([[r[2], r[3], r[4]]]), geo["lat"], geo["lon"], geo["alt"])[0]
        err = enu - np.array(f["center_enu_m"])
        assert np.hypot(err[0], err[1]) < 6.0 and abs(err[2]) < 2.0
        assert abs((r[6] - f["yaw_deg"] + 180) % 360 - 180) < 5.0


def test_gps_error_statistics():
    t = np.arange(600) / 5.0
    e = telemetry_errors(np.random.default_rng(1), t, tau_s=20.0)
    h = np.sqrt(np.mean(np.sum(e.enu_m[:, :2] ** 2, axis=1)))
    v = np.sqrt(np.mean(e.enu_m[:, 2] ** 2))
    assert abs(h - 1.5) < 1e-9 and 0.2 <= v <= 0.5
    # temporally correlated: neighbouring samples nearly equal, far ones not
    assert np.corrcoef(e.enu_m[:-1, 0], e.enu_m[1:, 0])[0, 1] > 0.95
    assert np.std(np.diff(e.enu_m[:, 0])) < 0.2


def test_geodesy_and_attitude_round_trip():
    enu = np.array([[10.0, -20.0, 5.0], [0.0, 0.0, 0.0], [300.0, 150.0, -2.0]])
    lla = enu_to_geodetic(enu, 55.7, 13.19, 60.0)
    assert np.allclose(geodetic_to_enu(lla, 55.7, 13.19, 60.0), enu, atol=1e-6)
    assert abs(lla[0, 0] - 55.7 - (-20.0 / 111_300)) < 2e-6
    for ypr in ((67.0, -10.0, 2.0), (337.0, 25.0, -3.0), (190.0, -80.0, 0.0)):
        R = R_world_from_cam(*ypr)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.allclose(attitude_from_R(R), ypr, atol=1e-9)
    # yaw 0, pitch 0: looking north, camera x east, y down
    R = R_world_from_cam(0.0, 0.0, 0.0)
    assert np.allclose(R[:, 2], [0, 1, 0]) and np.allclose(R[:, 0], [1, 0, 0]) and np.allclose(R[:, 1], [0, 0, -1])
    # positive roll turns the camera's x (right) towards its old y (down): clockwise seen from behind
    assert R_world_from_cam(0.0, 0.0, 10.0)[2, 0] < 0


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_deterministic_and_cli(tmp_path: Path, capsys):
    a = synth_facade(tmp_path / "api", seed=5, frames=3, size=(320, 180), progress=False)
    rc = main(["synth", "facade", str(tmp_path / "cli"), "--seed", "5", "--frames", "3", "--size", "320x180", "--json"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["frames"] == 3 and Path(printed["root"]) == (tmp_path / "cli").resolve()
    assert _load(a.scene) == _load(tmp_path / "cli" / "scene.json")
    assert _digest(a.root) == _digest(tmp_path / "cli")


def test_bad_input(tmp_path: Path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(InputError, match="not an empty folder"):
        synth_facade(tmp_path / "full", frames=2, size=(160, 96))
    with pytest.raises(InputError, match="--frames"):
        synth_facade(tmp_path / "a", frames=1)
    assert main(["synth", "facade", str(tmp_path / "b"), "--texture", str(tmp_path / "nope")]) == 2
    assert "--texture" in capsys.readouterr().err
    empty = tmp_path / "empty_photos"
    empty.mkdir()
    assert main(["synth", "facade", str(tmp_path / "c"), "--frames", "2", "--size", "160x96", "--texture", str(empty)]) == 2
    assert "no .jpg" in capsys.readouterr().err
    assert not (tmp_path / "c").exists() and not list(tmp_path.glob(".c.*"))


def test_texture_folder_and_other_seed(scene: FacadeScene, tmp_path: Path):
    from sitelens.synth.texture_atlas import TEXTURE_DIR

    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted(TEXTURE_DIR.glob("stone_*.jpg"))[:2]:
        (photos / p.name).write_bytes(p.read_bytes())
    s = synth_facade(tmp_path / "s", seed=4, frames=2, size=(160, 96), texture=photos, progress=False)
    d = synth_facade(tmp_path / "d", seed=4, frames=2, size=(160, 96), progress=False)
    assert _load(s.scene)["texture"] == str(photos.resolve()) and _load(d.scene)["texture"] == "default"
    a = cv2.imread(str(s.references[0][0])).astype(float)
    b = cv2.imread(str(d.references[0][0])).astype(float)
    assert np.abs(a - b).mean() > 3.0          # the wall looks different ...
    assert _load(s.truth)["frames"][0]["H_drawing_from_frame"] == _load(d.truth)["frames"][0]["H_drawing_from_frame"]
    assert cv2.imread(str(d.frames[0])).shape == (96, 160, 3)
    # another seed flies another path (frame 0 is at t = 0 in both)
    c3 = np.array(_load(scene.truth)["frames"][0]["center_enu_m"])
    c4 = np.array(_load(d.truth)["frames"][0]["center_enu_m"])
    assert np.linalg.norm(c3 - c4) > 0.01
