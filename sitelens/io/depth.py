"""Depth-scan files: ``intrinsics.json``, TUM ``poses.txt``, 16-bit depth PNGs, sensor CSVs.

The scan folder (see ``sitelens synth scan``)::

    depth/<timestamp>.png   16-bit depth, value × depth_scale = metres along the camera z axis;
                            <timestamp> in seconds with a decimal point (000012.345678), else the
                            files are numbered (000012.png, frame0012.png) and pair with poses.txt
                            rows in number order
    color/<timestamp>.jpg   optional
    intrinsics.json         {"width", "height", "fx", "fy", "cx", "cy", "depth_scale"} (pixels; m/unit)
    poses.txt               TUM: "timestamp tx ty tz qx qy qz qw", camera-to-world (world_from_cam),
                            OpenCV camera axes (x right, y down, z forward)
    imu.csv, gnss.csv, tracking.csv   optional raw sensors (see :mod:`sitelens.volume.ekf`)

Pixel centres are at integer coordinates: pixel (u, v) looks along K⁻¹ [u, v, 1].
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sitelens.errors import FormatError, InputError
from sitelens.jsonio import finite_float, shown
from sitelens.geo.camera import Intrinsics as PinholeIntrinsics

logger = logging.getLogger(__name__)

INTRINSICS_FIELDS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")


@dataclass(frozen=True)
class Intrinsics(PinholeIntrinsics):
    """Pinhole depth camera (pixels, OpenCV convention) plus ``depth_scale``, metres per depth
    unit (RealSense: 0.001). ``K`` and ``scaled`` come from :class:`sitelens.geo.camera.Intrinsics`."""

    depth_scale: float = 0.001

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in INTRINSICS_FIELDS}


def read_intrinsics(path: Path) -> Intrinsics:
    """Read and check ``intrinsics.json``; InputError naming the file and field on a problem."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing intrinsics (a JSON with {', '.join(INTRINSICS_FIELDS)})")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: not valid JSON ({e})") from None
    except (ValueError, RecursionError) as e:      # a number of over 4300 digits; nesting too deep
        raise FormatError(f"{path}: JSON sitelens does not read ({str(e)[:80]})") from None
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a JSON object")
    vals = {}
    for k in INTRINSICS_FIELDS:
        if k not in data:
            raise InputError(f"{path}: field '{k}' is missing")
        v = data[k]
        if finite_float(v) is None:       # also an integer too large for a float (10**400)
            raise InputError(f"{path}: field '{k}' must be a finite number, got {shown(v)}")
        vals[k] = v
    unknown = sorted(set(data) - set(INTRINSICS_FIELDS))
    if unknown:
        raise InputError(f"{path}: unknown field(s) {', '.join(unknown)}")
    for k in ("width", "height"):
        if int(vals[k]) != vals[k] or not 0 < vals[k] <= 65536:
            raise InputError(f"{path}: field '{k}' must be a whole number of pixels, 1 to 65536, got {vals[k]!r}")
    for k in ("fx", "fy", "depth_scale"):
        if vals[k] <= 0:
            raise InputError(f"{path}: field '{k}' must be positive, got {vals[k]!r}")
    for k, n in (("cx", "width"), ("cy", "height")):     # the principal point lies on the picture
        if not -0.5 <= vals[k] <= vals[n] - 0.5:
            raise InputError(f"{path}: field '{k}' = {vals[k]!r} px lies off the {vals[n]:g} px {n} of the picture")
    if not (1e-5 <= vals["depth_scale"] <= 0.1):
        raise InputError(f"{path}: field 'depth_scale' = {vals['depth_scale']} m/unit is implausible "
                         "(expected about 0.001 for millimetre depth; 0.0002 for TUM's 1/5000)")
    return Intrinsics(int(vals["width"]), int(vals["height"]), float(vals["fx"]), float(vals["fy"]),
                      float(vals["cx"]), float(vals["cy"]), float(vals["depth_scale"]))


def write_json_atomic(path: Path, data: object) -> None:
    """Write JSON to ``path`` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _text(path: Path) -> str:
    """A text file's contents; FormatError naming it when it is not UTF-8 text (a binary file)."""
    try:
        return path.read_text(encoding="utf-8-sig")     # a byte-order mark (Excel's) is no text
    except UnicodeDecodeError as e:
        raise FormatError(f"{path}: not a text file (byte {e.start} is not UTF-8)") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot read it ({e.strerror or e})") from None


