"""Images in: decoding frames and photos, refusing truncated ones, and grey conversion."""
from __future__ import annotations

from typing import Iterator

import cv2
import numpy as np

from sitelens.errors import FormatError, InputError


#: JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic): they hold the size
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_segments(data: bytes) -> Iterator[tuple[int, int, int]]:
    """The segments of a JPEG's header in order, each ``(marker, start, end)`` (byte offsets in
    ``data``; a standalone marker, TEM or RST, is 2 bytes), up to and including the start of scan
    (0xDA), which runs to the end of ``data``. It ends early, without a start of scan, where
    ``data`` is not a JPEG or its segments cannot be followed (bytes that are no marker, a length
    under 2, the end of image, ``data`` cut short)."""
    if data[:2] != b"\xff\xd8":
        return
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return
        marker = data[i + 1]
        if marker == 0xFF:                        # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # no length
            yield marker, i, i + 2
            i += 2
            continue
        if marker == 0xD9:                        # end of image before any scan
            return
        if marker == 0xDA:
            yield marker, i, n
            return
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if seg < 2:
            return
        yield marker, i, min(i + 2 + seg, n)
        i += 2 + seg


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in pixels of a JPEG (its start-of-frame segment) or a PNG (its IHDR), read
    from the bytes without decoding anything; None for another format or a header that cannot
    be read."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) >= 24 and data[12:16] == b"IHDR":
            return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return None
    for marker, start, _ in jpeg_segments(data):
        if marker in _JPEG_SOF:
            if start + 9 > len(data):
                return None
            return int.from_bytes(data[start + 7:start + 9], "big"), int.from_bytes(data[start + 5:start + 7], "big")
        if marker == 0xDA:                        # the scan before any frame header
            return None
    return None


def decode_image(data: bytes, *, what: str, max_pixels: int | None = None) -> np.ndarray:
    """JPEG/PNG bytes → BGR uint8 (H, W, 3). Raises :class:`FormatError` naming ``what``.

    A JPEG whose end-of-image marker is missing after its scan is truncated: OpenCV would decode
    its top rows and grey the rest, so it is refused here rather than registered half-grey (data
    after the marker, as motion photos and makers' trailers append, is no truncation). With
    ``max_pixels``, only a JPEG or PNG is taken, and one whose header (:func:`image_size`) says
    it is larger is refused before it is decoded (a small, highly compressed PNG can say
    30000 × 30000: 2.7 GB once decoded).
    """
    if not data:
        raise FormatError(f"{what}: empty image data")
    if data[:2] == b"\xff\xd8":
        # the end of image after the start of scan (an EXIF thumbnail before it has its own);
        # anywhere after it, not only at the end: a motion photo or a maker's trailer follows it
        scan = next((start for marker, start, _ in jpeg_segments(data) if marker == 0xDA), 2)
        if data.find(b"\xff\xd9", scan) < 0:
            raise FormatError(f"{what}: truncated JPEG (no end-of-image marker)")
    if max_pixels is not None:       # fail closed: a size that cannot be read is no size within the limit
        size = image_size(data)
        if size is None:
            raise FormatError(f"{what}: not a readable image (no JPEG or PNG header giving its size)")
        if size[0] * size[1] > max_pixels:
            raise FormatError(f"{what}: {size[0]} × {size[1]} pixels is over the limit of "
                              f"{max_pixels / 1e6:g} megapixels")
    arr = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise FormatError(f"{what}: not a readable image")
    return img


def read_image(path: str) -> np.ndarray:
    """Read an image file as BGR uint8, refusing unreadable or truncated files (FormatError)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise FormatError(f"{path}: cannot read: {e.strerror}") from None
    return decode_image(data, what=str(path))


def to_gray(image: np.ndarray, what: str = "frame") -> np.ndarray:
    """A uint8 grayscale view of ``image`` ((H, W) gray, (H, W, 3) BGR or (H, W, 4) BGRA)."""
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise InputError(f"{what}: expected an image array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(f"{what}: expected an 8-bit image, got dtype {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise InputError(f"{what}: expected a gray or BGR image, got shape {image.shape}")
