"""The features method: RootSIFT, extraction, per-reference ratio test, localisation of real photos."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.geo.homography import apply_homography
from sitelens.register.features import (FeatureConf, _shape_problem, extract, localize_features, ratio_matches,
                                        rootsift)
from sitelens.register.refdb import ReferenceDB

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "features"
# Reference pixels → drawing metres: 2 cm per reference pixel, y up, the 640×480 photo spans 12.8 × 9.6 m.
H_DRAWING_FROM_LUND = np.array([[0.02, 0, 0], [0, -0.02, 9.6], [0, 0, 1]])
# The Berlin photo is placed 30 m to the right on the same drawing.
H_DRAWING_FROM_BERLIN = np.array([[0.02, 0, 30.0], [0, -0.02, 9.6], [0, 0, 1]])
# A known perspective warp of the reference into a 1280×720 frame.
H_FRAME_FROM_LUND = np.array([[1.6, 0.1, 40.0], [-0.05, 1.5, -60.0], [1e-4, 2e-5, 1.0]])


@pytest.fixture(scope="module")
def lund() -> np.ndarray:
    img = cv2.imread(str(FIX / "lund_05_640.jpg"))
    assert img is not None
    return img


@pytest.fixture(scope="module")
def berlin() -> np.ndarray:
    img = cv2.imread(str(FIX / "berlin_01_640.jpg"))
    assert img is not None
    return img


@pytest.fixture(scope="module")
def db(lund: np.ndarray, berlin: np.ndarray) -> ReferenceDB:
    return ReferenceDB.from_arrays(["lund", "berlin"], [lund, berlin], [H_DRAWING_FROM_LUND, H_DRAWING_FROM_BERLIN])


@pytest.fixture(scope="module")
def frame(lund: np.ndarray) -> np.ndarray:
    return cv2.warpPerspective(lund, H_FRAME_FROM_LUND, (1280, 720), flags=cv2.INTER_LINEAR)


def grid_error_m(H_est: np.ndarray, H_true: np.ndarray, width: int = 1280, height: int = 720) -> np.ndarray:
    """Drawing distance (m) between two homographies over the part of the frame that shows the reference."""
    g = np.array([[u, v] for u in np.linspace(150, width - 150, 9) for v in np.linspace(100, height - 100, 6)])
    return np.linalg.norm(apply_homography(H_est, g) - apply_homography(H_true, g), axis=1)


# -- RootSIFT -----------------------------------------------------------------------------

def test_rootsift_unit_norm_and_hellinger() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, size=(50, 128)).astype(np.float32)
    r = rootsift(a)
    assert r.shape == (50, 128) and r.dtype == np.float32
    assert np.all(r >= 0)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-5)
    # Euclidean distance of RootSIFT = Hellinger kernel of the L1-normalised histograms.
    p, q = a[0] / a[0].sum(), a[1] / a[1].sum()
    assert np.sum((r[0] - r[1]) ** 2) == pytest.approx(2 - 2 * np.sum(np.sqrt(p * q)), abs=1e-5)
    # Invariant to the descriptor's scale; a zero descriptor stays zero.
    np.testing.assert_allclose(rootsift(3 * a), r, atol=1e-6)
    assert np.all(rootsift(np.zeros((1, 128))) == 0)


def test_rootsift_rejects_bad_input() -> None:
    with pytest.raises(InputError):
        rootsift(-np.ones((2, 128)))
    with pytest.raises(InputError):
        rootsift(np.ones(128))


# -- extraction ---------------------------------------------------------------------------

def test_extract_returns_full_resolution_keypoints(lund: np.ndarray) -> None:
    """Detecting at scale 0.5 gives the keypoints of the half-size image, mapped back to full-size pixels."""
    big = cv2.resize(cv2.cvtColor(lund, cv2.COLOR_BGR2GRAY), (1280, 960), interpolation=cv2.INTER_CUBIC)
    half = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA)
    f_half = extract(big, FeatureConf(detect_scale=0.5, n_features=800))
    f_ref = extract(half, FeatureConf(detect_scale=1.0, n_features=800))
    assert len(f_half) == len(f_ref) == 800
    assert (f_half.width, f_half.height) == (1280, 960)
    a = np.lexsort(f_half.keypoints_px.T[::-1])
    b = np.lexsort(f_ref.keypoints_px.T[::-1])
    np.testing.assert_allclose(f_half.keypoints_px[a], (f_ref.keypoints_px[b] + 0.5) * 2 - 0.5, atol=1e-3)
    np.testing.assert_allclose(f_half.descriptors[a], f_ref.descriptors[b], atol=1e-6)
    assert f_half.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f_half.descriptors, axis=1), 1.0, atol=1e-4)


def test_extract_caps_keypoints_and_rejects_bad_images(lund: np.ndarray) -> None:
    assert len(extract(lund, FeatureConf(n_features=100, detect_scale=1.0))) == 100
    with pytest.raises(InputError):
        extract(lund.astype(np.float32))
    with pytest.raises(InputError):
        extract(np.zeros((0, 0), np.uint8))


def test_conf_validates_and_names_settings() -> None:
    with pytest.raises(InputError, match="detect_scale"):
        FeatureConf(detect_scale=0.0)
    with pytest.raises(InputError, match="ratio"):
        FeatureConf(ratio=1.5)
    a, b = FeatureConf(), FeatureConf(ref_n_features=1234)
    assert a.name != b.name and "n1234" in b.name
    # frame-side settings do not change the reference cache name
    assert FeatureConf(detect_scale=0.75).name == a.name
    assert FeatureConf(detect_scale=0.75).frame_name != a.frame_name


# -- ratio test over the stacked database ---------------------------------------------------

def test_ratio_matches_is_per_reference() -> None:
    ref_of = np.array([0, 0, 1, 1, 2])
    # query 0: nearest in ref 0 (d=1) and ref 1 (d=1.05): a global ratio test would reject it,
    # the per-reference one accepts both (second of ref 0 is at 4, second of ref 1 at 9).
    # query 1: ref 0's two nearest are equally close: ambiguous, rejected.
    idx = np.array([[0, 2, 1, 3], [0, 1, 4, 2]])
    d2 = np.array([[1.0, 1.05, 4.0, 9.0], [1.0, 1.01, 5.0, 6.0]], dtype=np.float32)
    m = ratio_matches(idx, d2, ref_of, ratio=0.8)
    got = sorted(zip(m.frame_idx.tolist(), m.db_idx.tolist(), m.ref.tolist()))
    # query 1's ref 2 match (d=5) has no second of ref 2 among the k; the k-th (d=6) bounds it: 5 < 0.64·6 is false
    assert got == [(0, 0, 0), (0, 2, 1)]


# -- localisation -------------------------------------------------------------------------

def test_localize_recovers_known_homography(db: ReferenceDB, frame: np.ndarray) -> None:
    reg = localize_features(frame, db, name="warped")
    assert reg.status == "ok", reg.reason
    assert reg.method == "features" and (reg.width, reg.height) == (1280, 720)
    assert reg.references[0] == "lund"
    assert reg.inliers >= 100
    H_true = H_DRAWING_FROM_LUND @ np.linalg.inv(H_FRAME_FROM_LUND)
    err = grid_error_m(reg.H_drawing_from_frame, H_true)
    # 2 cm per reference pixel: the grid lands within one reference pixel everywhere.
    assert err.max() < 0.02, err.max()
    assert set(reg.timings_ms) >= {"detect", "match", "ransac"}
    assert reg.error_estimate_cm is not None and 0 < reg.error_estimate_cm < 3.0
    assert reg.to_json()["ok"] is True


def test_localize_gps_narrowing(db: ReferenceDB, frame: np.ndarray) -> None:
    # Near the Lund footprint: registered.
    assert localize_features(frame, db, name="f", near_drawing_m=(6.0, 5.0), near_radius_m=2.0).ok
    # Near the Berlin footprint only: Lund is not a candidate, so the frame must not register.
    reg = localize_features(frame, db, name="f", near_drawing_m=(36.0, 5.0), near_radius_m=2.0)
    assert reg.status in ("too_few_inliers", "no_candidates"), reg.status
    assert reg.reason
    # Near nothing: falls back to all references.
    assert localize_features(frame, db, name="f", near_drawing_m=(500.0, 500.0), near_radius_m=1.0).ok


def test_localize_blank_frame_is_no_texture(db: ReferenceDB) -> None:
    reg = localize_features(np.full((720, 1280, 3), 127, np.uint8), db, name="blank")
    assert reg.status == "no_texture" and "keypoints" in reg.reason
    assert reg.H_drawing_from_frame is None and not reg.ok


def test_localize_unrelated_image_fails_with_reason(lund: np.ndarray, berlin: np.ndarray) -> None:
    only_lund = ReferenceDB.from_arrays(["lund"], [lund], [H_DRAWING_FROM_LUND])
    reg = localize_features(cv2.resize(berlin, (1280, 720)), only_lund, name="berlin")
    assert reg.status in ("too_few_inliers", "no_candidates")
    assert reg.reason and reg.H_drawing_from_frame is None
    noise = np.random.default_rng(1).integers(0, 256, (720, 1280), dtype=np.uint8)
    assert localize_features(noise, only_lund, name="noise").status in ("too_few_inliers", "no_candidates")


def test_localize_min_inliers_is_configurable(db: ReferenceDB, frame: np.ndarray) -> None:
    reg = localize_features(frame, db, name="f", conf=FeatureConf(min_inliers=100000))
    assert reg.status == "too_few_inliers"
    assert "lund" in reg.reason and "need 100000" in reg.reason


def test_shape_checks_reject_mirrors_and_wild_projections() -> None:
    conf = FeatureConf()
    ok = np.array([[0.5, 0.0, 10], [0.0, 0.5, 5], [0, 0, 1]])
    assert _shape_problem(ok, 1280, 720, (640, 480), conf) is None
    mirror = np.array([[-0.5, 0.0, 700], [0.0, 0.5, 5], [0, 0, 1]])
    assert "mirror" in _shape_problem(mirror, 1280, 720, (640, 480), conf)
    wild = np.array([[1.0, 0.0, 0], [0.0, 1.0, 0], [0.01, 0, 1]])   # w from 1 to 13.8 across the frame
    assert "non-affine" in _shape_problem(wild, 1280, 720, (640, 480), conf)
    horizon = np.array([[1.0, 0.0, 0], [0.0, 1.0, 0], [-0.002, 0, 1]])  # w changes sign inside the frame
    assert "infinity" in _shape_problem(horizon, 1280, 720, (640, 480), conf)
    tiny = np.diag([1e-3, 1e-3, 1.0])
    assert "area" in _shape_problem(tiny, 1280, 720, (640, 480), conf)


def test_localize_empty_database_is_no_candidates(frame: np.ndarray) -> None:
    empty = ReferenceDB.from_arrays([], [], [])
    assert localize_features(frame, empty, name="f").status == "no_candidates"


def test_localize_fuses_agreeing_references(lund: np.ndarray, frame: np.ndarray) -> None:
    """Two references of the same wall (the photo and its right half, registered consistently) both
    contribute inliers to one fitted homography; with fusion off, only the best one does."""
    crop = np.ascontiguousarray(lund[:, 320:])
    H_crop = H_DRAWING_FROM_LUND @ np.array([[1, 0, 320.0], [0, 1, 0], [0, 0, 1]])
    two = ReferenceDB.from_arrays(["full", "half"], [lund, crop], [H_DRAWING_FROM_LUND, H_crop])
    fused = localize_features(frame, two, name="f")
    single = localize_features(frame, two, name="f", conf=FeatureConf(fuse_references=False))
    assert fused.ok and single.ok
    assert set(fused.references[:2]) == {"full", "half"}
    assert fused.inliers > single.inliers
    H_true = H_DRAWING_FROM_LUND @ np.linalg.inv(H_FRAME_FROM_LUND)
    assert grid_error_m(fused.H_drawing_from_frame, H_true).max() < 0.02
    # a reference registered 1 m off does not agree, so it is not fused in
    H_off = H_crop.copy()
    H_off[0, 2] += 1.0
    wrong = ReferenceDB.from_arrays(["full", "half"], [lund, crop], [H_DRAWING_FROM_LUND, H_off])
    reg = localize_features(frame, wrong, name="f")
    assert reg.ok and reg.references[0] == "full"
    assert grid_error_m(reg.H_drawing_from_frame, H_true).max() < 0.02


def test_localize_rejects_a_match_that_gps_rules_out(db: ReferenceDB, frame: np.ndarray) -> None:
    """The frame's centre lies at about (7.2, 4.0) m; a GPS position 8 m away (but near the Lund footprint)
    means the match is at the wrong place, e.g. a repeated facade bay."""
    reg = localize_features(frame, db, name="f", near_drawing_m=(7.2, 12.0), near_radius_m=3.0)
    assert reg.status == "no_candidates" and "GPS" in reg.reason
    assert localize_features(frame, db, name="f", near_drawing_m=(7.2, 12.0), near_radius_m=3.0,
                             conf=FeatureConf(gps_max_offset_m=10.0)).ok


def test_repeated_facade_is_ambiguous_without_gps(lund: np.ndarray, frame: np.ndarray) -> None:
    """The same wall at two places of the drawing (identical bays): without GPS the match is ambiguous and
    the frame is not registered; with a GPS position the right place wins."""
    H_far = H_DRAWING_FROM_LUND @ np.eye(3)
    H_far = H_far.copy()
    H_far[0, 2] += 30.0
    twin = ReferenceDB.from_arrays(["here", "there"], [lund, lund], [H_DRAWING_FROM_LUND, H_far])
    reg = localize_features(frame, twin, name="f")
    assert reg.status == "degenerate" and "ambiguous" in reg.reason
    reg = localize_features(frame, twin, name="f", near_drawing_m=(37.0, 4.5), near_radius_m=2.0)
    assert reg.ok and reg.references[0] == "there"
    H_true = H_far @ np.linalg.inv(H_FRAME_FROM_LUND)
    assert grid_error_m(reg.H_drawing_from_frame, H_true).max() < 0.02
