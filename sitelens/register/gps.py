"""The GPS registration method: telemetry pose projected onto the georeferenced facade plane.

Frames of reference: world = ENU metres with its origin at the drawing origin
(``EnuFrame(geo.lat, geo.lon, geo.alt)``); camera = OpenCV axes; frame pixels (u right, v down);
drawing metres (x right, y up). The facade plane is ``X(x, y) = o + x·a + y·up`` (see
:func:`sitelens.geo.camera.facade_axes`).

The homography is exact for that plane, derived rather than fitted: a world point X projects to
``u ~ K · R_cam_from_world · (X − C)``; on the plane ``X − C = [a | up | o − C] · (x, y, 1)ᵀ``, so

    H_frame_from_drawing = K · R_cam_from_world · [a | up | o − C]
    H_drawing_from_frame = H_frame_from_drawing⁻¹

Its accuracy is that of the telemetry (consumer GNSS ≈ 1.5 m, barometric/GNSS altitude, gimbal
angles), so ``error_estimate_cm`` propagates those uncertainties to the footprint by central
finite differences instead of quoting a fit residual (there is none).
"""
from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from sitelens.geo.camera import Intrinsics, R_world_from_cam_dji, facade_axes
from sitelens.geo.earth import EnuFrame
from sitelens.geo.homography import normalize
from sitelens.io.telemetry import TelemetryRecord
from sitelens.register.result import Registration, failed
from sitelens.site import FacadeGeo

logger = logging.getLogger(__name__)

METHOD = "gps"


@dataclass(frozen=True)
class GpsUncertainty:
    """Telemetry errors: horizontal RMS (radial, DRMS: each of east and north gets ``horizontal_m/√2``),
    vertical 1σ, and 1σ per attitude angle (yaw, pitch, roll). Metres and degrees."""

    horizontal_m: float = 1.5
    vertical_m: float = 0.35
    attitude_deg: float = 1.0


@dataclass(frozen=True)
class GpsPose:
    """A camera pose from telemetry.

    ``center_enu_m``: (3,) camera centre, ENU metres in the drawing-origin frame;
    ``yaw_deg``/``pitch_deg``/``roll_deg``: DJI gimbal convention; ``attitude_source``: which
    telemetry fields gave them (e.g. ``"gimbal yaw/pitch/roll"``, ``"drone yaw + gimbal pitch"``).
    """

    center_enu_m: np.ndarray
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    attitude_source: str

    @property
    def R_world_from_cam(self) -> np.ndarray:
        return R_world_from_cam_dji(self.yaw_deg, self.pitch_deg, self.roll_deg)

    @property
    def R_cam_from_world(self) -> np.ndarray:
        return self.R_world_from_cam.T


@functools.lru_cache(maxsize=16)
def _frame(geo: FacadeGeo) -> EnuFrame:
    return EnuFrame(geo.lat, geo.lon, geo.alt)


def gps_pose(record: TelemetryRecord | None, geo: FacadeGeo, *,
             abs_alt_offset_m: float = 0.0) -> tuple[GpsPose | None, str]:
    """The camera pose of ``record`` in the drawing-origin ENU frame, or (None, why not).

    ``abs_alt_offset_m`` is added to the telemetry's ``abs_alt_m`` to bring it to the vertical
    datum of ``geo.alt`` (which ``FacadeGeo`` asks to be the telemetry's own: 0 then).
    """
    if record is None:
        return None, "no telemetry record for this frame"
    if record.lat is None or record.lon is None:
        return None, "telemetry has no latitude/longitude (no GPS fix)"
    if record.abs_alt_m is None:
        rel = "" if record.rel_alt_m is None else " (only the height above take-off, rel_alt)"
        return None, f"telemetry has no absolute altitude{rel}"
    if record.gimbal_pitch_deg is None:
        return None, "telemetry has no gimbal pitch; the camera's elevation is unknown"
    if record.gimbal_yaw_deg is not None:
        yaw, src = record.gimbal_yaw_deg, "gimbal yaw"
    elif record.drone_yaw_deg is not None:
        yaw, src = record.drone_yaw_deg, "drone yaw (no gimbal yaw)"
    else:
        return None, "telemetry has neither gimbal nor drone yaw; the camera heading is unknown"
    if record.gimbal_roll_deg is not None:
        roll, rsrc = record.gimbal_roll_deg, "gimbal roll"
    else:
        roll, rsrc = 0.0, "roll 0 (no gimbal roll)"
    center = _frame(geo).to_enu(record.lat, record.lon, record.abs_alt_m + abs_alt_offset_m)[0]
    return GpsPose(center, float(yaw), float(record.gimbal_pitch_deg), float(roll),
                   f"{src}, gimbal pitch, {rsrc}"), ""


