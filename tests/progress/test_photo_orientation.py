"""Progress views of photos stored sideways (EXIF Orientation 6/8): the BCF camera and the
overlays are of the photo as shown, not of its stored pixels."""
from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image, ImageOps

from sitelens.io.exif import as_shown
from sitelens.progress.issues import perspective_in_plan
from sitelens.progress.status import ViewCamera

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
R_LEVEL = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])      # cam from world: looking north, y down


@pytest.mark.parametrize("orientation", range(1, 9))
def test_as_shown_turns_pixels_as_pillow_shows_them(orientation):
    a = np.random.default_rng(orientation).integers(0, 255, (6, 9, 3), dtype=np.uint8)
    ex = Image.Exif()
    ex[0x0112] = orientation
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG", exif=ex.tobytes())
    buf.seek(0)
    assert np.array_equal(as_shown(a, orientation), np.asarray(ImageOps.exif_transpose(Image.open(buf))))


def test_the_bcf_camera_of_a_photo_stored_sideways_is_upright_and_tall():
    upright = perspective_in_plan(ViewCamera("a.jpg", K, 640, 480, R_LEVEL, np.zeros(3)), np.eye(4))
    assert np.allclose(upright.up, [0, 0, 1]) and upright.aspect == pytest.approx(640 / 480)
    roll = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])   # stored from shown for 6: Rz(−90°)
    Ks = np.array([[500.0, 0, 240], [0, 500.0, 320], [0, 0, 1]])
    side = perspective_in_plan(ViewCamera("b.jpg", Ks, 480, 640, roll @ R_LEVEL, np.zeros(3), 6), np.eye(4))
    assert np.allclose(side.up, [0, 0, 1]) and np.allclose(side.direction, upright.direction)
    assert side.aspect == pytest.approx(640 / 480)              # shown as the upright one is
    assert side.fov_deg == pytest.approx(upright.fov_deg)
