"""Drone telemetry: DJI video subtitles (.SRT, every firmware layout seen) and a plain CSV.

A :class:`Telemetry` is a time-sorted sequence of :class:`TelemetryRecord`; ``t_s`` is seconds
from the start of the recording (the subtitle cue's start time for an SRT), so a video frame
is matched by time (``index / fps``), never by record index: legacy DJI SRTs carry one record
per second while the video runs at 30 fps.

SRT layouts understood (labels are detected per block, so a file that switches layout midway
is read too):

* bracketed key/value (Mavic 2/3, Air 2/2S, Mini 2/3): ``[latitude: …] [longitude: …]`` (or DJI's
  misspelt ``longtitude``), ``[rel_alt: … abs_alt: …]``, ``[altitude: …]``, ``[focal_len: …]``,
  ``[gb_yaw: … gb_pitch: … gb_roll: …]``, ``FrameCnt``/``SrtCnt``, a date-time line;
* legacy Mavic Pro / Phantom (1 Hz): ``HOME(lon, lat) date time``, ``GPS(lon, lat, satellites)``
  — longitude first, DJI's order for that firmware, checked against HOME and |lat| ≤ 90 —
  with ``BAROMETER:h`` or ``Hb:h Hs:h`` (height above the take-off point);
* Matrice 300: a date-time line and ``GPS(lat, lon, altM) BAROMETER:hM`` — latitude first, told
  apart by the altitude with its ``M`` in the third place;
* Mini / Phantom 4 (Pro, RTK) comma style: ``GPS (lon, lat, satellites)``, ``HOME (lon, lat, altm)``,
  ``H …m`` (height above take-off), ``F.PRY (pitch°, roll°, yaw°)`` aircraft and
  ``G.PRY (pitch°, roll°, yaw°)`` gimbal attitude.

``N/A`` values, and a 0, 0 position, mean "no fix" and give ``None``. Anything else that does not
parse is a :class:`FormatError` naming the file, block, line and field. A truncated last block
(the end of a file cut off while recording: a label without its value, fewer labels than the
block before, or a file that ends without a newline on a digit or a separator ``.,:/+-``, where
the last number may be cut short) is dropped with a warning; so is a CSV's last row with fewer
cells than its header (a short row elsewhere is an error).
"""
from __future__ import annotations

import bisect
import csv
import io
import logging
import math
import os
import re
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from sitelens.errors import FormatError
from sitelens.geo.earth import EnuFrame

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelemetryRecord:
    """One telemetry sample. Angles in degrees, DJI gimbal convention (see :mod:`sitelens.geo.camera`).

    ``t_s``: seconds from the recording start; ``frame``: the file's frame counter (``FrameCnt``,
    ``SrtCnt`` or the CSV ``frame`` column), None where the file has none. ``lat``/``lon``: WGS84
    degrees; ``abs_alt_m``: metres above sea level as the drone reports it; ``rel_alt_m``: metres
    above the take-off point. ``gimbal_*``: camera attitude (yaw clockwise from north, pitch 0
    horizontal and −90 nadir, roll about the optical axis); ``drone_*``: aircraft attitude.
    ``focal_len_mm``: as DJI writes it (35 mm-equivalent on most models). ``timestamp``: the
    drone's local clock, naive. Every field but ``t_s`` is None where the file lacks it.
    """

    t_s: float
    frame: int | None = None
    lat: float | None = None
    lon: float | None = None
    abs_alt_m: float | None = None
    rel_alt_m: float | None = None
    gimbal_yaw_deg: float | None = None
    gimbal_pitch_deg: float | None = None
    gimbal_roll_deg: float | None = None
    drone_yaw_deg: float | None = None
    drone_pitch_deg: float | None = None
    drone_roll_deg: float | None = None
    focal_len_mm: float | None = None
    timestamp: datetime | None = None
    home_lat: float | None = None
    home_lon: float | None = None

    @property
    def has_position(self) -> bool:
        return self.lat is not None and self.lon is not None


