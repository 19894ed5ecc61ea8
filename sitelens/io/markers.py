"""Marker maps: where each printed ArUco marker lies on the drawing.

On disk (JSON)::

    {"dictionary": "DICT_4X4_50", "marker_size_m": 0.4,
     "markers": [{"id": 7, "corners_drawing_m": [[x, y], [x, y], [x, y], [x, y]]}, ...]}

``dictionary`` names one of OpenCV's predefined ``cv2.aruco.DICT_*`` dictionaries.
``corners_drawing_m`` are the printed marker's outer corners in OpenCV's order — top-left,
top-right, bottom-right, bottom-left of the marker as it reads upright — in drawing metres
(origin bottom-left, x right, y up). Seen on the drawing they go clockwise.
``marker_size_m`` (optional) is the printed side of the black square; when given, every
marker's mean side on the drawing must agree with it to 2 %.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sitelens.errors import InputError
from sitelens.jsonio import is_number, read_json

logger = logging.getLogger(__name__)

_MAP_KEYS = {"dictionary", "markers", "marker_size_m"}
_REQUIRED_MAP_KEYS = ("dictionary", "markers")
SIZE_TOL = 0.02
_MARKER_KEYS = {"id", "corners_drawing_m"}


def dictionary_names() -> list[str]:
    """Every predefined dictionary name OpenCV offers (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``, …)."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


