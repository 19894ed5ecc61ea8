"""Fiducial registration: exact synthetic renderings and real photos of printed ArUco markers."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.geo.homography import apply_homography
from sitelens.io.markers import MarkerMap, marker_map_from_json
from sitelens.register.fiducial import FiducialConf, detect_markers, frame_grid, localize_fiducial

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "aruco"
DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def board_map(nx: int = 4, ny: int = 3, size: float = 0.3, gap: float = 0.25, first_id: int = 0) -> MarkerMap:
    """Markers in a grid on a drawing (metres, y up), corners TL, TR, BR, BL."""
    markers = []
    for j in range(ny):
        for i in range(nx):
            x0, y1 = 0.2 + i * (size + gap), 0.2 + (ny - 1 - j) * (size + gap) + size
            markers.append({"id": first_id + j * nx + i,
                            "corners_drawing_m": [[x0, y1], [x0 + size, y1], [x0 + size, y1 - size], [x0, y1 - size]]})
    return marker_map_from_json({"dictionary": "DICT_4X4_50", "markers": markers}, "test-board")


def render(mm: MarkerMap, H_frame_from_drawing: np.ndarray, size=(960, 540), ss: int = 4, noise: float = 2.0,
           blur: float = 0.6, seed: int = 0) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Markers (with a one-cell white margin) on a textured grey wall, warped at ``ss``× resolution
    with ``cv2.warpPerspective``, area-downsampled, blurred and noised. Returns the uint8 image and
    the exact corner pixels (pixel centres at integer coordinates)."""
    w, h = size
    rng = np.random.default_rng(seed)
    tex = cv2.resize(rng.normal(0, 20, (h // 16 + 1, w // 16 + 1)).astype(np.float32), (w * ss, h * ss),
                     interpolation=cv2.INTER_CUBIC)
    hi = np.clip(170 + tex, 0, 255)
    A = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1]])  # low-res px → high-res px
    cell = 24
    truth = {}
    for mid, q in mm.corners_drawing_m.items():
        M = (DICT.markerSize + 2) * cell
        img = cv2.copyMakeBorder(DICT.generateImageMarker(mid, M, borderBits=1), cell, cell, cell, cell,
                                 cv2.BORDER_CONSTANT, value=255).astype(np.float32)
        src = np.array([[-0.5, -0.5], [M - 0.5, -0.5], [M - 0.5, M - 0.5], [-0.5, M - 0.5]]) + cell
        H_d_from_img = cv2.getPerspectiveTransform(src.astype(np.float32), q.astype(np.float32)).astype(float)
        warped = cv2.warpPerspective(img, A @ H_frame_from_drawing @ H_d_from_img, (w * ss, h * ss),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
        inside = warped >= 0
        hi[inside] = 20 + 0.8 * warped[inside]
        truth[mid] = apply_homography(H_frame_from_drawing, q)
    lo = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA)
    lo = cv2.GaussianBlur(lo, (0, 0), blur) + rng.normal(0, noise, (h, w))
    return np.clip(lo, 0, 255).round().astype(np.uint8), truth


def view(seed: int, size=(960, 540), spread: float = 0.7) -> np.ndarray:
    """A perspective ``H_frame_from_drawing`` looking at the 2.4 × 1.8 m board."""
    rng = np.random.default_rng(seed)
    w, h = size
    d = np.array([[0, 1.9], [2.4, 1.9], [2.4, 0], [0, 0]], np.float32)
    c = np.array([w / 2, h / 2])
    half = np.array([w, h]) * spread / 2
    f = (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half + c + rng.uniform(-0.08, 0.08, (4, 2)) * half)
    return cv2.getPerspectiveTransform(d, f.astype(np.float32)).astype(float)


@pytest.fixture(scope="module")
def scene():
    mm = board_map()
    H = view(1)
    img, truth = render(mm, H, seed=1)
    return mm, H, img, truth


def corner_errors(found: dict, truth: dict) -> np.ndarray:
    return np.concatenate([np.linalg.norm(found[i] - truth[i], axis=1) for i in found])


@pytest.mark.parametrize("refinement,max_px", [("edges", 0.3), ("apriltag", 0.6), ("subpix", 0.8), ("none", 2.5)])
def test_corners_match_exact_truth(scene, refinement, max_px):
    mm, _, img, truth = scene
    found = detect_markers(img, "DICT_4X4_50", FiducialConf(refinement=refinement))
    assert set(found) == set(truth)
    e = corner_errors(found, truth)
    assert e.max() < max_px, (refinement, e.max())