_ANGLE_FIELDS = ("gimbal_yaw_deg", "gimbal_pitch_deg", "gimbal_roll_deg",
                 "drone_yaw_deg", "drone_pitch_deg", "drone_roll_deg")
_LINEAR_FIELDS = ("lat", "abs_alt_m", "rel_alt_m", "focal_len_mm", "home_lat")
_WRAPPED_FIELDS = ("lon", "home_lon") + _ANGLE_FIELDS


def _lerp_wrapped(a: float, b: float, w: float) -> float:
    """Interpolate degrees on the circle (shortest arc), result in (−180, 180]."""
    d = (b - a + 180.0) % 360.0 - 180.0
    v = a + w * d
    return v - 360.0 * math.floor((v + 180.0) / 360.0) if not -180.0 < v <= 180.0 else v


class Telemetry:
    """Telemetry records sorted by ``t_s``; ``source`` names the file they came from."""

    def __init__(self, records: Sequence[TelemetryRecord], source: str = "") -> None:
        self.records: tuple[TelemetryRecord, ...] = tuple(sorted(records, key=lambda r: r.t_s))
        self.source = source
        self._times = [r.t_s for r in self.records]

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[TelemetryRecord]:
        return iter(self.records)

    def __getitem__(self, i: int) -> TelemetryRecord:
        return self.records[i]

    @property
    def duration_s(self) -> float:
        return self._times[-1] - self._times[0] if self.records else 0.0

    def at(self, t_s: float, max_gap_s: float = 1.0) -> TelemetryRecord | None:
        """The telemetry at ``t_s`` seconds, or None when no record lies within ``max_gap_s``.

        Between two neighbours that are both within ``max_gap_s``, position, altitudes and
        angles are interpolated linearly (angles and longitude on the shortest arc); a field
        that one neighbour lacks is None. With only one neighbour within reach (a gap, or the
        ends of the recording) its values are held. ``frame`` is the nearer neighbour's.
        """
        if not self.records or not math.isfinite(t_s):
            return None
        i = bisect.bisect_right(self._times, t_s)
        before = self.records[i - 1] if i > 0 else None
        after = self.records[i] if i < len(self.records) else None
        if before is not None and before.t_s == t_s:
            return before
        ok_b = before is not None and t_s - before.t_s <= max_gap_s
        ok_a = after is not None and after.t_s - t_s <= max_gap_s
        if ok_b and ok_a:
            assert before is not None and after is not None
            return _interpolate(before, after, t_s)
        if ok_b or ok_a:
            rec = before if ok_b else after
            assert rec is not None
            return replace(rec, t_s=float(t_s))
        return None

    def for_frame(self, index: int, fps: float, max_gap_s: float = 1.0) -> TelemetryRecord | None:
        """The telemetry of video frame ``index`` (0-based) at ``fps``: matched by time ``index / fps``."""
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be a positive number, got {fps}")
        return self.at(index / fps, max_gap_s=max_gap_s)


def _interpolate(a: TelemetryRecord, b: TelemetryRecord, t_s: float) -> TelemetryRecord:
    w = (t_s - a.t_s) / (b.t_s - a.t_s)
    vals: dict[str, Any] = {"t_s": float(t_s), "frame": a.frame if w <= 0.5 else b.frame}
    for name in _LINEAR_FIELDS + _WRAPPED_FIELDS:
        va, vb = getattr(a, name), getattr(b, name)
        if va is None or vb is None:
            vals[name] = None
        elif name in _WRAPPED_FIELDS:
            vals[name] = _lerp_wrapped(va, vb, w)
        else:
            vals[name] = va + w * (vb - va)
    if a.timestamp is not None and b.timestamp is not None:
        vals["timestamp"] = a.timestamp + (b.timestamp - a.timestamp) * w
    else:
        vals["timestamp"] = None
    # a position exists only where both neighbours had one
    if vals["lat"] is None or vals["lon"] is None:
        vals["lat"] = vals["lon"] = None
    return TelemetryRecord(**vals)


# ---------------------------------------------------------------------------------------------
# reading

