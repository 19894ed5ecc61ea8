"""Photo metadata from EXIF: size, focal length prior, GPS fix, capture time.

Read with exifread (tags), Pillow (size) and a full decode to catch corrupt files (libjpeg-turbo
through simplejpeg for JPEGs, which reports damaged data that Pillow decodes without a word).
Frames: GPS is WGS84 (degrees, metres above the ellipsoid/sea level as the camera writes it);
the focal prior is in pixels of the stored image (max side convention, as COLMAP uses).
"""
from __future__ import annotations

import json
import logging
import math
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from fractions import Fraction
from pathlib import Path

import exifread
import numpy as np
from PIL import Image, UnidentifiedImageError

from sitelens.errors import FormatError

logger = logging.getLogger(__name__)
# exifread logs "PNG file does not have exif data." and the like at WARNING for every such
# photo; a photo without EXIF is reported once, by name, by the scan (photos_without_exif)
logging.getLogger("exifread").setLevel(logging.ERROR)

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff"})
#: libjpeg's warnings about the picture's data (jerror.h: JWRN_HIT_MARKER, JWRN_MUST_RESYNC,
#: JWRN_HUFF_BAD_CODE, JWRN_ARITH_BAD_CODE, JWRN_EXTRANEOUS_DATA, JWRN_JPEG_EOF); not, e.g.,
#: JWRN_BOGUS_ICC ("Corrupt JPEG data: bad ICC marker"), whose pixels are whole
JPEG_DAMAGE_WARNINGS = ("premature end of data segment", "instead of RST", "bad Huffman code",
                        "bad arithmetic code", "extraneous bytes before marker", "Premature end of JPEG file")
MAX_PADDING_BYTES = 16      # extraneous bytes before a marker still taken for a camera's padding

#: Sensor width in millimetres of common site cameras (phones, drones), keyed by
#: lower-case "make model": nominal widths of the sensor's size class. Used with EXIF
#: FocalLength where it agrees with the maker's FocalLengthIn35mmFilm or that tag is absent
#: (``focal_prior_px``).
SENSOR_WIDTH_MM: dict[str, float] = {
    "apple iphone 4s": 4.54,
    "apple iphone 5": 4.54,
    "apple iphone 6": 4.80,
    "apple iphone 7": 4.80,
    "apple iphone 8": 4.80,
    "apple iphone x": 4.80,
    "apple iphone 11": 5.76,
    "apple iphone 12": 5.76,
    "apple iphone 13": 7.01,
    "samsung sm-g950f": 5.76,
    "samsung sm-g991b": 7.30,
    "google pixel 3": 5.76,
    "google pixel 6": 8.20,
    "dji fc300s": 6.17,   # Phantom 3 Advanced/Professional
    "dji fc300x": 6.17,
    "dji fc330": 6.17,    # Phantom 4
    "dji fc220": 6.17,    # Mavic Pro
    "dji fc6310": 13.2,   # Phantom 4 Pro
    "dji fc6310s": 13.2,
    "dji fc3170": 6.40,   # Mavic Air 2
    "dji fc7303": 6.17,   # Mini 2
    "dji fc3411": 13.2,   # Air 2S
    "hasselblad l1d-20c": 13.2,  # Mavic 2 Pro
    "hasselblad l2d-20c": 17.3,  # Mavic 3
    "dji zenmuse p1": 35.9,
    "gopro hero4 black": 6.17,
    "gopro hero7 black": 6.17,
    "sitelens synthcam": 6.4,   # sitelens.synth.photos
}

#: COLMAP's default when nothing is known: f = 1.2 * max(width, height).
DEFAULT_FOCAL_FACTOR = 1.2