def test_edges_beat_unrefined_and_subpix(scene):
    _, _, img, truth = scene
    med = {r: np.median(corner_errors(detect_markers(img, DICT, FiducialConf(refinement=r)), truth))
           for r in ("edges", "subpix", "none")}
    assert med["edges"] < 0.12 and med["edges"] < med["subpix"] < med["none"], med


def test_detect_on_downscaled_frame_then_refine_at_full_resolution(scene):
    _, _, img, truth = scene
    found = detect_markers(img, DICT, FiducialConf(detect_scale=0.5))
    assert len(found) >= len(truth) - 1
    assert corner_errors(found, truth).max() < 0.3


def test_localize_recovers_the_drawing_homography(scene):
    mm, H_frame_from_drawing, img, _ = scene
    reg = localize_fiducial(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), mm, name="synthetic")
    assert reg.ok and reg.method == "fiducial"
    assert reg.inliers == 4 * len(mm.ids)
    assert set(reg.references) == {f"marker:{i}" for i in mm.ids}
    assert set(reg.timings_ms) == {"detect", "refine", "homography"}
    assert reg.latency_ms >= sum(reg.timings_ms.values()) * 0.99
    grid = frame_grid(reg.width, reg.height)
    true_m = apply_homography(np.linalg.inv(H_frame_from_drawing), grid)
    err_cm = 100 * np.linalg.norm(apply_homography(reg.H_drawing_from_frame, grid) - true_m, axis=1)
    assert err_cm.max() < 0.3, err_cm.max()  # ≈ 1.3 px/cm here: a tenth of a pixel at worst
    assert 0 < reg.error_estimate_cm < 0.5
    assert json.loads(json.dumps(reg.to_json()))["status"] == "ok"


def test_reference_subset_predicts_the_other_markers(scene):
    mm, _, img, truth = scene
    ref = {0, 3, 8, 11, 5}
    reg = localize_fiducial(img, mm, name="f", use_ids=ref)
    assert reg.ok and set(reg.references) == {f"marker:{i}" for i in ref}
    for i in set(mm.ids) - ref:
        got = apply_homography(reg.H_drawing_from_frame, truth[i])
        assert 100 * np.abs(got - mm.corners_drawing_m[i]).max() < 0.5


def test_ids_not_in_the_map_are_ignored(scene):
    mm, _, img, _ = scene
    small = mm.subset({1, 2, 6})
    reg = localize_fiducial(img, small, name="f")
    assert reg.ok and sorted(reg.references) == ["marker:1", "marker:2", "marker:6"] and reg.inliers == 12


def test_ransac_drops_a_misplaced_marker(scene):
    mm, H_frame_from_drawing, img, _ = scene
    moved = dict(mm.corners_drawing_m)
    moved[5] = moved[5] + np.array([0.15, -0.05])  # surveyed wrongly
    bad = MarkerMap(mm.dictionary, moved)
    reg = localize_fiducial(img, bad, name="f")
    assert reg.ok and "marker:5" not in reg.references and reg.inliers == 4 * (len(mm.ids) - 1)
    grid = frame_grid(reg.width, reg.height)
    true_m = apply_homography(np.linalg.inv(H_frame_from_drawing), grid)
    assert 100 * np.linalg.norm(apply_homography(reg.H_drawing_from_frame, grid) - true_m, axis=1).max() < 0.5


def test_two_markers_use_plain_least_squares(scene):
    mm, _, img, truth = scene
    moved = dict(mm.corners_drawing_m)
    moved[5] = moved[5] + np.array([0.04, -0.02])
    reg = localize_fiducial(img, MarkerMap(mm.dictionary, moved), name="f", use_ids={4, 5})
    assert reg.ok and reg.inliers == 8  # no RANSAC below 3 markers: the bad marker stays in
    assert reg.error_estimate_cm > 0.5  # and the residuals show it


def test_markers_that_fit_no_one_view_are_refused(scene):
    """A marker mapped 15 cm off (8 px), and a mirrored frame, whose markers read as other ids
    (ids 8 and 9, 185 px): before, both were ok, the mirrored one 3 m off."""
    mm, _, img, truth = scene
    moved = dict(mm.corners_drawing_m)
    moved[5] = moved[5] + np.array([0.15, -0.05])
    reg = localize_fiducial(img, MarkerMap(mm.dictionary, moved), name="f", use_ids={4, 5})
    assert reg.status == "degenerate" and "markers [4, 5] fit one view of the drawing only to" in reg.reason
    flipped = localize_fiducial(img[:, ::-1].copy(), mm, name="flipped")
    assert flipped.status == "degenerate" and "a mirrored frame?" in flipped.reason, flipped.reason
    with pytest.raises(InputError, match="max_rms_px"):
        FiducialConf(max_rms_px=float("nan"))


