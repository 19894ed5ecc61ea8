"""EXIF parsing: GPS, focal prior, capture time, bad files."""
from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sitelens.errors import FormatError
from sitelens.io.exif import focal_prior_px, read_photo_meta
from sitelens.synth.photos import exif_bytes

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"


def test_lund_fixture_exif():
    m = read_photo_meta(FIX / "05.jpg")
    assert (m.width, m.height) == (640, 480)
    assert m.has_gps and abs(m.lat_deg - 55.698) < 0.01 and abs(m.lon_deg - 13.195) < 0.01
    assert m.focal_mm == pytest.approx(4.3) and m.focal_35mm == 35
    assert m.focal_source == "exif_35mm"
    assert m.focal_px == pytest.approx(35 / 36 * 640)
    # Mapillary JSON: MAPCaptureTime 2014_06_07_10_24_29_373 is UTC; MAPLocalTimeZone says
    # "offset 7200": local time, as DateTimeOriginal would give it
    assert m.capture_time == "2014-06-07T12:24:29.373"
    assert m.gps_accuracy_m == 5.0                                   # GPSDOP 5, read as metres (OpenSfM)


def test_gps_sigma_from_the_stated_accuracy():
    import dataclasses

    from sitelens.reconstruct.sfm import GPS_SIGMA_H_M, GPS_SIGMA_V_M, gps_sigmas_m

    m = read_photo_meta(FIX / "05.jpg")
    assert gps_sigmas_m(m) == (5.0, 10.0)
    assert gps_sigmas_m(dataclasses.replace(m, gps_accuracy_m=12.0)) == (12.0, 24.0)
    assert gps_sigmas_m(dataclasses.replace(m, gps_accuracy_m=None)) == (GPS_SIGMA_H_M, GPS_SIGMA_V_M)
    assert gps_sigmas_m(dataclasses.replace(m, gps_accuracy_m=0.01)) == (1.0, 2.0)     # RTK claims: clamped


def test_written_exif_round_trip(tmp_path):
    lat, lon, alt = -33.8567844, 151.2152967, 12.345
    p = tmp_path / "a.jpg"
    Image.new("RGB", (320, 240), (90, 120, 40)).save(
        p, exif=exif_bytes(320, 240, 5.44, datetime(2026, 5, 4, 9, 30), lat, lon, alt))
    m = read_photo_meta(p)
    assert m.lat_deg == pytest.approx(lat, abs=1e-8) and m.lon_deg == pytest.approx(lon, abs=1e-8)
    assert m.alt_m == pytest.approx(alt, abs=1e-3)
    assert m.focal_source == "exif_sensor_table"          # sitelens synthcam, 6.4 mm sensor
    assert m.focal_px == pytest.approx(5.44 / 6.4 * 320)
    assert m.capture_time == "2026-05-04T09:30:00"


def test_mapillary_utc_times_become_local_or_say_utc():
    from datetime import datetime

    from sitelens.io.exif import _mapillary_local_time
    t = datetime(2014, 6, 7, 23, 30, 0, 500000)
    assert _mapillary_local_time(t, "Europe/Stockholm (GMT+2) offset 7200 (Daylight)") == "2014-06-08T01:30:00.500"
    assert _mapillary_local_time(t, "America/Chicago (CDT) offset -18000 (Daylight)") == "2014-06-07T18:30:00.500"
    for zone in (None, "", "somewhere", "offset 99999999", 7200):
        assert _mapillary_local_time(t, zone) == "2014-06-07T23:30:00.500+00:00"


def test_no_exif_and_corrupt(tmp_path):
    p = tmp_path / "plain.jpg"
    Image.new("RGB", (100, 80)).save(p)
    m = read_photo_meta(p)
    assert not m.has_exif and not m.has_gps and m.focal_px is None
    assert m.focal_px_or_default == pytest.approx(120.0)
    bad = tmp_path / "cut.jpg"
    bad.write_bytes((FIX / "06.jpg").read_bytes()[:5000])
    with pytest.raises(FormatError, match="cut.jpg"):
        read_photo_meta(bad)
    txt = tmp_path / "notes.jpg"
    txt.write_text("not a photo")
    with pytest.raises(FormatError, match="notes.jpg"):
        read_photo_meta(txt)
    empty = tmp_path / "upload.jpg"                 # an interrupted copy
    empty.touch()
    with pytest.raises(FormatError, match=r"upload.jpg: an empty file \(0 bytes\), not a photo"):
        read_photo_meta(empty)


