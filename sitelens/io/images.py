"""Images in: decoding frames and photos, refusing truncated ones, and grey conversion."""
from __future__ import annotations

import cv2
import numpy as np

from sitelens.errors import FormatError, InputError


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in pixels from an image's header, without decoding its pixels; None
    when Pillow does not know the format (OpenCV may still)."""
    import io
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
            try:
                with Image.open(io.BytesIO(data)) as im:
                    return int(im.width), int(im.height)
            finally:
                Image.MAX_IMAGE_PIXELS = saved
    except Exception:
        return None


def decode_image(data: bytes, *, what: str, max_pixels: int | None = None) -> np.ndarray:
    """JPEG/PNG bytes → BGR uint8 (H, W, 3). Raises :class:`FormatError` naming ``what``.

    A JPEG whose end-of-image marker is missing is truncated: OpenCV would decode its top
    rows and grey the rest, so it is refused here rather than registered half-grey. With
    ``max_pixels``, an image whose header says it is larger is refused before it is decoded
    (a small, highly compressed PNG can say 30000 × 30000: 2.7 GB once decoded).
    """
    if not data:
        raise FormatError(f"{what}: empty image data")
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-64:]:
        raise FormatError(f"{what}: truncated JPEG (no end-of-image marker)")
    if max_pixels is not None:
        size = image_size(data)
        if size is not None and size[0] * size[1] > max_pixels:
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