@dataclass(frozen=True)
class PhotoMeta:
    """What sitelens needs of one photo.

    focal_px: focal length prior in pixels of this image (None when EXIF gives nothing);
    focal_source: "xmp_calibrated" (DJI's factory CalibratedFocalLength) | "exif_35mm" |
    "exif_sensor_table" | "none" | "implausible" (a broken tag: no prior);
    lat_deg/lon_deg/alt_m: WGS84 GPS fix (alt may be None), None without GPS;
    capture_time: ISO 8601 string or None; gps_accuracy_m: the fix's stated horizontal accuracy
    in metres: GPSHPositioningError, else GPSDOP read as metres (OpenSfM's convention); None
    when the photo states neither (an RTK drone's XMP RtkStdLon/RtkStdLat wins over both);
    gps_accuracy_v_m: the stated vertical accuracy (XMP RtkStdHgt), None when not stated;
    gps_rtk: the GNSS solution DJI's XMP RtkFlag names ("fixed", "float", "single", "none"), None
    without one; orientation: the EXIF Orientation tag (1–8; 1 when absent or
    invalid): how the stored pixels are turned for display. width/height and COLMAP's camera are
    the stored pixels (6 and 8: a portrait photo stored sideways); ``visual_up_camera`` gives its
    upward direction in that camera frame.
    """

    path: Path
    width: int
    height: int
    make: str | None
    model: str | None
    focal_mm: float | None
    focal_35mm: float | None
    focal_px: float | None
    focal_source: str
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None
    capture_time: str | None
    has_exif: bool
    gps_accuracy_m: float | None = None
    orientation: int = 1
    gps_accuracy_v_m: float | None = None
    gps_rtk: str | None = None

    @property
    def has_gps(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None

    @property
    def focal_px_or_default(self) -> float:
        """The prior, or COLMAP's default 1.2 * max side when EXIF has none (pixels)."""
        return self.focal_px if self.focal_px is not None else DEFAULT_FOCAL_FACTOR * max(self.width, self.height)


def _ratio(value) -> float:
    """An exifread Ratio / int / list of one → float."""
    if isinstance(value, list):
        value = value[0]
    if hasattr(value, "num") and hasattr(value, "den"):
        return float(Fraction(value.num, value.den)) if value.den else float("nan")
    return float(value)


def _focal_tag(tags: dict, name: str, path: Path) -> float | None:
    """A focal-length tag as millimetres; None (no prior from it, with a warning) where it is
    no number: some software writes the ASCII text "4.2mm", which would end the whole run."""
    v = _tag(tags, name)
    if not v:
        return None
    try:
        return _ratio(v)
    except (TypeError, ValueError):
        logger.warning("%s: %s is %r, not a number; no focal prior from it", path, name.split()[-1], str(v)[:40])
        return None


def _tag(tags: dict, name: str):
    t = tags.get(name)
    return None if t is None else t.values


def _dms(values, ref: str | None) -> float:
    """Degrees, minutes, seconds and the hemisphere (N/S, E/W; padded as some cameras write it,
    ``"S "``); ValueError for a reference that is none of these, or a part that is no number
    (a zero denominator). Minutes or seconds of 0/0 are 0: cameras that give decimal minutes
    write the seconds so."""
    parts = []
    for i, v in enumerate(values[:3]):
        if i and getattr(v, "num", None) == 0 and getattr(v, "den", None) == 0:
            parts.append(0.0)
        else:
            parts.append(_ratio(v))
    if not all(math.isfinite(x) for x in parts):
        raise ValueError(f"{', '.join(str(v) for v in values[:3])}: a zero denominator")
    deg = sum(x / 60.0**i for i, x in enumerate(parts))
    r = (ref or "").strip().strip("\x00").upper()
    if r not in ("", "N", "S", "E", "W"):
        raise ValueError(f"hemisphere reference {ref!r}")
    return -deg if r in ("S", "W") else deg


#: the date-time layouts of EXIF DateTime* tags: the standard's colons, and the dashes and slashes
#: some apps and editors write ("2026-05-04 09:00:00", "2026/05/04 09:00:00")
EXIF_DATETIME_FORMATS = ("%Y:%m:%d %H:%M:%S", "%Y-%m-%d %H:%M:%S", "%Y/%m/%d %H:%M:%S")


def _exif_datetime(text: str) -> datetime | None:
    """An EXIF DateTime* value (local time, no zone) in any of ``EXIF_DATETIME_FORMATS``; None
    when it is in none (blank, "0000:00:00 00:00:00", garbage)."""
    for fmt in EXIF_DATETIME_FORMATS:
        try:
            return datetime.strptime(text.strip().strip("\x00").strip(), fmt)
        except ValueError:
            continue
    return None


def _capture_time(tags: dict) -> str | None:
    for name in ("EXIF DateTimeOriginal", "EXIF DateTimeDigitized", "Image DateTime"):
        v = _tag(tags, name)
        t = _exif_datetime(str(v)) if v else None
        if t is not None:
            return t.isoformat()
    desc = _tag(tags, "Image ImageDescription")  # Mapillary app: JSON with MAPCaptureTime
    if desc and str(desc).lstrip().startswith("{"):
        try:
            doc = json.loads(str(desc))
            t = doc.get("MAPCaptureTime")
            if isinstance(t, str) and t:
                return _mapillary_local_time(datetime.strptime(t, "%Y_%m_%d_%H_%M_%S_%f"), doc.get("MAPLocalTimeZone"))
        except (ValueError, AttributeError, RecursionError):   # not JSON, no object, nested too deep
            pass
    return None


def _mapillary_local_time(utc: datetime, zone) -> str:
    """Mapillary's MAPCaptureTime is UTC: the local time, as DateTimeOriginal gives it, where
    MAPLocalTimeZone states the offset ("Europe/Stockholm (GMT+2) offset 7200 (Daylight)"),
    else the UTC time marked as such (``+00:00``)."""
    m = re.search(r"offset (-?\d+)", zone) if isinstance(zone, str) else None
    if m and abs(int(m.group(1))) <= 14 * 3600:
        return (utc + timedelta(seconds=int(m.group(1)))).isoformat(timespec="milliseconds")
    return utc.replace(tzinfo=timezone.utc).isoformat(timespec="milliseconds")


#: 35 mm-equivalent focal lengths a photo can have (fisheye to long telephoto); an EXIF focal
#: outside is a broken tag, and is no prior
PLAUSIBLE_FOCAL_35MM = (6.0, 2000.0)
#: GPS altitudes (m) a site photo can have: below the Dead Sea shore to far above any drone
PLAUSIBLE_ALTITUDE_M = (-1000.0, 20000.0)
#: how far (mm) a table focal's 35 mm equivalent may be from the camera's FocalLengthIn35mmFilm
#: and still agree with it: that tag is a whole number of mm, rounded
F35_ROUNDING_MM = 0.6
#: the smallest side (px) and the longest aspect a photo for SfM may have (COLMAP's resize
#: crashes on a 20000×10 strip; a thumbnail holds too few features)
MIN_PHOTO_SIDE_PX, MAX_PHOTO_ASPECT = 64, 20.0
#: the longest side (px) a photo may have: sfm.MAX_IMAGE_SIZE, the largest --max-image-size.
#: Pillow's decompression-bomb guard (2 × 89 MP by default) would refuse a 200 MP photo; the
#: guard is opened to this side squared while a photo's header is read (``_photo_size_limit``)
MAX_PHOTO_SIDE_PX = 65_536
_PIL_LIMIT_LOCK = threading.Lock()


@contextmanager
def _photo_size_limit() -> Iterator[None]:
    """Pillow's ``Image.MAX_IMAGE_PIXELS`` raised to ``MAX_PHOTO_SIDE_PX``² for the block (Pillow
    checks it as it opens a file, before any pixel is decoded), and put back after it."""
    with _PIL_LIMIT_LOCK:
        before = Image.MAX_IMAGE_PIXELS
        if before is not None:
            Image.MAX_IMAGE_PIXELS = max(before, MAX_PHOTO_SIDE_PX * MAX_PHOTO_SIDE_PX)
        try:
            yield
        finally:
            Image.MAX_IMAGE_PIXELS = before


def plausible_focal(f_px: float, longest: int) -> bool:
    """Whether a focal (px) on a photo whose longer side is ``longest`` px is a lens's
    (``PLAUSIBLE_FOCAL_35MM`` as 35 mm equivalent), not a broken tag."""
    return PLAUSIBLE_FOCAL_35MM[0] <= 36.0 * f_px / longest <= PLAUSIBLE_FOCAL_35MM[1]


def focal_prior_px(width: int, height: int, make: str | None, model: str | None,
                   focal_mm: float | None, focal_35mm: float | None) -> tuple[float | None, str]:
    """Focal length prior in pixels of the stored image and where it came from.

    FocalLengthIn35mmFilm is read against the 36 mm frame width (f_px = f35 / 36 mm · max side
    px, as OpenSfM and COLMAP read it). A sensor width from the table with FocalLength is more
    precise (EXIF writes the 35 mm figure as a whole number of mm) and wins where the two agree
    to that rounding (``F35_ROUNDING_MM``); where they disagree the table's nominal width is not
    this camera's, and the maker's 35 mm figure is taken. Evidence: on the DJI FC300S
    (Brighton Beach, 4000×2250, 40 m above take-off by its XMP RelativeAltitude) the table's
    6.17 mm gives 2340 px, the maker's 20 mm 2222 px. With the focal held fixed in mapping the
    depth below the cameras scales with it: at 2340 px the ground came out 2.75 m below
    OpenDroneMap's model of the flight (cameras 42.8 m above it), at 2222 px 0.76 m below
    (40.8 m). On the Lund iPhone 4S (calibration ≈ 890 px) both readings are long: 965 px from
    the table, 995 px from the 35 mm figure (the diagonal reading: 1035). A broken tag (an
    implausible focal) gives way to the other.
    """
    key = f"{(make or '').strip()} {(model or '').strip()}".lower().strip()
    sensor = SENSOR_WIDTH_MM.get(key)
    longest = max(width, height)
    table = focal_mm / sensor * longest if sensor and focal_mm and focal_mm > 0 else None
    f35 = focal_35mm / 36.0 * longest if focal_35mm and focal_35mm > 0 else None
    if table is None and f35 is None:
        return None, "none"
    table = table if table is not None and plausible_focal(table, longest) else None
    if f35 is not None and plausible_focal(f35, longest):
        if table is not None and abs(36.0 * table / longest - focal_35mm) <= F35_ROUNDING_MM:
            return table, "exif_sensor_table"
        return f35, "exif_35mm"
    return (table, "exif_sensor_table") if table is not None else (None, "implausible")


def _without_header_padding(data: bytes) -> bytes:
    """data with any bytes between the header segments (SOI up to the first SOS) removed: the
    padding some cameras write there. Unchanged where the header cannot be walked."""
    if not data.startswith(b"\xff\xd8"):
        return data
    out, i = bytearray(data[:2]), 2
    while i + 4 <= len(data):
        j = data.find(b"\xff", i)
        if j < 0:
            return data
        i = j
        while i < len(data) and data[i] == 0xFF:      # fill bytes before a marker
            i += 1
        if i >= len(data):
            return data
        marker = data[i]
        seg_len = int.from_bytes(data[i + 1:i + 3], "big")
        if seg_len < 2:
            return data
        out += b"\xff" + data[i:i + 1 + seg_len]
        i += 1 + seg_len
        if marker == 0xDA:                            # start of scan: the rest is the picture
            return bytes(out + data[i:])
    return data


def check_jpeg_data(path: Path, data: bytes) -> bool:
    """Decode a JPEG's entropy-coded data with libjpeg-turbo (simplejpeg), which stops at its
    first warning, where Pillow and OpenCV only print or ignore it: FormatError for damaged data
    (bytes lost or overwritten mid-stream: part of the picture is garbage; a truncated file).

    A few extraneous bytes before a marker (up to ``MAX_PADDING_BYTES``: some cameras pad so)
    are no damage: between header segments they are taken out and the data decoded again;
    before the end-of-image marker the picture was whole. More are damage: a scan decoded short
    of its data (bytes changed, inserted or zeroed mid-stream gave ≥ 78 extraneous bytes in all
    230 trials on ten Lund photos). Returns False where libjpeg-turbo does not judge the file (a
    JPEG flavour it does not decode to grey, a warning that is not about the data, a few
    extraneous bytes between the scans of a progressive JPEG): Pillow's full decode decides
    then. True when the data are whole."""
    import simplejpeg

    attempt, stripped = data, False
    while True:
        try:
            simplejpeg.decode_jpeg(attempt, colorspace="GRAY", min_factor=8, min_height=1, min_width=1, strict=True)
            return True
        except ValueError as e:
            msg = str(e)
        if not any(w in msg for w in JPEG_DAMAGE_WARNINGS):
            return False
        extra = re.search(r"(\d+) extraneous bytes before marker 0x([0-9a-f]{2})", msg)
        if not extra or int(extra.group(1)) > MAX_PADDING_BYTES:
            raise FormatError(f"{path}: corrupt JPEG ({msg}): part of the picture is lost")
        if not stripped:
            logger.warning("%s: %s (padding); the photo is used", path, msg)
        if extra.group(2) == "d9":                    # the end-of-image marker: the picture was whole
            return True
        without = _without_header_padding(attempt)
        if stripped or without == attempt:            # padding between scans: Pillow decides
            return False
        attempt, stripped = without, True


#: DJI's XMP RtkFlag: the GNSS solution of the photo's fix (Phantom 4 RTK, Matrice, Mavic 3 Enterprise)
DJI_RTK_FLAGS = {0: "none", 16: "single", 34: "float", 50: "fixed"}
#: (horizontal, vertical) σ in metres of an RTK-fixed photo whose XMP states none
RTK_FIXED_SIGMA_M = (0.05, 0.10)
_XMP_PACKET = re.compile(rb"<x:xmpmeta.*?</x:xmpmeta>", re.S)
_DJI_FIELD = re.compile(r'drone-dji:(\w+)\s*=\s*"([^"]*)"|<drone-dji:(\w+)>([^<]*)</drone-dji:\3>')
XMP_SEARCH_BYTES = 1 << 20                    # the XMP packet sits in the header (APP1), near the start


def dji_xmp(data: bytes) -> dict[str, str]:
    """The drone-dji fields of the first XMP packet in ``data`` (a photo's first bytes): name →
    text, from attributes (``drone-dji:Name="v"``, as DJI writes them) and elements; {} without
    a packet or such fields."""
    m = _XMP_PACKET.search(data[:XMP_SEARCH_BYTES])
    if m is None:
        return {}
    text = m.group(0).decode("utf-8", errors="replace")
    out: dict[str, str] = {}
    for a_name, a_val, e_name, e_val in _DJI_FIELD.findall(text):
        out.setdefault(a_name or e_name, (a_val if a_name else e_val).strip())
    return out


def _xmp_num(xmp: dict[str, str], key: str, lo: float, hi: float) -> float | None:
    """xmp[key] as a number within (lo, hi); None when absent, unreadable or outside."""
    try:
        v = float(xmp[key])
    except (KeyError, ValueError):
        return None
    return v if lo < v < hi else None


def xmp_rtk(xmp: dict[str, str], path: Path) -> tuple[str | None, float | None, float | None]:
    """(solution, σ horizontal m, σ vertical m) of an RTK drone's fix from its DJI XMP: the
    solution RtkFlag names, and for a float or fixed one the stated RtkStdLon/RtkStdLat (the
    larger) and RtkStdHgt, or ``RTK_FIXED_SIGMA_M`` for a fixed one that states none; σ's None
    otherwise (the EXIF accuracy, if any, then stands)."""
    flag = _xmp_num(xmp, "RtkFlag", -1, 1000)
    if flag is None:
        if "RtkFlag" in xmp:
            logger.warning("%s: XMP drone-dji:RtkFlag %r unreadable; ignored", path, xmp["RtkFlag"])
        return None, None, None
    solution = DJI_RTK_FLAGS.get(int(flag), "none")
    if solution not in ("fixed", "float"):
        return solution, None, None
    lon, lat = _xmp_num(xmp, "RtkStdLon", 0, 1e4), _xmp_num(xmp, "RtkStdLat", 0, 1e4)
    hgt = _xmp_num(xmp, "RtkStdHgt", 0, 1e4)
    if lon is None or lat is None:
        return (solution, *RTK_FIXED_SIGMA_M) if solution == "fixed" else (solution, None, None)
    return solution, max(lon, lat), hgt


def xmp_focal_px(xmp: dict[str, str], width: int, height: int, path: Path) -> float | None:
    """DJI's factory calibration (XMP CalibratedFocalLength, pixels of the full-size photo) in
    pixels of this image: scaled by the image's size against the calibration's optical centre
    (CalibratedOpticalCenterX/Y, about half the full size) when the photo was resized; None
    without it, or when the centre does not fit this image's shape (a crop)."""
    f = _xmp_num(xmp, "CalibratedFocalLength", 0, 1e6)
    if f is None:
        return None
    cx, cy = _xmp_num(xmp, "CalibratedOpticalCenterX", 0, 1e6), _xmp_num(xmp, "CalibratedOpticalCenterY", 0, 1e6)
    scale = 1.0
    if cx is not None and cy is not None:
        sx, sy = width / (2 * cx), height / (2 * cy)
        if abs(sx - sy) > 0.05 * max(sx, sy) or not 0.05 < sx < 20:
            logger.warning("%s: XMP CalibratedOpticalCenter %.0f,%.0f does not fit a %dx%d photo; "
                           "its CalibratedFocalLength is not used", path, cx, cy, width, height)
            return None
        scale = 1.0 if abs(sx - 1) < 0.05 else (sx + sy) / 2
    f *= scale
    if not plausible_focal(f, max(width, height)):
        logger.warning("%s: XMP CalibratedFocalLength %s px is implausible; not used", path, xmp["CalibratedFocalLength"])
        return None
    return f


def read_photo_meta(path: Path) -> PhotoMeta:
    """Decode the image fully (a corrupt or truncated file raises FormatError: ``check_jpeg_data``
    for JPEGs, Pillow for other files) and read its EXIF."""
    path = Path(path)
    data = b""
    try:
        if path.stat().st_size == 0:
            raise FormatError(f"{path}: an empty file (0 bytes), not a photo")
        with _photo_size_limit():
            im = Image.open(path)
        with im:
            width, height = im.size
            if max(width, height) > MAX_PHOTO_SIDE_PX:
                raise FormatError(f"{path}: {width}x{height} px is too large a picture to read "
                                  f"(longest side at most {MAX_PHOTO_SIDE_PX} px)")
            if im.format in ("JPEG", "MPO"):
                data = path.read_bytes()
            if not data or not check_jpeg_data(path, data):
                im.load()
    except FormatError:
        raise
    except Image.DecompressionBombError as e:
        raise FormatError(f"{path}: too large a picture to read ({e})") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise FormatError(f"{path}: not a readable image ({e})") from e
    if min(width, height) < MIN_PHOTO_SIDE_PX or max(width, height) > MAX_PHOTO_ASPECT * min(width, height):
        raise FormatError(f"{path}: {width}x{height} px is no photo for structure from motion "
                          f"(sides of at least {MIN_PHOTO_SIDE_PX} px, aspect at most {MAX_PHOTO_ASPECT:.0f}:1)")
    with open(path, "rb") as f:
        try:
            tags = exifread.process_file(f, details=False)
        except Exception as e:  # exifread raises assorted errors on broken EXIF blocks
            logger.warning("%s: EXIF block unreadable (%s); treated as no EXIF", path, e)
            tags = {}
    make = str(_tag(tags, "Image Make")).strip() if _tag(tags, "Image Make") else None
    model = str(_tag(tags, "Image Model")).strip() if _tag(tags, "Image Model") else None
    focal_mm = _focal_tag(tags, "EXIF FocalLength", path)
    focal_35 = _focal_tag(tags, "EXIF FocalLengthIn35mmFilm", path)
    focal_px, source = focal_prior_px(width, height, make, model, focal_mm, focal_35)
    if not data:                                   # not a JPEG: its first bytes, for the XMP
        with open(path, "rb") as f:
            data = f.read(XMP_SEARCH_BYTES)
    xmp = dji_xmp(data)
    calibrated = xmp_focal_px(xmp, width, height, path) if xmp else None
    if calibrated is not None:
        focal_px, source = calibrated, "xmp_calibrated"
    elif source == "implausible":
        logger.warning("%s: EXIF focal length %s mm (35 mm equivalent %s mm) is implausible; no focal prior",
                       path, focal_mm, focal_35)

    lat = lon = alt = acc = None
    la, lo = _tag(tags, "GPS GPSLatitude"), _tag(tags, "GPS GPSLongitude")
    if la and lo:
        try:
            lat = _dms(la, str(_tag(tags, "GPS GPSLatitudeRef") or "N"))
            lon = _dms(lo, str(_tag(tags, "GPS GPSLongitudeRef") or "E"))
            a = _tag(tags, "GPS GPSAltitude")
            if a:
                alt = _ratio(a)
                ref = _tag(tags, "GPS GPSAltitudeRef")
                # EXIF 3.0: 0 above sea level, 1 below it, 2 above the ellipsoid, 3 below it
                if ref and int(ref[0] if isinstance(ref, list) else ref) in (1, 3):
                    alt = -alt
            for key in ("GPS GPSHPositioningError", "GPS Tag 0x001F", "GPS GPSDOP"):
                v = _tag(tags, key)
                a = _ratio(v) if v else None
                if a is not None and 0 < a < 1e4:    # an unusable one (0, 5/0) leaves the next its say
                    acc = a
                    break
            if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat == 0 and lon == 0):
                logger.warning("%s: GPS GPSLatitude/GPSLongitude out of range or 0,0; ignored", path)
                lat = lon = alt = acc = None
            elif alt is not None and not PLAUSIBLE_ALTITUDE_M[0] <= alt <= PLAUSIBLE_ALTITUDE_M[1]:  # NaN too
                logger.warning("%s: GPS GPSAltitude %s m is unreadable or implausible; altitude ignored", path, alt)
                alt = None
        except (ValueError, ZeroDivisionError, TypeError, IndexError) as e:
            logger.warning("%s: GPS tags unreadable (%s); ignored", path, str(e)[:80])
            lat = lon = alt = acc = None
    rtk, acc_v = None, None
    if lat is not None and xmp:
        rtk, rtk_h, rtk_v = xmp_rtk(xmp, path)
        if rtk_h is not None:
            acc, acc_v = rtk_h, rtk_v
    return PhotoMeta(path=path, width=width, height=height, make=make, model=model,
                     focal_mm=focal_mm, focal_35mm=focal_35, focal_px=focal_px, focal_source=source,
                     lat_deg=lat, lon_deg=lon, alt_m=alt, capture_time=_capture_time(tags),
                     has_exif=_has_camera_exif(tags), gps_accuracy_m=acc, orientation=_orientation(tags, path),
                     gps_accuracy_v_m=acc_v, gps_rtk=rtk)