def test_single_marker_gives_an_exact_fit(scene):
    mm, _, img, truth = scene
    reg = localize_fiducial(img, mm, name="f", use_ids={6})
    assert reg.ok and reg.inliers == 4 and reg.references == ("marker:6",)
    got = apply_homography(reg.H_drawing_from_frame, truth[6])
    assert 100 * np.abs(got - mm.corners_drawing_m[6]).max() < 0.2


def test_no_markers_is_a_status_not_an_exception(scene):
    mm, _, img, _ = scene
    blank = np.full((360, 640), 128, np.uint8)
    reg = localize_fiducial(blank, mm, name="blank")
    assert reg.status == "no_markers" and not reg.ok and "saw 0" in reg.reason
    assert reg.H_drawing_from_frame is None and reg.width == 640
    reg = localize_fiducial(img, mm, name="f", conf=FiducialConf(min_markers=3), use_ids={1, 2})
    assert reg.status == "no_markers" and "need 3" in reg.reason
    reg = localize_fiducial(img, mm, name="f", use_ids=set())
    assert reg.status == "no_markers"


def test_bad_input():
    mm = board_map()
    with pytest.raises(InputError, match="f.png: expected an 8-bit image"):
        localize_fiducial(np.zeros((10, 10), np.float32), mm, name="f.png")
    with pytest.raises(InputError, match="refinement"):
        FiducialConf(refinement="magic")
    with pytest.raises(InputError, match="detect_scale"):
        FiducialConf(detect_scale=2.0)


# ---- real photos (OpenCV tutorial, see tests/fixtures/aruco/SOURCE.md) ----

def tutorial_dictionary() -> cv2.aruco.Dictionary:
    fs = cv2.FileStorage(str(FIX / "tutorial_dict.yml"), cv2.FILE_STORAGE_READ)
    d = cv2.aruco.Dictionary()
    assert d.readDictionary(fs.root())
    return d


def grid_board_map(d: cv2.aruco.Dictionary) -> MarkerMap:
    """The tutorial's 5×7 GridBoard (0.04 m markers, 0.01 m gaps) as a drawing: y up, origin bottom-left."""
    board = cv2.aruco.GridBoard((5, 7), 0.04, 0.01, d)
    height = 7 * 0.04 + 6 * 0.01
    markers = [{"id": int(i), "corners_drawing_m": [[float(x), height - float(y)] for x, y, _ in np.asarray(op)]}
               for i, op in zip(board.getIds().ravel(), board.getObjPoints())]
    return marker_map_from_json({"dictionary": "DICT_6X6_250", "markers": markers}, "tutorial grid board")


def test_real_single_markers_are_all_found():
    img = cv2.imread(str(FIX / "singlemarkersoriginal.jpg"))
    for refinement in ("edges", "apriltag", "subpix"):
        found = detect_markers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), "DICT_6X6_250", FiducialConf(refinement=refinement))
        assert sorted(found) == [23, 40, 62, 98, 124, 203], refinement


@pytest.mark.parametrize("refinement", ["edges", "apriltag", "subpix", "contour"])
def test_real_grid_board_half_predicts_the_other_half(refinement):
    d = tutorial_dictionary()
    mm = grid_board_map(d)
    img = cv2.imread(str(FIX / "gboriginal_gray.png"), cv2.IMREAD_GRAYSCALE)
    conf = FiducialConf(refinement=refinement)
    found = detect_markers(img, d, conf)
    assert len(found) >= 33
    ref = {i for i in mm.ids if i % 2 == 0}
    reg = localize_fiducial(img, mm, name="gboriginal", conf=conf, use_ids=ref, dictionary=d)
    assert reg.ok and len(reg.references) >= 16
    H_frame_from_drawing = np.linalg.inv(reg.H_drawing_from_frame)
    err = np.concatenate([np.linalg.norm(apply_homography(H_frame_from_drawing, mm.corners_drawing_m[i]) - q, axis=1)
                          for i, q in found.items() if i not in ref])
    # About 1 px typical, under 2 px at worst: a real lens (mild distortion, uncorrected), and the
    # printed markers measure ~0.85 px larger at their corners than the tutorial's nominal
    # 4 cm / 1 cm layout says (edges, subpix and apriltag agree on that; contour and none, which
    # sit inside the black border, hide it).
    assert np.median(err) < 1.5 and err.max() < 3.0, (np.median(err), err.max())
    assert reg.error_estimate_cm < 0.3  # a 0.34 m board seen at ~1 px/mm


