"""Where registration results put things, to the pixel: frame corners and centre at OpenCV's pixel
centres, SIFT keypoints without the quarter-pixel shift of its 2× upscale, and a fiducial
evaluation that counts the frames whose markers it missed."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

import sitelens.register.evaluate as ev
from sitelens.geo.homography import apply_homography, image_centre_px, image_corners_px
from sitelens.register.features import _detect
from sitelens.register.result import Registration

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "features"


def test_frame_corners_and_centre_are_the_images_own_at_pixel_centres():
    # a frame seen obliquely: half a pixel at a far corner is centimetres on the drawing
    H = np.array([[0.01, 0.002, 1.0], [0.0005, -0.012, 8.0], [2e-5, 3e-4, 1.0]])
    r = Registration(frame="f", method="gps", status="ok", width=1280, height=720, H_drawing_from_frame=H)
    np.testing.assert_allclose(r.center_drawing_m(), apply_homography(H, [[639.5, 359.5]])[0], atol=1e-12)
    np.testing.assert_allclose(r.corners_drawing_m(), apply_homography(
        H, [[-0.5, -0.5], [1279.5, -0.5], [1279.5, 719.5], [-0.5, 719.5]]), atol=1e-12)
    np.testing.assert_array_equal(image_corners_px(4, 2), [[-0.5, -0.5], [3.5, -0.5], [3.5, 1.5], [-0.5, 1.5]])
    np.testing.assert_array_equal(image_centre_px(4, 2), [1.5, 0.5])


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_sift_keypoints_agree_with_those_of_the_image_turned_half_round(scale):
    """An image and its 180° rotation give the same keypoints mapped back: any shift of the
    detector's shows twice over. OpenCV's default 2× upscale shifted them by 0.25 px each."""
    g = cv2.imread(str(FIX / "lund_05_640.jpg"), cv2.IMREAD_GRAYSCALE)
    h, w = g.shape
    a = _detect(g, scale, 3000, 0.02).keypoints_px
    b = _detect(cv2.rotate(g, cv2.ROTATE_180), scale, 3000, 0.02).keypoints_px
    b = np.column_stack([w - 1 - b[:, 0], h - 1 - b[:, 1]])
    d, j = cKDTree(b).query(a)
    near = d < 1.0
    assert near.sum() > 300
    shift = (a[near] - b[j[near]]).mean(axis=0)
    assert np.all(np.abs(shift) < 0.1), shift        # was (0.49, 0.49) px


def test_fiducial_evaluation_counts_frames_whose_markers_were_missed(small_scene, monkeypatch):
    """Frames the truth shows reference markers in but the detector misses (fog, blur: here
    grey images) are unregistered frames of the protocol, not frames left out of it."""
    base = ev.evaluate_scene(small_scene, "fiducial", max_frames=8, progress=False)
    assert base.frames >= 4 and base.registered == base.frames
    blank = {f"frame_{i:04d}.jpg" for i in range(4)}
    read = ev.read_image
    monkeypatch.setattr(ev, "read_image", lambda p: np.full_like(read(p), 128) if Path(p).name in blank else read(p))
    r = ev.evaluate_scene(small_scene, "fiducial", max_frames=8, progress=False)
    lost = sum(1 for d in base.frames_detail[:4] if d.ok)
    assert lost > 0
    assert r.frames == base.frames                  # was base.frames − lost
    assert r.registered == base.registered - lost
    assert r.registered_fraction == pytest.approx((base.frames - lost) / base.frames)
