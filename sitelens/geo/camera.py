"""Pinhole cameras, the DJI gimbal attitude convention, and the axes of a georeferenced facade.

Frames of reference:

* world: local ENU metres (x east, y north, z up), see :mod:`sitelens.geo.earth`;
* camera: OpenCV axes, x right, y down, z forward (the optical axis);
* pixels: OpenCV convention, the centre of pixel (i, j) at (u, v) = (i, j), so an image of
  width W spans u ∈ [-0.5, W - 0.5].

DJI gimbal convention (SRT/CSV telemetry, ``docs/SCENE_FORMAT.md``): yaw = compass heading of
the optical axis, degrees clockwise from north; pitch = elevation of the optical axis, 0
horizontal, negative looking down (−90 nadir); roll = rotation about the optical axis,
positive clockwise as seen from behind the camera.
"""
from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sitelens.errors import FormatError, InputError
from sitelens.jsonio import shown

if TYPE_CHECKING:  # a type only: sitelens.site is a higher layer than geo
    from sitelens.site import FacadeGeo

INTRINSICS_KEYS = ("width", "height", "fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention, no distortion)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in INTRINSICS_KEYS:
            v = getattr(self, name)
            try:
                ok = not isinstance(v, bool) and isinstance(v, numbers.Real) and math.isfinite(v)
            except OverflowError:             # an int too large for a float (10**400)
                ok = False
            if not ok:
                raise InputError(f"intrinsics: {name} must be a finite number, got {shown(v)}")
        for name in ("width", "height", "fx", "fy"):
            if getattr(self, name) <= 0:
                raise InputError(f"intrinsics: {name} must be positive, got {getattr(self, name)}")

    @property
    def K(self) -> np.ndarray:
        """The camera matrix, (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_json(path: str | os.PathLike[str]) -> "Intrinsics":
        """Read ``{"width", "height", "fx", "fy", "cx", "cy"}`` (the scene's ``camera.json``).

        Raises :class:`FormatError` naming the file and the missing, unknown or bad field.
        """
        from sitelens.jsonio import finite_float, read_json

        p = Path(path)
        d: Any = read_json(p, "camera intrinsics")
        if not isinstance(d, dict):
            raise FormatError(f"{p}: expected a JSON object with fields {list(INTRINSICS_KEYS)}")
        unknown = sorted(set(d) - set(INTRINSICS_KEYS))
        if unknown:
            raise FormatError(f"{p}: unknown field(s) {unknown}; expected {list(INTRINSICS_KEYS)}")
        vals: dict[str, float | int] = {}
        for k in INTRINSICS_KEYS:
            if k not in d:
                raise FormatError(f"{p}: missing field '{k}'")
            v = d[k]
            if finite_float(v) is None:       # also an integer too large for a float (10**400)
                raise FormatError(f"{p}: field '{k}' must be a finite number, got {shown(v)}")
            if k in ("width", "height"):
                if float(v) != int(v) or v <= 0:
                    raise FormatError(f"{p}: field '{k}' must be a positive integer, got {v!r}")
                vals[k] = int(v)
            else:
                if k in ("fx", "fy") and v <= 0:
                    raise FormatError(f"{p}: field '{k}' must be positive, got {v!r}")
                vals[k] = float(v)
        return Intrinsics(**vals)  # type: ignore[arg-type]

    def to_json(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in INTRINSICS_KEYS}

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre, horizontal field of view ``hfov_deg``."""
        if not (0 < hfov_deg < 180):
            raise InputError(f"hfov_deg: must lie in (0, 180) degrees, got {hfov_deg}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return Intrinsics(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera for the image resized to ``width × height`` (pixel-centre convention kept)."""
        from dataclasses import replace

        sx, sy = width / self.width, height / self.height
        return replace(self, width=int(width), height=int(height), fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)


def R_world_from_cam_dji(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Rotation (3, 3) whose columns are the camera's x (right), y (down), z (forward) axes in ENU.

    ``x_world = R_world_from_cam @ x_cam`` for directions. Angles in degrees, DJI gimbal
    convention (module docstring).
    """
    psi, theta, phi = (math.radians(float(a)) for a in (yaw_deg, pitch_deg, roll_deg))
    forward = np.array([math.sin(psi) * math.cos(theta), math.cos(psi) * math.cos(theta), math.sin(theta)])
    right0 = np.array([math.cos(psi), -math.sin(psi), 0.0])  # heading + 90°, horizontal
    down0 = np.cross(forward, right0)  # z × x = y
    right = math.cos(phi) * right0 + math.sin(phi) * down0  # clockwise from behind: right turns down
    down = -math.sin(phi) * right0 + math.cos(phi) * down0
    return np.column_stack([right, down, forward])


def R_cam_from_world_dji(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The inverse (transpose) of :func:`R_world_from_cam_dji`: ``x_cam = R_cam_from_world @ x_world``."""
    return R_world_from_cam_dji(yaw_deg, pitch_deg, roll_deg).T


def dji_angles_from_R(R_world_from_cam: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of a camera-to-world ENU rotation; inverse of :func:`R_world_from_cam_dji`.

    Yaw is in [0, 360), pitch in [−90, 90], roll in (−180, 180]. Looking straight up or down
    (gimbal lock) the heading is carried by yaw and roll is 0.
    """
    R = np.asarray(R_world_from_cam, dtype=np.float64)
    right, forward = R[:, 0], R[:, 2]
    pitch = math.degrees(math.asin(float(np.clip(forward[2], -1.0, 1.0))))
    if math.hypot(forward[0], forward[1]) < 1e-9:
        yaw = math.degrees(math.atan2(-right[1], right[0]))
        roll = 0.0
    else:
        yaw = math.degrees(math.atan2(forward[0], forward[1]))
        psi = math.radians(yaw)
        right0 = np.array([math.cos(psi), -math.sin(psi), 0.0])
        down0 = np.cross(forward, right0)
        down0 /= np.linalg.norm(down0)
        roll = math.degrees(math.atan2(float(right @ down0), float(right @ right0)))
    return yaw % 360.0, pitch, roll


def facade_axes(geo: "FacadeGeo") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The facade plane in the ENU frame whose origin is the drawing origin (``EnuFrame(geo.lat, geo.lon, geo.alt)``).

    Returns ``(origin_enu, a, up, n)``, each (3,): the drawing origin (zero in that frame), the
    horizontal unit vector along compass bearing ``geo.azimuth_deg`` (drawing +x), the vertical
    (drawing +y), and the outward normal ``n = a × up`` (the side the facade faces). Drawing point
    (x, y) ↔ ENU ``origin + x·a + y·up``.
    """
    az = math.radians(float(geo.azimuth_deg))
    a = np.array([math.sin(az), math.cos(az), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    return np.zeros(3), a, up, np.cross(a, up)