def test_a_png_without_exif_says_nothing_of_its_own(tmp_path, caplog):
    """exifread warned "PNG file does not have exif data." for each such photo."""
    p = tmp_path / "plain.png"
    Image.new("RGB", (100, 80)).save(p)
    with caplog.at_level("WARNING"):
        assert not read_photo_meta(p).has_exif
    assert "exif data" not in caplog.text


def test_focal_prior_table_where_it_agrees_with_the_35mm_tag_else_the_35mm_tag():
    # the synthetic camera: 5.44 mm on 6.4 mm is 30.6 mm equivalent, written as 31: the table's
    # precise figure stands
    f, src = focal_prior_px(800, 600, "sitelens", "synthcam", 5.44, 31)
    assert src == "exif_sensor_table" and f == pytest.approx(5.44 / 6.4 * 800)
    # DJI's FC300S: 3.61 mm on the table's 6.17 mm would be 21.1 mm equivalent; DJI writes 20,
    # which is what the flight's relative altitude bears out (exif.focal_prior_px)
    f, src = focal_prior_px(4000, 2250, "DJI", "FC300S", 3.61, 20)
    assert src == "exif_35mm" and f == pytest.approx(20 / 36 * 4000)
    # without the 35 mm tag the table is all there is
    f, src = focal_prior_px(4000, 2250, "DJI", "FC300S", 3.61, None)
    assert src == "exif_sensor_table" and f == pytest.approx(3.61 / 6.17 * 4000)
    # a broken 35 mm tag gives way to the table
    f, src = focal_prior_px(4000, 2250, "DJI", "FC300S", 3.61, 2)
    assert src == "exif_sensor_table" and f == pytest.approx(3.61 / 6.17 * 4000)
    assert focal_prior_px(100, 100, None, None, None, None) == (None, "none")
    assert np.isclose(focal_prior_px(1024, 768, "x", "y", 4.3, 35)[0], 995.5555, atol=1e-3)


def _with_exif(src: Path, dst: Path, edit) -> Path:
    """A copy of src with its EXIF edited losslessly (piexif), so the pixels stay the same."""
    import piexif
    dst.write_bytes(src.read_bytes())
    e = piexif.load(str(dst))
    edit(e)
    piexif.insert(piexif.dump(e), str(dst))
    return dst


def test_broken_or_implausible_tags_are_dropped_with_a_warning(tmp_path, caplog):
    import piexif
    src = FIX / "05.jpg"
    zero_den = _with_exif(src, tmp_path / "a.jpg", lambda e: e["GPS"].__setitem__(
        piexif.GPSIFD.GPSAltitude, (37, 0)))
    m = read_photo_meta(zero_den)
    assert m.has_gps and m.alt_m is None                  # NaN altitude: no altitude, the fix stays
    huge = _with_exif(src, tmp_path / "b.jpg", lambda e: e["GPS"].__setitem__(
        piexif.GPSIFD.GPSAltitude, (4_000_000_000, 1)))
    assert read_photo_meta(huge).alt_m is None
    lat0 = _with_exif(src, tmp_path / "c.jpg", lambda e: e["GPS"].__setitem__(
        piexif.GPSIFD.GPSLatitude, ((55, 0), (41, 1), (5390, 100))))
    assert not read_photo_meta(lat0).has_gps
    for f35 in (10000, 1):
        def edit(e, f35=f35):
            e["Exif"][piexif.ExifIFD.FocalLengthIn35mmFilm] = f35
            e["Exif"].pop(piexif.ExifIFD.FocalLength, None)
        m = read_photo_meta(_with_exif(src, tmp_path / f"f{f35}.jpg", edit))
        assert m.focal_px is None and m.focal_source == "implausible"
    assert "GPSAltitude 4000000000.0 m" in caplog.text and "implausible; no focal prior" in caplog.text