def test_real_photo_without_the_maps_markers_gives_no_markers():
    img = cv2.imread(str(FIX / "gboriginal_gray.png"), cv2.IMREAD_GRAYSCALE)
    reg = localize_fiducial(img, board_map(), name="gboriginal")  # a DICT_4X4_50 map: none of its markers here
    assert reg.status == "no_markers" and reg.width == 640 and reg.height == 480


def test_edge_fit_refuses_edges_that_are_not_there(scene):
    from sitelens.register.fiducial import refine_edges

    _, _, img, truth = scene
    flat = np.full_like(img, 128)
    assert refine_edges(flat, {3: truth[3]}, 4) == {}
    got = refine_edges(img, {3: truth[3] + 0.8}, 4)  # a coarse guess 1.1 px off converges
    assert np.linalg.norm(got[3] - truth[3], axis=1).max() < 0.2


def _quad_mask(shape, quad: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(m, np.round(quad).astype(np.int32), 1)
    return m.astype(bool)


def test_partly_hidden_marker_is_dropped_but_shadowed_one_kept(scene):
    from sitelens.register.fiducial import refine_edges

    _, _, img, truth = scene
    q = truth[5]
    side = np.linalg.norm(q[1] - q[0])
    # An occluder as dark as the border over the left half of the top edge and beyond it.
    hidden = img.copy()
    tl, tr = q[0], q[1]
    up = np.array([0.0, -1.0])
    occ = np.array([tl + up * side * 0.3 - (tr - tl) * 0.1, tl + (tr - tl) * 0.5 + up * side * 0.3,
                    tl + (tr - tl) * 0.5 + up * 1.0, tl - (tr - tl) * 0.1 + up * 1.0])
    hidden[_quad_mask(img.shape, occ)] = 30
    assert 5 not in refine_edges(hidden, {5: q}, 4)
    # A cast shadow at 45 % light over the same half of the marker and its surroundings.
    shadowed = img.astype(np.float32)
    left = -(tr - tl) * 0.5
    half = np.array([tl + up * side + left, tl + (tr - tl) * 0.5 + up * side,
                     q[3] + (q[2] - q[3]) * 0.5 - up * side, q[3] - up * side + left])
    m = _quad_mask(img.shape, half)
    shadowed[m] *= 0.45
    got = refine_edges(shadowed.round().astype(np.uint8), {5: q + 0.4}, 4)
    assert 5 in got and np.linalg.norm(got[5] - q, axis=1).max() < 0.3


def test_markers_below_the_size_gate_are_dropped(scene):
    mm, _, img, truth = scene
    assert set(detect_markers(img, DICT, FiducialConf(edge_min_px_per_cell=0))) == set(truth)
    side_px = min(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1).min() for q in truth.values())
    assert detect_markers(img, DICT, FiducialConf(edge_min_px_per_cell=side_px / 6 + 0.5)) == {}
    reg = localize_fiducial(img, mm, name="f", conf=FiducialConf(edge_min_px_per_cell=side_px / 6 + 0.5))
    assert reg.status == "no_markers" and "dropped [0, 1, 2" in reg.reason and "too small" in reg.reason


def test_apriltag_corners_sit_half_a_pixel_right_and_down(scene):
    # OpenCV's AprilTag refinement reports corners with pixel centres at +0.5; the default
    # apriltag_offset_px = 0.5 takes that out (measured here against exact corners).
    _, _, img, truth = scene
    raw = detect_markers(img, DICT, FiducialConf(refinement="apriltag", apriltag_offset_px=0.0))
    mean = np.concatenate([raw[i] - truth[i] for i in raw]).mean(axis=0)
    assert np.all(np.abs(mean - 0.5) < 0.1), mean


@pytest.mark.parametrize("shape, s", [((5, 5), 0.1), ((1, 1), 0.5), ((3, 40), 0.1)])
def test_a_tiny_frame_at_a_small_detect_scale_has_no_markers(scene, shape, s):
    """cv2.resize to an empty size raised cv2.error."""
    reg = localize_fiducial(np.zeros(shape, np.uint8), scene[0], name="t", conf=FiducialConf(detect_scale=s))
    assert reg.status == "no_markers"