#: exifread key prefixes (IFD names) of what a camera writes: the EXIF and GPS IFDs; of IFD0
#: (the TIFF's own structure for a .tif: ImageWidth, StripOffsets, …) only ``CAMERA_IFD0_TAGS``
CAMERA_TAG_PREFIXES = ("EXIF ", "GPS ")
CAMERA_IFD0_TAGS = frozenset({"Image Make", "Image Model"})


def _has_camera_exif(tags: dict) -> bool:
    """Whether exifread's tags hold camera metadata (an EXIF or GPS tag, Make or Model), not
    only the structural tags every TIFF carries."""
    return any(k.startswith(CAMERA_TAG_PREFIXES) or k in CAMERA_IFD0_TAGS for k in tags)


def _orientation(tags: dict, path: Path) -> int:
    """The EXIF Orientation tag, 1 when absent; an invalid value is 1, with a warning."""
    v = _tag(tags, "Image Orientation")
    if v is None:
        return 1
    try:
        o = int(v[0] if isinstance(v, list) else v)
    except (TypeError, ValueError, IndexError):
        o = 0
    if not 1 <= o <= 8:
        logger.warning("%s: EXIF Orientation %s is not 1–8; the pixels are taken as stored", path, v)
        return 1
    return o


# the visual up and right of a photo in its camera frame (COLMAP: x right, y down, z forward, of the
# stored pixels), by EXIF Orientation (TIFF 6.0: where the 0th row and 0th column are shown)
_UP_RIGHT = {1: ((0, -1, 0), (1, 0, 0)), 2: ((0, -1, 0), (-1, 0, 0)), 3: ((0, 1, 0), (-1, 0, 0)),
             4: ((0, 1, 0), (1, 0, 0)), 5: ((-1, 0, 0), (0, 1, 0)), 6: ((-1, 0, 0), (0, -1, 0)),
             7: ((1, 0, 0), (0, -1, 0)), 8: ((1, 0, 0), (0, 1, 0))}