def test_seconds_of_0_over_0_are_0_and_a_zero_degree_denominator_is_said(tmp_path, caplog):
    """GPSLatitude 55/1, 4213/100, 0/0 (decimal minutes, the seconds left 0/0, as some cameras
    write it) is 55° 42.13'. Before, the 0/0 made the fix NaN, dropped as "out of range or 0,0"."""
    import piexif
    src = FIX / "05.jpg"
    decimal_minutes = _with_exif(src, tmp_path / "m.jpg", lambda e: e["GPS"].update({
        piexif.GPSIFD.GPSLatitude: ((55, 1), (4213, 100), (0, 0)),
        piexif.GPSIFD.GPSLongitude: ((13, 1), (1234, 100), (0, 0))}))
    m = read_photo_meta(decimal_minutes)
    assert m.lat_deg == pytest.approx(55 + 42.13 / 60) and m.lon_deg == pytest.approx(13 + 12.34 / 60)
    assert "GPS" not in caplog.text
    for bad in (((55, 0), (41, 1), (0, 1)), ((55, 1), (41, 1), (5390, 0))):
        caplog.clear()
        m = read_photo_meta(_with_exif(src, tmp_path / "z.jpg", lambda e, bad=bad: e["GPS"].__setitem__(
            piexif.GPSIFD.GPSLatitude, bad)))
        assert not m.has_gps and "GPS tags unreadable" in caplog.text and "zero denominator" in caplog.text
        assert "out of range" not in caplog.text


def test_strips_and_thumbnails_are_no_photos(tmp_path):
    for w, h in ((20000, 10), (40, 30), (2100, 100)):
        p = tmp_path / f"s{w}.jpg"
        Image.new("RGB", (w, h), (90, 90, 90)).save(p)
        with pytest.raises(FormatError, match=rf"s{w}\.jpg: {w}x{h} px is no photo"):
            read_photo_meta(p)
    ok = tmp_path / "pano.jpg"
    Image.new("RGB", (4000, 500), (90, 90, 90)).save(ok)   # 8:1 panorama strip: still read
    assert read_photo_meta(ok).width == 4000


def test_a_broken_sensor_table_focal_gives_way_to_the_35mm_tag():
    f, src = focal_prior_px(4000, 2250, "DJI", "FC300S", 3610.0, 20)     # FocalLength in µm by mistake
    assert src == "exif_35mm" and f == pytest.approx(20 / 36 * 4000)
    assert focal_prior_px(4000, 2250, "DJI", "FC300S", 3610.0, None) == (None, "implausible")


def _segments_end(data: bytes) -> int:
    """Offset of the first SOS marker (where the entropy-coded data begin)."""
    return data.index(b"\xff\xda")


def test_a_jpeg_damaged_mid_stream_is_refused_naming_it(tmp_path):
    """Bytes overwritten in the entropy-coded data decode "fine" in Pillow (grey garbage for half
    the rows); libjpeg-turbo's warning makes it an error naming the file."""
    data = bytearray((FIX / "12.jpg").read_bytes())
    mid = (_segments_end(data) + len(data)) // 2
    data[mid:mid + 6000] = bytes(6000)
    bad = tmp_path / "garbled.jpg"
    bad.write_bytes(bytes(data))
    with Image.open(bad) as im:
        im.load()                                       # Pillow says nothing
    with pytest.raises(FormatError, match=r"garbled\.jpg: corrupt JPEG \(Corrupt JPEG data: premature end of data segment\)"):
        read_photo_meta(bad)


def test_a_progressive_jpeg_damaged_mid_stream_is_refused(tmp_path):
    """In a progressive JPEG the same damage shows as thousands of "extraneous bytes" before the
    next scan: more than a camera's padding, so corrupt too."""
    prog = tmp_path / "prog.jpg"
    with Image.open(FIX / "12.jpg") as im:
        im.save(prog, progressive=True, quality=90)
    assert read_photo_meta(prog).width == 640
    data = bytearray(prog.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 3000] = bytes(3000)
    prog.write_bytes(bytes(data))
    with pytest.raises(FormatError, match=r"prog\.jpg: corrupt JPEG \(Corrupt JPEG data: \d{3,} extraneous bytes"):
        read_photo_meta(prog)


def test_a_jpeg_with_bytes_between_segments_is_kept_with_a_warning(tmp_path, caplog):
    data = (FIX / "12.jpg").read_bytes()
    at = data.index(b"\xff\xdb")                      # the first quantisation table: padding before it
    padded = tmp_path / "padded.jpg"
    padded.write_bytes(data[:at] + b"\x00\x00\x00" + data[at:])
    with caplog.at_level("WARNING"):
        m = read_photo_meta(padded)
    assert (m.width, m.height) == (640, 480) and m.has_gps
    assert "padded.jpg: Corrupt JPEG data: 3 extraneous bytes before marker 0xdb" in caplog.text


