"""EXIF reading found wanting by the s15 audit: TIFF structure taken for EXIF, 200 MP photos
refused by Pillow's bomb guard, capture dates written with dashes or slashes."""
from __future__ import annotations

import time
from datetime import datetime
from pathlib import Path

import piexif
import pytest
from PIL import Image

from sitelens.errors import FormatError
from sitelens.io.exif import MAX_PHOTO_SIDE_PX, read_photo_meta
from sitelens.synth.photos import exif_bytes


def _photo(size: tuple[int, int] = (320, 240)) -> Image.Image:
    return Image.linear_gradient("L").resize(size).convert("RGB")


def test_tiff_without_exif_has_none(tmp_path: Path):
    """exifread gives a TIFF's own structure (ImageWidth, StripOffsets, …) as "Image" tags: no EXIF."""
    _photo().save(tmp_path / "plain.tif")
    m = read_photo_meta(tmp_path / "plain.tif")
    assert not m.has_exif and not m.has_gps and m.focal_px is None


def test_tiff_with_exif_has_it(tmp_path: Path):
    ex = Image.Exif()
    ex[0x010F], ex[0x0110] = "Canon", "EOS 5D"          # Make, Model
    _photo().save(tmp_path / "camera.tif", exif=ex)
    m = read_photo_meta(tmp_path / "camera.tif")
    assert m.has_exif and m.make == "Canon" and m.model == "EOS 5D"


def test_jpeg_with_gps_exif_has_it(tmp_path: Path):
    when = datetime(2026, 5, 4, 9, 0, 0)
    _photo().save(tmp_path / "a.jpg", exif=exif_bytes(320, 240, 4.0, when, 55.7, 13.2, 40.0))
    m = read_photo_meta(tmp_path / "a.jpg")
    assert m.has_exif and m.has_gps and m.capture_time == when.isoformat()


def test_200_megapixel_photo_is_read(tmp_path: Path):
    """Pillow refuses above 2 × 89 MP by default; a 16320×12240 photo (200 MP) is a photo."""
    path = tmp_path / "big.jpg"
    t0 = time.monotonic()
    Image.new("L", (16320, 12240), 128).save(path, quality=50)
    m = read_photo_meta(path)
    assert (m.width, m.height) == (16320, 12240)
    assert Image.MAX_IMAGE_PIXELS == 89_478_485 or Image.MAX_IMAGE_PIXELS is None   # put back
    assert time.monotonic() - t0 < 5


def test_side_limit_matches_sfm():
    from sitelens.reconstruct.sfm import MAX_IMAGE_SIZE

    assert MAX_PHOTO_SIDE_PX == MAX_IMAGE_SIZE


def test_longer_side_than_sfm_takes_is_refused(tmp_path: Path, monkeypatch):
    import sitelens.io.exif as exif

    monkeypatch.setattr(exif, "MAX_PHOTO_SIDE_PX", 1000)
    _photo((1200, 800)).save(tmp_path / "wide.jpg")
    with pytest.raises(FormatError, match="too large"):
        read_photo_meta(tmp_path / "wide.jpg")


@pytest.mark.parametrize("written", ["2026:05:04 09:00:00", "2026-05-04 09:00:00", "2026/05/04 09:00:00"])
def test_capture_date_separators(tmp_path: Path, written: str):
    exif = piexif.dump({"0th": {}, "Exif": {piexif.ExifIFD.DateTimeOriginal: written}, "GPS": {}, "1st": {},
                        "thumbnail": None})
    _photo().save(tmp_path / "d.jpg", exif=exif)
    assert read_photo_meta(tmp_path / "d.jpg").capture_time == "2026-05-04T09:00:00"


def test_capture_date_garbage_is_none(tmp_path: Path):
    exif = piexif.dump({"0th": {}, "Exif": {piexif.ExifIFD.DateTimeOriginal: "0000:00:00 00:00:00"}, "GPS": {},
                        "1st": {}, "thumbnail": None})
    _photo().save(tmp_path / "d.jpg", exif=exif)
    assert read_photo_meta(tmp_path / "d.jpg").capture_time is None
