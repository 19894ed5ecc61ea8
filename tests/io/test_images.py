"""JPEG/PNG decoding (``sitelens.io.images``): what is refused as truncated, and what is not."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from sitelens.errors import FormatError
from sitelens.io.images import decode_image


def _jpeg(w: int = 40, h: int = 60) -> bytes:
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def test_data_after_the_end_of_image_is_no_truncation():
    """A motion photo (an MP4 after the JPEG) or a maker's trailer: refused as 'truncated'
    because the marker was looked for in the last 64 bytes only."""
    data = _jpeg() + b"ftypmp42" + bytes(range(256)) * 4
    assert decode_image(data, what="motion.jpg").shape == (60, 40, 3)


def test_a_jpeg_cut_in_its_scan_is_truncated_even_with_a_thumbnail_end_marker_before():
    data = _jpeg()
    scan = data.index(b"\xff\xda")
    # an EXIF-like APP1 holding a thumbnail's end-of-image marker, before the scan
    app1 = b"\xff\xe1" + (2 + 8).to_bytes(2, "big") + b"Exif\xff\xd9\x00\x00"
    cut = data[:2] + app1 + data[2:scan + (len(data) - scan) // 2]
    with pytest.raises(FormatError, match=r"cut.jpg: truncated JPEG \(no end-of-image marker\)"):
        decode_image(cut, what="cut.jpg")