def test_scan_lists_a_damaged_photo_with_its_reason(tmp_path):
    from sitelens.reconstruct.sfm import scan_photos

    for n in ("05.jpg", "06.jpg"):
        (tmp_path / n).write_bytes((FIX / n).read_bytes())
    data = bytearray((FIX / "07.jpg").read_bytes())
    data[-3000:-2] = bytes(2998)
    (tmp_path / "07.jpg").write_bytes(bytes(data))
    scan = scan_photos(tmp_path)
    assert scan.names == ("05.jpg", "06.jpg")
    assert [(f, r.split(" (")[0]) for f, r in scan.rejected] == [("07.jpg", "corrupt JPEG")]


def _with_header_padding(data: bytes, n: int = 3) -> bytes:
    at = data.index(b"\xff\xdb")                   # before the first quantisation table
    return data[:at] + bytes(n) + data[at:]


def test_padding_in_the_header_does_not_stop_the_check_of_the_picture(tmp_path):
    """libjpeg-turbo stops at its first warning: a camera's padding between header segments
    came first and hid damage (or a cut) further on. The padding is taken out and the picture
    checked again."""
    data = _with_header_padding((FIX / "12.jpg").read_bytes())
    cut = tmp_path / "padded_cut.jpg"
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(FormatError, match=r"padded_cut\.jpg: corrupt JPEG \(Premature end of JPEG file\)"):
        read_photo_meta(cut)
    garbled = bytearray(data)
    mid = (_segments_end(data) + len(data)) // 2
    garbled[mid:mid + 6000] = bytes(6000)
    (tmp_path / "padded_garbled.jpg").write_bytes(bytes(garbled))
    with pytest.raises(FormatError, match=r"padded_garbled\.jpg: corrupt JPEG"):
        read_photo_meta(tmp_path / "padded_garbled.jpg")


def test_a_few_bytes_before_the_end_marker_and_a_bad_icc_marker_keep_the_photo(tmp_path):
    """Padding before EOI (the picture was whole) and a broken ICC profile segment (a warning
    about colour metadata, not the pixels) are no damage."""
    data = (FIX / "12.jpg").read_bytes()
    (tmp_path / "eoi.jpg").write_bytes(data[:-2] + bytes(2) + data[-2:])
    icc = b"ICC_PROFILE\x00" + bytes([2, 1]) + b"x" * 20             # chunk 2 of 1: bogus
    app2 = b"\xff\xe2" + (len(icc) + 2).to_bytes(2, "big") + icc
    (tmp_path / "icc.jpg").write_bytes(data[:2] + app2 + data[2:])
    import simplejpeg
    with pytest.raises(ValueError, match="bad ICC marker"):
        simplejpeg.decode_jpeg((tmp_path / "icc.jpg").read_bytes(), colorspace="GRAY", strict=True)
    assert read_photo_meta(tmp_path / "eoi.jpg").width == 640
    assert read_photo_meta(tmp_path / "icc.jpg").width == 640