def visual_up_camera(orientation: int) -> tuple[float, float, float]:
    """Unit vector, in the camera frame of the stored pixels, pointing to the top of the photo
    as shown: (0, −1, 0) for orientation 1, (−1, 0, 0) for 6 (a portrait photo turned 90° clockwise
    for display), (1, 0, 0) for 8. Unknown values are taken as 1."""
    return _UP_RIGHT.get(orientation, _UP_RIGHT[1])[0]


def as_shown(pixels: np.ndarray, orientation: int) -> np.ndarray:
    """An (H, W, …) image of the stored pixels turned (and mirrored) as its EXIF Orientation says
    it is shown (Pillow's ``ImageOps.exif_transpose``); unknown values leave it as stored."""
    ops = {2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
           5: lambda a: np.swapaxes(a, 0, 1), 6: lambda a: np.rot90(a, -1), 7: lambda a: np.rot90(a, -1)[::-1],
           8: lambda a: np.rot90(a, 1)}
    op = ops.get(orientation)
    return pixels if op is None else np.ascontiguousarray(op(pixels))


def is_turned(orientation: int) -> bool:
    """Whether a photo of this EXIF Orientation is shown a quarter turn from its stored pixels
    (5–8: its shown width is the stored height)."""
    return orientation in (5, 6, 7, 8)


def visual_right_camera(orientation: int) -> tuple[float, float, float]:
    """Unit vector, in the camera frame of the stored pixels, pointing to the right of the photo
    as shown (the horizon's direction in an upright photo)."""
    return _UP_RIGHT.get(orientation, _UP_RIGHT[1])[1]