def H_frame_from_drawing_plane(K: np.ndarray, R_cam_from_world: np.ndarray, center_world: np.ndarray,
                               origin: np.ndarray, a: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The plane-induced homography (3, 3) from drawing metres on ``origin + x·a + y·up`` to frame pixels."""
    M = np.column_stack([a, up, np.asarray(origin, float) - np.asarray(center_world, float)])
    return np.asarray(K, float) @ np.asarray(R_cam_from_world, float) @ M


def _rays(K: np.ndarray, R_world_from_cam: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Unit ray directions (N, 3) in the world for frame pixels (N, 2)."""
    hom = np.column_stack([px, np.ones(len(px))]) @ np.linalg.inv(K).T
    d = hom @ R_world_from_cam.T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _grid(width: int, height: int, n: int = 5) -> np.ndarray:
    us = np.linspace(0, width - 1, n)
    vs = np.linspace(0, height - 1, n)
    return np.array([[u, v] for v in vs for u in us], dtype=float)


def _footprint(pose: GpsPose, K: np.ndarray, geo: FacadeGeo, px: np.ndarray,
               rays_cam: np.ndarray | None = None) -> np.ndarray:
    """Drawing metres (N, 2) where the pixels' rays meet the facade plane (NaN where they miss in front).

    ``rays_cam``: (N, 3) the pixels' rays in the camera frame (``K⁻¹ [u v 1]ᵀ``), when already known.
    """
    o, a, up, n = facade_axes(geo)
    if rays_cam is None:
        d = _rays(K, pose.R_world_from_cam, px)
    else:
        d = rays_cam @ pose.R_world_from_cam.T
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((o - pose.center_enu_m) @ n) / denom
    X = pose.center_enu_m + t[:, None] * d
    out = np.column_stack([(X - o) @ a, (X - o) @ up])
    out[~(t > 0)] = np.nan
    return out


def error_estimate_cm(pose: GpsPose, intrinsics: Intrinsics, geo: FacadeGeo,
                      uncertainty: GpsUncertainty = GpsUncertainty(), eval_px: np.ndarray | None = None) -> float:
    """Expected drawing error (cm, RMS over ``eval_px``) of a GPS registration from telemetry uncertainty.

    Each of east, north, up, yaw, pitch, roll is moved by ±1σ (``uncertainty``); the central difference of the
    footprint (drawing metres of ``eval_px``, default a 5×5 grid over the frame) is that
    parameter's 1σ effect; their squares add (independent errors). Points whose ray misses the
    plane are left out; inf when none hits.
    """
    K = intrinsics.K
    px = _grid(intrinsics.width, intrinsics.height) if eval_px is None else np.asarray(eval_px, float).reshape(-1, 2)
    base = _footprint(pose, K, geo, px)
    keep = np.isfinite(base).all(axis=1)
    if not keep.any():
        return float("inf")
    px = px[keep]
    rays_cam = np.column_stack([px, np.ones(len(px))]) @ np.linalg.inv(K).T
    sig = [uncertainty.horizontal_m / math.sqrt(2.0), uncertainty.horizontal_m / math.sqrt(2.0), uncertainty.vertical_m]
    var = np.zeros(len(px))
    for k in range(6):
        shifted = []
        for sgn in (+1.0, -1.0):
            c = pose.center_enu_m.copy()
            ang = [pose.yaw_deg, pose.pitch_deg, pose.roll_deg]
            if k < 3:
                c[k] += sgn * sig[k]
            else:
                ang[k - 3] += sgn * uncertainty.attitude_deg
            p = GpsPose(c, ang[0], ang[1], ang[2], pose.attitude_source)
            shifted.append(_footprint(p, K, geo, px, rays_cam))
        delta = (shifted[0] - shifted[1]) / 2.0
        # a ±1σ move that sends a point past the horizon: that point is unbounded
        var += np.where(np.isfinite(delta).all(axis=1), (delta ** 2).sum(axis=1), np.inf)
    return float(100.0 * math.sqrt(float(np.mean(var))))


def localize_gps(record: TelemetryRecord | None, intrinsics: Intrinsics, geo: FacadeGeo, *, name: str,
                 uncertainty: GpsUncertainty = GpsUncertainty(), abs_alt_offset_m: float = 0.0,
                 min_grazing_deg: float = 1.0) -> Registration:
    """Register frame ``name`` onto the facade drawing from its telemetry ``record`` alone.

    Returns a :class:`Registration` (method ``"gps"``) whose ``H_drawing_from_frame`` (3, 3) maps
    frame pixels of an ``intrinsics.width × intrinsics.height`` frame to drawing metres. Statuses:

    * ``ok``: the frame centre and its four corners all look onto the plane in front of the camera;
    * ``no_telemetry``: no record, or it lacks latitude/longitude, absolute altitude, gimbal pitch
      or any yaw (``reason`` says which);
    * ``degenerate``: the camera is in or behind the facade plane, or looks away from it (no
      homography); or the centre hits but the optical axis grazes the plane within
      ``min_grazing_deg``, or some corner looks past the plane's horizon (homography given, the
      reason names the corners).

    Attitude comes from the gimbal; without gimbal yaw the drone's yaw is used and without gimbal
    roll 0 (stabilised gimbal); ``reason`` and the log say which.
    """
    t0 = time.perf_counter()
    W, H = intrinsics.width, intrinsics.height

    def done() -> float:
        return (time.perf_counter() - t0) * 1000.0

    pose, why = gps_pose(record, geo, abs_alt_offset_m=abs_alt_offset_m)
    if pose is None:
        return failed(name, METHOD, "no_telemetry", why, width=W, height=H, latency_ms=done())
    if "gimbal yaw" not in pose.attitude_source or "no gimbal roll" in pose.attitude_source:
        logger.info("%s: attitude from %s", name, pose.attitude_source)
    o, a, up, n = facade_axes(geo)
    K = intrinsics.K
    s = float((pose.center_enu_m - o) @ n)
    if abs(s) < 1e-3:
        return failed(name, METHOD, "degenerate", "the camera lies in the facade plane (sees it edge-on)",
                      width=W, height=H, latency_ms=done())
    if s < 0:
        return failed(name, METHOD, "degenerate",
                      f"the camera is {-s:.2f} m behind the facade plane (on its inner side)",
                      width=W, height=H, latency_ms=done())
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    centre = np.array([[(W - 1) / 2.0, (H - 1) / 2.0]])
    d = _rays(K, pose.R_world_from_cam, np.vstack([centre, corners]))
    cos_n = -(d @ n)  # > 0: the ray runs toward the facade's front side
    if cos_n[0] <= 0:
        return failed(name, METHOD, "degenerate",
                      "the facade plane is behind the camera (the optical axis looks away from it)",
                      width=W, height=H, latency_ms=done())
    H_frame_from_drawing = H_frame_from_drawing_plane(K, pose.R_cam_from_world, pose.center_enu_m, o, a, up)
    H_drawing_from_frame = normalize(np.linalg.inv(H_frame_from_drawing))
    problems = []
    grazing = math.degrees(math.asin(min(1.0, float(cos_n[0]))))
    if grazing < min_grazing_deg:
        problems.append(f"the optical axis meets the facade at {grazing:.2f}° (seen edge-on)")
    missing = [nm for nm, c in zip(("top-left", "top-right", "bottom-right", "bottom-left"), cos_n[1:]) if c <= 0]
    if missing:
        problems.append(f"the {', '.join(missing)} corner(s) look past the facade plane's horizon")
    err = error_estimate_cm(pose, intrinsics, geo, uncertainty)
    status = "degenerate" if problems else "ok"
    reason = ("; ".join(problems) + f"; attitude from {pose.attitude_source}") if problems \
        else f"attitude from {pose.attitude_source}"
    if problems:
        logger.info("%s: degenerate GPS registration: %s", name, reason)
    return Registration(frame=name, method=METHOD, status=status, width=W, height=H,
                        H_drawing_from_frame=H_drawing_from_frame, error_estimate_cm=err,
                        reason=reason, latency_ms=done(), timings_ms={"gps": done()})


def gps_drawing_position(record: TelemetryRecord | None, geo: FacadeGeo, *,
                         abs_alt_offset_m: float = 0.0) -> tuple[float, float, float] | None:
    """Approximate drawing point (x, y metres) in front of the drone, and its distance (m) from the facade.

    The foot of the perpendicular from the drone's GPS position onto the facade plane; when the
    record has a gimbal pitch and a yaw and the optical axis meets the plane in front of the
    camera within 3× that distance, the optical axis's hit point instead (where the camera looks).
    ``distance_m`` is the signed perpendicular distance (negative: behind the facade). ``y`` is NaN
    without an absolute altitude. None without a position.
    """
    if record is None or record.lat is None or record.lon is None:
        return None
    alt = record.abs_alt_m
    frame = _frame(geo)
    C = frame.to_enu(record.lat, record.lon, (alt + abs_alt_offset_m) if alt is not None else geo.alt)[0]
    o, a, up, n = facade_axes(geo)
    dist = float((C - o) @ n)
    x, y = float((C - o) @ a), float((C - o) @ up) if alt is not None else float("nan")
    pose, _ = gps_pose(record, geo, abs_alt_offset_m=abs_alt_offset_m)
    if pose is not None and dist > 0:
        hit = _footprint(pose, np.eye(3), geo, np.zeros((1, 2)))[0]  # K = I: pixel (0, 0) is the optical axis
        if np.isfinite(hit).all():
            reach = math.hypot(hit[0] - x, hit[1] - y)
            if math.hypot(reach, dist) <= 3.0 * dist:
                x, y = float(hit[0]), float(hit[1])
    return x, y, dist