def test_a_picture_too_large_to_read_is_a_format_error(tmp_path):
    """A picture longer than sfm.MAX_IMAGE_SIZE on a side is refused in one line, from its header
    alone (Pillow's DecompressionBombError, no OSError, escaped as a traceback once). A JPEG
    cannot be that large (16-bit sides): a PNG header saying 70000 × 70000 px."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", 70000, 70000, 8, 0, 0, 0, 0)
    chunk = lambda kind, body: struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    (tmp_path / "huge.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 8))
                                        + chunk(b"IEND", b""))
    with pytest.raises(FormatError, match=r"huge\.png: 70000x70000 px is too large a picture to read"):
        read_photo_meta(tmp_path / "huge.png")


def test_exif_orientation_is_read_and_a_bad_one_is_taken_as_stored(tmp_path, caplog):
    import piexif
    src = FIX / "05.jpg"
    assert read_photo_meta(src).orientation == 1                       # no tag
    for o in (6, 8, 3):
        m = read_photo_meta(_with_exif(src, tmp_path / f"o{o}.jpg",
                                       lambda e, o=o: e["0th"].__setitem__(piexif.ImageIFD.Orientation, o)))
        assert m.orientation == o and (m.width, m.height) == (640, 480)   # the stored pixels' size
    bad = _with_exif(src, tmp_path / "o9.jpg", lambda e: e["0th"].__setitem__(piexif.ImageIFD.Orientation, 9))
    assert read_photo_meta(bad).orientation == 1
    assert "EXIF Orientation" in caplog.text and "o9.jpg" in caplog.text


@pytest.mark.parametrize("orientation", range(1, 9))
def test_visual_up_and_right_of_each_exif_orientation(orientation):
    """Where the top and right of the photo as shown (Pillow's exif_transpose) lie in the
    stored pixels: x right, y down, as COLMAP's camera frame."""
    import io

    from PIL import ImageOps

    from sitelens.io.exif import visual_right_camera, visual_up_camera
    shown = np.zeros((60, 80, 3), np.uint8)
    shown[:8, 20:60, 0] = 255                      # red band at the top, green at the right
    shown[20:40, -8:, 1] = 255
    shown_im = Image.fromarray(shown)
    for op in [None, *Image.Transpose]:            # the stored pixels that display as `shown`
        stored = shown_im if op is None else shown_im.transpose(op)
        ex = Image.Exif()
        ex[0x0112] = orientation
        buf = io.BytesIO()
        stored.save(buf, "PNG", exif=ex.tobytes())
        buf.seek(0)
        if np.array_equal(np.asarray(ImageOps.exif_transpose(Image.open(buf))), shown):
            break
    else:
        pytest.fail("no transpose displays as shown")
    a = np.asarray(stored).astype(int)
    h, w = a.shape[:2]

    def towards(channel: int) -> tuple[int, int]:
        ys, xs = np.nonzero(a[:, :, channel] > 128)
        v = np.array([xs.mean() - (w - 1) / 2, ys.mean() - (h - 1) / 2])
        return tuple(int(round(c)) for c in v / np.abs(v).max())

    assert towards(0) == visual_up_camera(orientation)[:2] and visual_up_camera(orientation)[2] == 0
    assert towards(1) == visual_right_camera(orientation)[:2]


def test_padded_hemisphere_altitude_below_the_ellipsoid_and_an_unusable_accuracy(tmp_path, caplog):
    """Three EXIF readings that were silently wrong: ``b"S "`` (padded, as some cameras write it)
    was the northern hemisphere; GPSAltitudeRef 3 (EXIF 3.0: below the ellipsoid) was above it;
    an unusable GPSHPositioningError (0) kept GPSDOP from being read."""
    import piexif
    src = FIX / "05.jpg"
    north = read_photo_meta(src)
    south = read_photo_meta(_with_exif(src, tmp_path / "s.jpg", lambda e: e["GPS"].__setitem__(
        piexif.GPSIFD.GPSLatitudeRef, b"S ")))
    assert south.lat_deg == pytest.approx(-north.lat_deg)

    def below(e):
        e["GPS"][piexif.GPSIFD.GPSAltitudeRef] = 3
        e["GPS"][piexif.GPSIFD.GPSAltitude] = (430, 1)
    assert read_photo_meta(_with_exif(src, tmp_path / "b.jpg", below)).alt_m == pytest.approx(-430.0)

    def dop(e):
        e["GPS"][piexif.GPSIFD.GPSHPositioningError] = (0, 1)
        e["GPS"][piexif.GPSIFD.GPSDOP] = (35, 10)
    assert read_photo_meta(_with_exif(src, tmp_path / "d.jpg", dop)).gps_accuracy_m == pytest.approx(3.5)
    bad = read_photo_meta(_with_exif(src, tmp_path / "x.jpg", lambda e: e["GPS"].__setitem__(
        piexif.GPSIFD.GPSLatitudeRef, b"Q")))
    assert not bad.has_gps and "GPS tags unreadable" in caplog.text


def test_focal_tags_written_as_text_give_no_prior_not_a_traceback(tmp_path, caplog):
    """FocalLength = "4.2mm" as ASCII (as some software writes it): float() raised ValueError
    out of read_photo_meta, and reconstruct and add-photos ended with a traceback."""
    src = sorted(FIX.glob("*.jpg"))[0]
    im = Image.open(src)
    exif = im.getexif()
    ifd = exif.get_ifd(0x8769)                 # the Exif IFD
    ifd[0x920A] = "4.2mm"                      # FocalLength
    ifd[0xA405] = "28mm"                       # FocalLengthIn35mmFilm
    dst = tmp_path / "text_focal.jpg"
    im.save(dst, exif=exif, quality=92)
    import exifread

    with open(dst, "rb") as f:
        assert str(exifread.process_file(f, details=False)["EXIF FocalLength"]) == "4.2mm"
    with caplog.at_level("WARNING"):
        m = read_photo_meta(dst)
    assert m.focal_px is None and m.has_gps == read_photo_meta(src).has_gps
    assert "FocalLength is '4.2mm', not a number; no focal prior from it" in caplog.text