def get_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined ``cv2.aruco`` dictionary called ``name``; InputError for an unknown name."""
    if not isinstance(name, str) or not name.startswith("DICT_") or not isinstance(getattr(cv2.aruco, name, None), int):
        raise InputError(f"unknown ArUco dictionary {name!r}; expected one of cv2.aruco.DICT_* "
                         f"such as DICT_4X4_50 or DICT_6X6_250")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def dictionary_size(dictionary: cv2.aruco.Dictionary) -> int:
    """How many marker ids ``dictionary`` holds (valid ids are 0 … size − 1)."""
    return int(dictionary.bytesList.shape[0])


@dataclass(frozen=True, eq=False)
class MarkerMap:
    """Printed markers and their drawing positions.

    ``dictionary``: a ``cv2.aruco.DICT_*`` name. ``corners_drawing_m``: id → (4, 2) float64,
    drawing metres, corners TL, TR, BR, BL of the printed marker (read-only arrays).
    ``marker_size_m``: the printed side of the black square, metres, when the map states it.
    """

    dictionary: str
    corners_drawing_m: dict[int, np.ndarray]
    marker_size_m: float | None = None

    @property
    def ids(self) -> list[int]:
        """The marker ids, ascending."""
        return sorted(self.corners_drawing_m)

    def subset(self, ids: set[int] | list[int]) -> "MarkerMap":
        """A map with only the given ids (ids not in this map are ignored)."""
        keep = set(int(i) for i in ids)
        return MarkerMap(self.dictionary, {i: c for i, c in self.corners_drawing_m.items() if i in keep},
                         self.marker_size_m)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this map (the on-disk format above), markers by ascending id."""
        out: dict[str, Any] = {"dictionary": self.dictionary}
        if self.marker_size_m is not None:
            out["marker_size_m"] = float(self.marker_size_m)
        out["markers"] = [{"id": int(i), "corners_drawing_m": np.asarray(self.corners_drawing_m[i], float).tolist()}
                          for i in self.ids]
        return out

    def save(self, path: str | Path) -> Path:
        """Write this map as JSON to ``path`` atomically (temp file + rename); returns the path."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1))
        tmp.replace(path)
        return path


def _check_quad(q: np.ndarray, where: str) -> None:
    """InputError unless ``q: (4, 2)`` is a convex, non-degenerate quad in TL, TR, BR, BL order (y up)."""
    span = float(np.ptp(q, axis=0).max())
    if span <= 0 or not math.isfinite(span):
        raise InputError(f"{where}: the 4 corners coincide; a marker needs 4 distinct corners")
    edges = np.roll(q, -1, axis=0) - q
    lengths = np.linalg.norm(edges, axis=1)
    if lengths.min() < 1e-6 * span:
        raise InputError(f"{where}: two consecutive corners coincide (degenerate quad)")
    # Self-intersection: the opposite edges 0-1 / 2-3 or 1-2 / 3-0 cross.
    for a, b in ((0, 2), (1, 3)):
        if _segments_cross(q[a], q[(a + 1) % 4], q[b], q[(b + 1) % 4]):
            raise InputError(f"{where}: the corners form a self-intersecting quad; "
                             f"give them in the order TL, TR, BR, BL")
    d1 = np.roll(q, -1, axis=0) - q
    d2 = np.roll(q, -2, axis=0) - np.roll(q, -1, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    area2 = float(np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]))
    if abs(area2) < 1e-6 * span * span or np.any(np.abs(cross) < 1e-9 * span * span):
        raise InputError(f"{where}: the corners are (nearly) collinear (degenerate quad)")
    if not (np.all(cross > 0) or np.all(cross < 0)):
        raise InputError(f"{where}: the corners form a non-convex quad; a printed marker seen on a plane is convex")
    if area2 > 0:
        raise InputError(f"{where}: the corners go counter-clockwise on the drawing (y up); "
                         f"give them as TL, TR, BR, BL of the printed marker (clockwise as seen)")


def _segments_cross(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray, p4: np.ndarray) -> bool:
    """True when the closed segments p1p2 and p3p4 properly cross."""
    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    o1, o2 = orient(p1, p2, p3), orient(p1, p2, p4)
    o3, o4 = orient(p3, p4, p1), orient(p3, p4, p2)
    return o1 * o2 < 0 and o3 * o4 < 0


def _as_float(v: Any) -> float | None:
    """A JSON number as a float; None for a non-number or an integer beyond float range (``10**400``)."""
    if not is_number(v):
        return None
    try:
        return float(v)
    except (OverflowError, TypeError, ValueError):
        return None


def marker_map_from_json(obj: Any, source: str) -> MarkerMap:
    """Validate a parsed marker-map JSON object; ``source`` (a path or name) leads every error message.

    Raises :class:`InputError` naming ``source`` and the field for: a non-object, unknown keys,
    an unknown dictionary, a non-integer or out-of-range id, duplicate ids, a corner list that is
    not 4 [x, y] numbers, NaN/infinite coordinates, and a degenerate, self-intersecting,
    non-convex or counter-clockwise quad.
    """
    if not isinstance(obj, dict):
        raise InputError(f"{source}: a marker map must be a JSON object with 'dictionary' and 'markers', "
                         f"got {type(obj).__name__}")
    unknown = sorted(set(obj) - _MAP_KEYS)
    if unknown:
        raise InputError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; "
                         f"a marker map has only 'dictionary', 'markers' and optionally 'marker_size_m'")
    for key in _REQUIRED_MAP_KEYS:
        if key not in obj:
            raise InputError(f"{source}: missing key {key!r}")
    name = obj["dictionary"]
    try:
        dictionary = get_dictionary(name)
    except InputError as e:
        raise InputError(f"{source}: dictionary: {e}") from None
    n_ids = dictionary_size(dictionary)
    size = obj.get("marker_size_m")
    if size is not None:
        size_f = _as_float(size)
        if size_f is None or not math.isfinite(size_f) or size_f <= 0:   # 10**400: beyond float range
            raise InputError(f"{source}: marker_size_m: must be a positive number of metres, got {size!r:.40}")
        size = size_f
    markers = obj["markers"]
    if not isinstance(markers, list):
        raise InputError(f"{source}: markers: must be a list of {{'id', 'corners_drawing_m'}} objects")
    corners: dict[int, np.ndarray] = {}
    for k, m in enumerate(markers):
        where = f"{source}: markers[{k}]"
        if not isinstance(m, dict):
            raise InputError(f"{where}: must be an object with 'id' and 'corners_drawing_m'")
        unknown = sorted(set(m) - _MARKER_KEYS)
        if unknown:
            raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; "
                             f"a marker has only 'id' and 'corners_drawing_m'")
        for key in ("id", "corners_drawing_m"):
            if key not in m:
                raise InputError(f"{where}: missing key {key!r}")
        mid = m["id"]
        if isinstance(mid, bool) or not isinstance(mid, int):
            raise InputError(f"{where}.id: must be an integer, got {mid!r}")
        if not 0 <= mid < n_ids:
            raise InputError(f"{where}.id: {mid} is out of range for {name} (ids 0..{n_ids - 1})")
        if mid in corners:
            raise InputError(f"{where}.id: duplicate marker id {mid}")
        c = m["corners_drawing_m"]
        if not isinstance(c, list) or len(c) != 4:
            got = len(c) if isinstance(c, list) else type(c).__name__
            raise InputError(f"{where}.corners_drawing_m: must be 4 corners [[x, y] x4] (TL, TR, BR, BL), got {got}")
        pts: list[list[float]] = []
        for j, p in enumerate(c):
            if not isinstance(p, list) or len(p) != 2 or not all(is_number(v) for v in p):
                raise InputError(f"{where}.corners_drawing_m[{j}]: must be [x, y] numbers in metres, got {p!r}")
            xy = [_as_float(v) for v in p]
            if None in xy:
                raise InputError(f"{where}.corners_drawing_m[{j}]: a coordinate is beyond float range "
                                 f"(|x| > 1.8e308 m)")
            pts.append(xy)
        q = np.array(pts, dtype=np.float64)
        if not np.isfinite(q).all():
            raise InputError(f"{where}.corners_drawing_m: NaN or infinite coordinate")
        _check_quad(q, f"{where}.corners_drawing_m")
        if size is not None:
            side = float(np.mean(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)))
            if abs(side - size) > SIZE_TOL * size:
                raise InputError(f"{where}.corners_drawing_m: sides average {side:.4g} m but marker_size_m is "
                                 f"{size:g} m")
        q.setflags(write=False)
        corners[mid] = q
    if not corners:
        raise InputError(f"{source}: markers: the map lists no markers")
    return MarkerMap(dictionary=name, corners_drawing_m=corners,
                     marker_size_m=None if size is None else float(size))


def load_marker_map(path: str | Path) -> MarkerMap:
    """Read and validate a marker map JSON file (see the module docstring).

    FormatError when the file cannot be read or is not JSON; InputError for a bad field.
    """
    path = Path(path)
    obj = read_json(path, "the marker map")
    return marker_map_from_json(obj, str(path))