def read_telemetry(path: str | os.PathLike[str], *, fps: float | None = None) -> Telemetry:
    """Read a DJI ``.SRT`` or a telemetry CSV, deciding by content (not by the file name).

    ``fps`` is needed only for a CSV that has a ``frame`` column but no ``t_s`` column
    (``t_s = frame / fps``). Raises :class:`FormatError` naming the file, line/block and field
    for an empty, unreadable or garbled file.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise FormatError(f"{p}: cannot read telemetry: {e.strerror or e}") from None
    text: str | None = None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        if e.reason == "unexpected end of data":  # cut inside a multi-byte character (°): drop its first bytes
            text = raw[:len(raw) - (e.end - e.start)].decode("utf-8-sig", errors="replace")
            logger.warning("%s: the file ends inside a UTF-8 character (truncated file?)", p)
    if text is None:
        try:
            text = raw.decode("utf-16")
        except UnicodeDecodeError:
            raise FormatError(f"{p}: not a text file (neither UTF-8 nor UTF-16); expected a DJI .SRT or a CSV") from None
    text = text.replace("\r\n", "\n").replace("\r", "\n").lstrip("\ufeff")
    if not text.strip():
        raise FormatError(f"{p}: empty telemetry file")
    if _CUE_RE.search(text):
        tel = Telemetry(_parse_srt(text, str(p)), source=str(p))
    else:
        first = text.lstrip().split("\n", 1)[0]
        if "," in first and re.search(r"\blat\b", first, re.IGNORECASE):
            tel = Telemetry(_parse_csv(text, str(p), fps), source=str(p))
        else:
            raise FormatError(f"{p}: neither a DJI .SRT (no 'HH:MM:SS,mmm --> HH:MM:SS,mmm' cue) "
                              "nor a telemetry CSV (no header with lat, lon)")
    logger.info("%s: %d telemetry records over %.1f s", p, len(tel), tel.duration_s)
    return tel


# -- SRT ----------------------------------------------------------------------------------------

_CUE_RE = re.compile(r"^\s*(\d+):(\d{2}):(\d{2})[,.](\d{1,3})\s*-->\s*(\d+):(\d{2}):(\d{2})[,.](\d{1,3})\s*$", re.M)
_TAG_RE = re.compile(r"<[^>]*>")
_BRACKET_RE = re.compile(r"\[([^\[\]]*)\]")
_KV_RE = re.compile(r"([A-Za-z_]+)\s*:\s*([^\s\]]+)")
_GPS_RE = re.compile(r"\bGPS\s*\(\s*([^,()]*?)\s*,\s*([^,()]*?)\s*(?:,\s*([^,()]*?)\s*)?\)")
_HOME_RE = re.compile(r"\bHOME\s*\(\s*([^,()]*?)\s*,\s*([^,()]*?)\s*(?:,\s*([^,()]*?)\s*)?\)")
_PRY_RE = re.compile(r"\b([FG])\.PRY\s*\(\s*([^,()]*?)\s*,\s*([^,()]*?)\s*,\s*([^,()]*?)\s*\)")
_BARO_RE = re.compile(r"\bBAROMETER\s*:\s*(\S+)")
_HB_RE = re.compile(r"\bHb\s*:\s*(\S+)")
_H_RE = re.compile(r"(?:^|,)\s*H\s+(\S+?)m?\s*(?:,|$)", re.M)
_COUNT_RE = re.compile(r"\b(FrameCnt|SrtCnt)\s*:\s*(\S+?)\s*(?:,|$)", re.M)
_DATE_RE = re.compile(r"\b(\d{4})[-.](\d{1,2})[-.](\d{1,2})[ T]+(\d{1,2}):(\d{2}):(\d{2})(?:[.,](\d{1,3})(?:,(\d{1,3}))?)?")
_NA = {"n/a", "na", "none", "null", ""}

_BRACKET_KEYS = {"latitude": "lat", "longitude": "lon", "longtitude": "lon", "abs_alt": "abs_alt_m",
                 "rel_alt": "rel_alt_m", "altitude": "abs_alt_m", "gb_yaw": "gimbal_yaw_deg",
                 "gb_pitch": "gimbal_pitch_deg", "gb_roll": "gimbal_roll_deg", "focal_len": "focal_len_mm"}


@dataclass(frozen=True)
class _Block:
    number: int  # 1-based position in the file
    line: int  # 1-based line of the cue
    t_s: float
    text: str
    last: bool
    cut_number: bool = False  # the file ends in this block, without a newline, on a digit or separator: a value may be cut


class _Ctx:
    """Where a value came from, for error messages."""

    def __init__(self, source: str, block: _Block) -> None:
        self.source, self.block = source, block

    def error(self, field: str, msg: str) -> FormatError:
        b = self.block
        return FormatError(f"{self.source}: block {b.number} (line {b.line}): field '{field}': {msg}")

    def num(self, field: str, s: str | None, *, unit: str = "") -> float | None:
        """Parse a number; ``N/A`` → None; anything else that is not finite → FormatError."""
        if s is None:
            return None
        v = s.strip().rstrip("°")
        if unit and v.lower().endswith(unit.lower()):
            v = v[: -len(unit)]
        if v.strip().lower() in _NA:
            return None
        try:
            x = float(v)
        except ValueError:
            raise self.error(field, f"not a number: {s!r}") from None
        if not math.isfinite(x):
            raise self.error(field, f"not a finite number: {s!r}")
        return x


def _split_blocks(text: str, source: str) -> list[_Block]:
    lines = text.split("\n")
    open_end = bool(lines[-1].strip())  # the last line has no newline after it: the file may end mid-value
    cues = [(i, m) for i, line in enumerate(lines) if (m := _CUE_RE.match(line))]
    bad = [i for i, line in enumerate(lines) if "-->" in line and not _CUE_RE.match(line)]
    if bad and cues and bad[0] > cues[-1][0]:  # a cue cut off at the end of the file
        logger.warning("%s: line %d: cut-off cue %r; dropped the file's tail from there (truncated file?)",
                       source, bad[0] + 1, lines[bad[0]])
        lines = lines[:bad[0] - 1] if bad[0] > 0 and lines[bad[0] - 1].strip().isdigit() else lines[:bad[0]]
        open_end = False
    elif bad:
        raise FormatError(f"{source}: line {bad[0] + 1}: field 'cue time': not 'HH:MM:SS,mmm --> HH:MM:SS,mmm': "
                          f"{lines[bad[0]].strip()!r}")
    blocks: list[_Block] = []
    for k, (i, m) in enumerate(cues):
        last = k + 1 == len(cues)
        end = cues[k + 1][0] if not last else len(lines)
        body = lines[i + 1:end]
        if last:  # an index line after a blank line starts a next block, cut off before its cue's '-->'
            blank = next((j for j, b in enumerate(body) if not b.strip()), len(body))
            rest = [b.strip() for b in body[blank:] if b.strip()]
            if rest and rest[0].isdigit():
                logger.warning("%s: line %d: %r after the last block; dropped it (truncated file?)",
                               source, i + 2 + blank, "\n".join(body[blank:]).strip())
                body, open_end = body[:blank], False
        # the next cue's index line (a bare integer) is not part of this block
        while body and (not body[-1].strip() or (not last and body[-1].strip().isdigit())):
            body.pop()
        h, mi, s = (int(x) for x in m.groups()[:3])
        t = h * 3600 + mi * 60 + s + int(m.group(4).ljust(3, "0")) / 1000.0
        cut_number = last and open_end and bool(body) and bool(re.search(r"[\d.,:/+-]$", body[-1]))
        blocks.append(_Block(number=k + 1, line=i + 1, t_s=t, text=_TAG_RE.sub(" ", "\n".join(body)),
                             last=last, cut_number=cut_number))
    return blocks


def _check_latlon(ctx: _Ctx, lat: float | None, lon: float | None, lat_name: str, lon_name: str) -> None:
    if lat is not None and abs(lat) > 90:
        raise ctx.error(lat_name, f"latitude {lat} is outside [-90, 90]")
    if lon is not None and abs(lon) > 180:
        raise ctx.error(lon_name, f"longitude {lon} is outside [-180, 180]")


def _parse_block(ctx: _Ctx) -> tuple[dict[str, Any], set[str]]:
    """Fields of one SRT block, and the set of labels found (to spot truncation)."""
    text = ctx.block.text
    out: dict[str, Any] = {}
    found: set[str] = set()

    # bracketed key/value pairs
    pairs: dict[str, str] = {}
    for bm in _BRACKET_RE.finditer(text):
        for key, val in _KV_RE.findall(bm.group(1)):
            pairs[key.lower()] = val
    tenths = False
    if "fnum" in pairs and re.fullmatch(r"\d{3,}", pairs["fnum"]):  # [fnum : 280] = f/2.8, so focal_len 240 = 24 mm
        tenths = True
    for key, name in _BRACKET_KEYS.items():
        if key in pairs:
            if key == "altitude" and "abs_alt" in pairs:
                continue
            found.add(name)
            v = ctx.num(key, pairs[key])
            if name == "focal_len_mm" and v is not None and tenths:
                v /= 10.0
            out[name] = v
    # an unclosed bracket (a cut-off line) is a label without its value
    if text.count("[") != text.count("]"):
        found.add("unbalanced")

    # GPS(...) in its three layouts
    gm = _GPS_RE.search(text)
    if gm:
        found.update(("lat", "lon", "GPS()"))
        a, b, c = gm.group(1), gm.group(2), gm.group(3)
        third = (c or "").strip()
        if third.upper().endswith("M") and not third.lower() in _NA:  # Matrice 300: lat, lon, altitude
            lat, lon = ctx.num("GPS latitude", a), ctx.num("GPS longitude", b)
            alt = ctx.num("GPS altitude", third, unit="M")
            out["abs_alt_m"] = None if alt == 0.0 else alt  # 0.0M: no GPS altitude
            found.add("abs_alt_m")
        else:  # legacy and Mini/P4: lon, lat, satellites
            lon, lat = ctx.num("GPS longitude", a), ctx.num("GPS latitude", b)
            if c is not None:
                ctx.num("GPS satellites", c)
        out["lat"], out["lon"] = lat, lon
    hm = _HOME_RE.search(text)
    if hm:
        found.add("home")
        out["home_lon"] = ctx.num("HOME longitude", hm.group(1))
        out["home_lat"] = ctx.num("HOME latitude", hm.group(2))
        if hm.group(3) is not None:
            ctx.num("HOME altitude", hm.group(3), unit="m")
    for pm in _PRY_RE.finditer(text):
        found.add(pm.group(1) + ".PRY")
        who = "gimbal" if pm.group(1) == "G" else "drone"
        out[f"{who}_pitch_deg"] = ctx.num(f"{pm.group(1)}.PRY pitch", pm.group(2))
        out[f"{who}_roll_deg"] = ctx.num(f"{pm.group(1)}.PRY roll", pm.group(3))
        out[f"{who}_yaw_deg"] = ctx.num(f"{pm.group(1)}.PRY yaw", pm.group(4))
    for rx, label in ((_BARO_RE, "BAROMETER"), (_HB_RE, "Hb"), (_H_RE, "H")):
        m = rx.search(text)
        if m and "rel_alt_m" not in out:
            found.add("rel_alt_m")
            out["rel_alt_m"] = ctx.num(label, m.group(1), unit="m")
    cm = _COUNT_RE.search(text)
    if cm:
        found.add("frame")
        try:
            out["frame"] = int(cm.group(2))
        except ValueError:
            raise ctx.error(cm.group(1), f"not an integer: {cm.group(2)!r}") from None
    dm = _DATE_RE.search(text)
    if dm:
        found.add("timestamp")
        y, mo, d, hh, mi, ss = (int(x) for x in dm.groups()[:6])
        ms = int((dm.group(7) or "0").ljust(3, "0"))
        us = int((dm.group(8) or "0").ljust(3, "0"))
        try:
            out["timestamp"] = datetime(y, mo, d, hh, mi, ss) + timedelta(milliseconds=ms, microseconds=us)
        except ValueError:
            raise ctx.error("timestamp", f"not a valid date and time: {dm.group(0)!r}") from None
    return out, found


def _fix_order(ctx: _Ctx, out: dict[str, Any], warned: list[bool]) -> None:
    """Legacy ``GPS(a, b, n)``: DJI writes lon first; swap only if that is implausible."""
    lat, lon = out.get("lat"), out.get("lon")
    if lat is None or lon is None:
        return
    swap = False
    if abs(lat) > 90 >= abs(lon):
        swap = True
    elif out.get("home_lat") is not None and out.get("home_lon") is not None:
        d_as_is = abs(lat - out["home_lat"]) + abs(lon - out["home_lon"])
        d_swapped = abs(lon - out["home_lat"]) + abs(lat - out["home_lon"])
        swap = d_swapped < 0.1 < d_as_is
    if swap:
        out["lat"], out["lon"] = lon, lat
        if not warned[0]:
            logger.warning("%s: block %d: GPS(...) is latitude-first here, unlike DJI's usual order; swapped",
                           ctx.source, ctx.block.number)
            warned[0] = True


def _parse_srt(text: str, source: str) -> list[TelemetryRecord]:
    blocks = _split_blocks(text, source)
    if not blocks:
        raise FormatError(f"{source}: no subtitle cues found")
    records: list[TelemetryRecord] = []
    prev_found: set[str] | None = None
    any_position = False
    warned = [False]
    for block in blocks:
        ctx = _Ctx(source, block)
        if block.cut_number:  # "H 2" of "H 200.90m": would read as a wrong value
            logger.warning("%s: block %d (line %d) is cut off (the file ends inside its last number); "
                           "dropped it (truncated file?)", source, block.number, block.line)
            break
        try:
            out, found = _parse_block(ctx)
            if "GPS()" in found:
                _fix_order(ctx, out, warned)
            _check_latlon(ctx, out.get("lat"), out.get("lon"), "latitude", "longitude")
            _check_latlon(ctx, out.get("home_lat"), out.get("home_lon"), "HOME latitude", "HOME longitude")
        except FormatError:
            if block.last and records:
                logger.warning("%s: block %d (line %d) is cut off; dropped it (truncated file?)",
                               source, block.number, block.line)
                break
            raise
        truncated = prev_found is not None and bool(prev_found - found - {"unbalanced"}) or "unbalanced" in found
        if truncated and block.last and records:
            missing = sorted(prev_found - found) if prev_found else ["a closing ']'"]
            logger.warning("%s: block %d (line %d) is cut off (lacks %s that the block before had); "
                           "dropped it (truncated file?)", source, block.number, block.line, ", ".join(missing))
            break
        if "unbalanced" in found:
            raise ctx.error("[", "a '[' without its ']' (a cut-off or garbled line)")
        if any_position and "lat" not in found and prev_found is not None and "lat" in prev_found:
            raise ctx.error("latitude/longitude", "missing (the blocks before have a position); "
                            "a no-fix position is written as N/A")
        any_position = any_position or "lat" in found
        if out.get("lat") == 0.0 and out.get("lon") == 0.0:
            out["lat"] = out["lon"] = None  # DJI's "no fix"
        if (out.get("lat") is None) != (out.get("lon") is None):
            out["lat"] = out["lon"] = None
        if records and block.t_s < records[-1].t_s:
            # two logs joined, or a recording restarted: sorted by time, each frame would get
            # either log's position (11 km apart in the case met)
            raise FormatError(f"{source}: block {block.number} (line {block.line}): its cue starts at {block.t_s:.3f} s, "
                              f"before the block before it ({records[-1].t_s:.3f} s): two logs joined or a restarted "
                              "recording; give one flight's log")
        records.append(TelemetryRecord(t_s=block.t_s, **out))
        prev_found = found
    if not records:
        raise FormatError(f"{source}: no complete telemetry block")
    if len(records) < len(blocks):
        logger.warning("%s: kept %d of %d blocks", source, len(records), len(blocks))
    return records


# -- CSV ----------------------------------------------------------------------------------------

CSV_COLUMNS = ("frame", "t_s", "lat", "lon", "abs_alt_m", "rel_alt_m", "gimbal_yaw_deg",
               "gimbal_pitch_deg", "gimbal_roll_deg")
#: what :func:`write_csv` adds after ``CSV_COLUMNS`` (all read back; ``timestamp`` ISO 8601, naive)
_CSV_EXTRA = ("drone_yaw_deg", "drone_pitch_deg", "drone_roll_deg", "focal_len_mm", "timestamp", "home_lat", "home_lon")
_CSV_FLOAT = ("t_s", "lat", "lon", "abs_alt_m", "rel_alt_m") + _ANGLE_FIELDS + ("focal_len_mm", "home_lat", "home_lon")


def _cell(cell: str, limit: int = 40) -> str:
    """A cell as an error message shows it: repr, cut to about ``limit`` characters."""
    return repr(cell) if len(cell) <= limit else repr(cell[:limit]) + f"… ({len(cell)} characters)"


#: two rows at one time further apart than this (m) are two logs', not one drone's
SAME_TIME_APART_M = 10.0


def _parse_csv(text: str, source: str, fps: float | None) -> list[TelemetryRecord]:
    lines = text.splitlines(keepends=True)
    skip = next((i for i, ln in enumerate(lines) if ln.strip()), len(lines))   # blank lines before the header
    reader = csv.DictReader(io.StringIO("".join(lines[skip:])))
    header = [h.strip() for h in (reader.fieldnames or [])]
    reader.fieldnames = header
    at = skip + 1                              # the header's line
    twice = sorted({h for h in header if header.count(h) > 1})
    if twice:
        raise FormatError(f"{source}: line {at}: column {', '.join(repr(h) for h in twice)} given more than once "
                          f"(header: {','.join(header)})")
    for col in ("lat", "lon"):
        if col not in header:
            raise FormatError(f"{source}: line {at}: missing column '{col}' (header: {','.join(header)})")
    if "t_s" not in header and "frame" not in header:
        raise FormatError(f"{source}: line {at}: needs a 't_s' or a 'frame' column (header: {','.join(header)})")
    if "t_s" not in header and not (fps and fps > 0):
        raise FormatError(f"{source}: line {at}: no 't_s' column; give the video fps to time the 'frame' column")
    known = set(_CSV_FLOAT) | {"frame", "timestamp"}
    rows: list[tuple[int, dict]] = []          # (line, row), blank rows left out
    try:
        for row in reader:
            if any((v or "").strip() for v in row.values() if isinstance(v, str)):
                rows.append((reader.line_num + skip, row))
    except csv.Error as e:                     # e.g. an unclosed quote running on past the field limit
        raise FormatError(f"{source}: line {reader.line_num + skip}: not CSV the reader can split ({e}; "
                          "an unbalanced '\"'?)") from None
    records: list[TelemetryRecord] = []
    for k, (line, row) in enumerate(rows):
        if None in row:
            raise FormatError(f"{source}: line {line}: more cells than header columns")
        short = [c for c in header if row.get(c) is None]
        if short:
            got = len(header) - len(short)
            if k == len(rows) - 1 and records:     # the last row cut off as the file was written
                logger.warning("%s: line %d: %d of the header's %d cells (cut off?); dropped it (truncated file?)",
                               source, line, got, len(header))
                break
            raise FormatError(f"{source}: line {line}: {got} cells, but the header has {len(header)} columns")
        no_fix = not (row.get("lat") or "").strip() and not (row.get("lon") or "").strip()  # both empty: no fix
        vals: dict[str, Any] = {}
        for col in header:
            if col not in known:
                continue
            cell = (row.get(col) or "").strip()
            if col == "timestamp":
                try:
                    vals[col] = datetime.fromisoformat(cell) if cell else None
                except ValueError:
                    raise FormatError(f"{source}: line {line}: field 'timestamp': not an ISO date-time: {_cell(cell)}") from None
                continue
            if not cell:
                if col in ("lat", "lon") and not no_fix:
                    raise FormatError(f"{source}: line {line}: field '{col}': empty (a row without a GPS fix "
                                      "leaves both lat and lon empty)")
                if (col == "t_s") or (col == "frame" and "t_s" not in header):
                    raise FormatError(f"{source}: line {line}: field '{col}': empty")
                vals[col] = None
                continue
            try:
                x = float(cell)
            except ValueError:
                raise FormatError(f"{source}: line {line}: field '{col}': not a number: {_cell(cell)}") from None
            if not math.isfinite(x):
                raise FormatError(f"{source}: line {line}: field '{col}': not a finite number: {_cell(cell)}")
            if col == "frame":
                if x != int(x):
                    raise FormatError(f"{source}: line {line}: field 'frame': not an integer: {_cell(cell)}")
                vals[col] = int(x)
            else:
                vals[col] = x
        if vals["lat"] is not None and abs(vals["lat"]) > 90:
            raise FormatError(f"{source}: line {line}: field 'lat': latitude {vals['lat']} is outside [-90, 90]")
        if vals["lon"] is not None and abs(vals["lon"]) > 180:
            raise FormatError(f"{source}: line {line}: field 'lon': longitude {vals['lon']} is outside [-180, 180]")
        if "t_s" not in vals:
            assert fps is not None
            vals["t_s"] = vals["frame"] / fps
        if records and vals["t_s"] < records[-1].t_s:
            # as an SRT's cues are checked: sorting would interleave two logs into a flight never flown
            raise FormatError(f"{source}: line {line}: time {vals['t_s']:g} s is before the row before it "
                              f"({records[-1].t_s:g} s): two logs joined, or rows out of order (sort it by time)")
        prev = records[-1] if records else None
        if prev is not None and vals["t_s"] == prev.t_s and None not in (vals["lat"], prev.lat):
            # a time column coarser than the rows (two rows a second, timed to the second) keeps
            # them; two logs' rows at one time, metres apart, leave the drone nowhere
            apart = float(np.linalg.norm(EnuFrame(prev.lat, prev.lon, 0.0).to_enu(vals["lat"], vals["lon"], 0.0)[0, :2]))
            if apart > SAME_TIME_APART_M:
                raise FormatError(f"{source}: line {line}: the same time as the row before it ({vals['t_s']:g} s) "
                                  f"{apart:.0f} m from it: which is the drone's?")
        records.append(TelemetryRecord(**vals))
    if not records:
        raise FormatError(f"{source}: a CSV header but no telemetry rows")
    return records


def write_csv(telemetry: Telemetry | Sequence[TelemetryRecord], path: str | os.PathLike[str]) -> None:
    """Write records as the plain telemetry CSV, atomically; :func:`read_telemetry` reads it back whole.

    Columns: ``CSV_COLUMNS``, then drone attitude, focal length, the drone's clock (ISO 8601) and
    HOME. A value the record lacks is an empty cell; a record without a position (no GPS fix)
    has both ``lat`` and ``lon`` empty.
    """
    p = Path(path)
    cols = list(CSV_COLUMNS) + list(_CSV_EXTRA)
    tmp = p.with_name(f".{p.name}.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in telemetry:
            vals = {c: getattr(r, c) for c in cols}
            if not r.has_position:
                vals["lat"] = vals["lon"] = None
            if r.timestamp is not None:
                vals["timestamp"] = r.timestamp.isoformat()
            w.writerow(["" if vals[c] is None else vals[c] for c in cols])
    tmp.replace(p)


__all__ = ["TelemetryRecord", "Telemetry", "read_telemetry", "write_csv", "CSV_COLUMNS"]