def read_tum_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: returns (timestamps (N,) s, world_from_cam (N, 4, 4)).

    Checks: 8 numbers a line, all finite, timestamps strictly increasing, unit-ish quaternions.
    """
    from scipy.spatial.transform import Rotation

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing poses file")
    rows = []
    for lineno, line in enumerate(_text(path).splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise FormatError(f"{path}:{lineno}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise FormatError(f"{path}:{lineno}: not a number in {s!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"{path}:{lineno}: pose contains NaN or infinity")
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: no poses")
    a = np.asarray(rows)
    t = a[:, 0]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0])
        raise InputError(f"{path}: timestamps out of order at pose {i + 2} ({t[i + 1]} after {t[i]})")
    qn = np.linalg.norm(a[:, 4:8], axis=1)
    if np.any(np.abs(qn - 1) > 1e-2):
        i = int(np.argmax(np.abs(qn - 1)))
        raise InputError(f"{path}: pose {i + 1} quaternion is not unit length (|q| = {qn[i]:.4f})")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[:, 4:8] / qn[:, None]).as_matrix()
    T[:, :3, 3] = a[:, 1:4]
    return t, T


def write_tum_poses(path: Path, timestamps: np.ndarray, world_from_cam: np.ndarray) -> None:
    """Write (N,) timestamps and (N, 4, 4) camera-to-world poses as a TUM trajectory."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(world_from_cam[:, :3, :3]).as_quat()
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes)"]
    for t, T, qq in zip(timestamps, world_from_cam, q):
        lines.append(f"{t:.6f} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} "
                     f"{qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_depth_png(path: Path) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG → (H, W) uint16; FormatError if it is not one."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(f"{path}: not a readable image")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise FormatError(f"{path}: depth must be a 16-bit single-channel PNG, got {img.dtype} with shape {img.shape}")
    return img


def write_depth_png(path: Path, depth_units: np.ndarray) -> None:
    """Write (H, W) uint16 depth units as a PNG."""
    if not cv2.imwrite(str(path), depth_units.astype(np.uint16)):
        raise FormatError(f"{path}: could not write depth PNG")


#: a depth file name that is a timestamp in seconds: digits with a decimal point (000012.345678)
_TIMESTAMP_NAME = re.compile(r"\d+\.\d+")


def frame_timestamp(path: Path) -> float | None:
    """The timestamp in a depth file's name (``000012.345678.png`` → 12.345678), or None.

    Only a decimal number with a point is a timestamp: a name of digits alone (``000012.png``)
    is a frame number, not 12 s (:func:`sitelens.volume.scan.frame_order` orders those)."""
    stem = Path(path).stem
    return float(stem) if _TIMESTAMP_NAME.fullmatch(stem) else None


def read_csv_table(path: Path, columns: tuple[str, ...]) -> np.ndarray:
    """Read a numeric CSV with a header naming ``columns`` (in any order) → (N, len(columns)).

    Checks the header names every column, rows are finite, and column ``t`` increases. A UTF-8
    byte-order mark (Excel's) and quoted header names are read; blank lines are skipped, and an
    error names the line as the file numbers it (and the column).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing sensor file")
    numbered = [(k + 1, ln) for k, ln in enumerate(_text(path).splitlines()) if ln.strip()]
    if not numbered:
        raise FormatError(f"{path}: empty file")
    header = [h.strip().strip('"').strip() for h in numbered[0][1].split(",")]
    missing = [c for c in columns if c not in header]
    if missing:
        raise FormatError(f"{path}: header lacks column(s) {', '.join(missing)} (has {', '.join(header)})")
    twice = sorted({c for c in columns if header.count(c) > 1})
    if twice:
        raise FormatError(f"{path}: header names column(s) {', '.join(twice)} more than once")
    idx = [header.index(c) for c in columns]
    rows, lines = [], []
    for line, ln in numbered[1:]:
        cells = ln.split(",")
        if len(cells) != len(header):
            raise FormatError(f"{path}: line {line}: {len(cells)} values, but the header has {len(header)} columns")
        try:
            rows.append([float(x) for x in cells])
        except ValueError:
            j = next(j for j, x in enumerate(cells) if not _is_float(x))
            raise FormatError(f"{path}: line {line}, column '{header[j]}': not a number: {cells[j].strip()!r}") from None
        lines.append(line)
    if not rows:
        raise FormatError(f"{path}: a header but no rows")
    a = np.array(rows, dtype=float)[:, idx]
    if not np.all(np.isfinite(a)):
        r = int(np.nonzero(~np.isfinite(a).all(1))[0][0])
        raise InputError(f"{path}: line {lines[r]} contains NaN or infinity")
    if "t" in columns:
        t = a[:, columns.index("t")]
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if bad.size:
            raise InputError(f"{path}: timestamps out of order at line {lines[int(bad[0]) + 1]}")
    return a


def _is_float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


def write_csv_table(path: Path, columns: tuple[str, ...], data: np.ndarray, fmt: str = "%.6f") -> None:
    """Write (N, len(columns)) numbers as a CSV with a header."""
    np.savetxt(path, data, delimiter=",", header=",".join(columns), comments="", fmt=fmt)
