"""Follow-up geometry: where the drone would look at a drawing region, and whether a frame covers it.

Pure geometry on numpy, no I/O. Frames of reference: drawing metres (x right, y up, origin
bottom-left); frame pixels (u right, v down); world = ENU metres at the drawing origin of a
georeferenced facade (:func:`sitelens.geo.camera.facade_axes`): drawing point (x, y) ↔
``x·a + y·up``, outward normal ``n = a × up``.

Ground sampling distance (GSD): the size on the drawing of one frame pixel, metres per pixel.
Under a homography ``H_drawing_from_frame`` it varies across the frame; at a pixel it is taken
as the largest singular value of the 2×2 Jacobian of the mapping (the coarsest direction), so
"the asked resolution is met" means met in every direction. A camera square on the plane at
distance ``d`` with focal length ``f`` px has GSD ``d / f``.
"""
from __future__ import annotations

import logging
import math
from typing import Any, Sequence

import numpy as np

from sitelens.errors import InputError
from sitelens.geo.homography import apply_homography

logger = logging.getLogger(__name__)

#: Fraction of the frame the region may fill when planned (a margin for flying error).
FILL = 0.8


def check_region(region_drawing_m: Sequence[float]) -> tuple[float, float, float, float]:
    """``[xmin, ymin, xmax, ymax]`` metres, validated (finite, non-empty)."""
    try:
        vals = [float(v) for v in region_drawing_m]
    except (TypeError, ValueError):
        raise InputError(f"region_drawing_m: expected [xmin, ymin, xmax, ymax] in metres, got {region_drawing_m!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"region_drawing_m: expected 4 finite numbers [xmin, ymin, xmax, ymax], got {region_drawing_m!r}")
    x0, y0, x1, y1 = vals
    if not (x1 > x0 and y1 > y0):
        raise InputError(f"region_drawing_m: xmax > xmin and ymax > ymin needed, got {vals}")
    return x0, y0, x1, y1


def check_gsd(gsd_cm_per_px: float) -> float:
    g = float(gsd_cm_per_px)
    if not (math.isfinite(g) and g > 0):
        raise InputError(f"gsd_cm_per_px: must be a positive number of cm per pixel, got {gsd_cm_per_px!r}")
    return g


def gsd_m_per_px(H_drawing_from_frame: np.ndarray, px: np.ndarray) -> np.ndarray:
    """GSD (metres per pixel, coarsest direction) of ``H`` at frame pixels ``px: (N, 2)`` → ``(N,)``."""
    H = np.asarray(H_drawing_from_frame, dtype=np.float64)
    p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    hom = np.column_stack([p, np.ones(len(p))]) @ H.T
    w = hom[:, 2]
    x, y = hom[:, 0] / w, hom[:, 1] / w
    J = np.empty((len(p), 2, 2))
    J[:, 0, 0] = (H[0, 0] - x * H[2, 0]) / w
    J[:, 0, 1] = (H[0, 1] - x * H[2, 1]) / w
    J[:, 1, 0] = (H[1, 0] - y * H[2, 0]) / w
    J[:, 1, 1] = (H[1, 1] - y * H[2, 1]) / w
    return np.linalg.svd(J, compute_uv=False)[:, 0]


def _region_grid(region: tuple[float, float, float, float], n: int = 3) -> np.ndarray:
    x0, y0, x1, y1 = region
    gx, gy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _region_in_frame(region: tuple[float, float, float, float], H_drawing_from_frame: np.ndarray,
                     width: int, height: int) -> tuple[bool, np.ndarray]:
    """(whole region inside the frame and in front of the camera, the region grid in frame px)."""
    H = np.asarray(H_drawing_from_frame, dtype=np.float64)
    try:
        H_frame_from_drawing = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return False, np.empty((0, 2))
    grid = _region_grid(region)
    hom = np.column_stack([grid, np.ones(len(grid))]) @ H_frame_from_drawing.T
    # Which sign of w is "in front": for a frame pixel c, G·(H c / (H c)_3) = c / (H c)_3, so the
    # frame's own pixels have the sign of (H c)_3; a region point of the other sign is behind the
    # camera (beyond the horizon of the plane) and its pixel is a mirror image, not a view.
    c = np.array([width / 2.0, height / 2.0, 1.0])
    w_front = (H @ c)[2]
    in_front = np.sign(hom[:, 2]) == np.sign(w_front)
    with np.errstate(divide="ignore", invalid="ignore"):
        px = hom[:, :2] / hom[:, 2:3]
    inside = (in_front & np.isfinite(px).all(axis=1) & (px[:, 0] >= 0) & (px[:, 0] <= width)
              & (px[:, 1] >= 0) & (px[:, 1] <= height))
    return bool(inside.all()), px


def covers(region: Sequence[float], gsd_cm_per_px: float, registration: Any) -> bool:
    """True when ``registration``'s frame shows the whole region at ``gsd_cm_per_px`` or finer.

    ``registration``: a :class:`~sitelens.register.result.Registration` (or anything with
    ``ok``, ``H_drawing_from_frame``, ``width``, ``height``); ``region``: ``[xmin, ymin, xmax,
    ymax]`` drawing metres. The region's 3×3 grid of points must map inside the frame, in front
    of the camera, and the GSD (coarsest direction) at every one of them must be ≤ the asked one.
    """
    reg_region = check_region(region)
    gsd_m = check_gsd(gsd_cm_per_px) / 100.0
    if registration is None or not getattr(registration, "ok", False):
        return False
    H = getattr(registration, "H_drawing_from_frame", None)
    w, h = int(getattr(registration, "width", 0)), int(getattr(registration, "height", 0))
    if H is None or w <= 0 or h <= 0:
        return False
    inside, px = _region_in_frame(reg_region, np.asarray(H, float), w, h)
    if not inside:
        return False
    g = gsd_m_per_px(np.asarray(H, float), px)
    return bool(np.all(np.isfinite(g)) and g.max() <= gsd_m * (1 + 1e-9))


def _bearing_deg(v: np.ndarray) -> float:
    """Compass bearing (degrees clockwise from north) of the horizontal part of ENU vector ``v``."""
    return math.degrees(math.atan2(float(v[0]), float(v[1]))) % 360.0


def plan_followup(region_drawing_m: Sequence[float], gsd_cm_per_px: float, registration: Any = None,
                  telemetry: Any = None, intrinsics: Any = None, geo: Any = None) -> dict[str, Any]:
    """Where the drone would look at ``region_drawing_m`` to image it at ``gsd_cm_per_px``.

    Inputs: the region ``[xmin, ymin, xmax, ymax]`` (drawing metres); the asked GSD (cm per
    frame pixel); optionally the latest ``registration`` of the stream, its ``telemetry``
    (:class:`~sitelens.io.telemetry.TelemetryRecord`), the camera ``intrinsics``
    (:class:`~sitelens.geo.camera.Intrinsics`) and the site's facade georeference ``geo``.

    Returns a JSON-ready dict: ``aim_drawing_m`` (the region centre); ``distance_m`` — the
    largest stand-off, square on the facade, at which the asked GSD is met (``gsd · f``, with
    ``f`` the smaller focal length in px; from ``intrinsics``, or estimated from the current
    registration's GSD and the telemetry's distance to the facade when no intrinsics are
    given); ``fits_in_frame`` and ``frames_needed`` (tiles at that distance when the region
    is larger than :data:`FILL` of the view); ``covered_now`` (:func:`covers` on the current
    registration), ``current_gsd_cm_per_px`` and ``offset_drawing_m`` (aim − current frame
    centre). With ``geo``: ``target`` ``{lat, lon, alt_m}`` (WGS84 degrees; the height in the
    datum of ``geo.alt``), ``gimbal_yaw_deg`` (facing the facade), ``gimbal_pitch_deg`` (0:
    level); with telemetry too, ``move_enu_m`` from the drone's reported position and
    ``move_distance_m``. Missing pieces are listed in ``notes`` rather than guessed.
    """
    region = check_region(region_drawing_m)
    gsd_cm = check_gsd(gsd_cm_per_px)
    gsd_m = gsd_cm / 100.0
    x0, y0, x1, y1 = region
    aim = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
    notes: list[str] = []
    out: dict[str, Any] = {"region_drawing_m": [x0, y0, x1, y1], "gsd_cm_per_px": gsd_cm,
                           "aim_drawing_m": aim.round(4).tolist()}

    reg_ok = registration is not None and getattr(registration, "ok", False) and \
        getattr(registration, "H_drawing_from_frame", None) is not None
    cur_gsd_m = None
    if reg_ok:
        H = np.asarray(registration.H_drawing_from_frame, float)
        w, h = int(registration.width), int(registration.height)
        centre = apply_homography(H, np.array([[w / 2.0, h / 2.0]]))[0]
        cur_gsd_m = float(gsd_m_per_px(H, np.array([[w / 2.0, h / 2.0]]))[0])
        out["current_center_drawing_m"] = centre.round(4).tolist()
        out["current_gsd_cm_per_px"] = round(100.0 * cur_gsd_m, 4)
        out["offset_drawing_m"] = (aim - centre).round(4).tolist()
        out["covered_now"] = covers(region, gsd_cm, registration)
        out["frame"] = getattr(registration, "frame", None)
    else:
        out["covered_now"] = False
        notes.append("no current registration: the drone's view of the drawing is unknown")

    # The camera centre and distance to the facade from telemetry (needs geo).
    pose_c = None
    if geo is not None and telemetry is not None:
        from sitelens.register.gps import gps_pose

        pose, why = gps_pose(telemetry, geo)
        if pose is not None:
            pose_c = np.asarray(pose.center_enu_m, float)
        else:
            # position without attitude is still a position
            if getattr(telemetry, "lat", None) is not None and getattr(telemetry, "abs_alt_m", None) is not None:
                from sitelens.geo.earth import EnuFrame

                pose_c = EnuFrame(geo.lat, geo.lon, geo.alt).to_enu(telemetry.lat, telemetry.lon, telemetry.abs_alt_m)[0]
            else:
                notes.append(f"telemetry: {why}")

    # Focal length in pixels.
    f_px = width = height = None
    if intrinsics is not None:
        f_px = float(min(intrinsics.fx, intrinsics.fy))
        width, height = int(intrinsics.width), int(intrinsics.height)
        fx, fy = float(intrinsics.fx), float(intrinsics.fy)
    elif reg_ok and pose_c is not None and geo is not None and cur_gsd_m:
        from sitelens.geo.camera import facade_axes

        _o, _a, _up, n = facade_axes(geo)
        d0 = float(pose_c @ n)
        if d0 > 0:
            f_px = d0 / cur_gsd_m
            width, height = int(registration.width), int(registration.height)
            fx = fy = f_px
            notes.append("no intrinsics: focal length estimated from the current GSD and the telemetry's distance "
                         "to the facade (oblique views make it approximate)")
    if f_px is None:
        notes.append("no intrinsics (and no registration + telemetry to estimate them): distance unknown")
        out.update(distance_m=None, fits_in_frame=None, frames_needed=None)
    else:
        d = math.floor(gsd_m * f_px * 1e4) / 1e4  # rounded down: never coarser than asked
        view_w, view_h = width * d / fx, height * d / fy
        nx = max(1, math.ceil((x1 - x0) / (FILL * view_w)))
        ny = max(1, math.ceil((y1 - y0) / (FILL * view_h)))
        out.update(distance_m=d, focal_px=round(f_px, 3), view_size_m=[round(view_w, 4), round(view_h, 4)],
                   fits_in_frame=bool(nx == 1 and ny == 1), frames_needed=int(nx * ny))
        if cur_gsd_m:
            out["closer_factor"] = round(cur_gsd_m / gsd_m, 4)

    if geo is None:
        notes.append("the site has no facade georeference: no target position")
    elif out.get("distance_m") is not None:
        from sitelens.geo.camera import facade_axes
        from sitelens.geo.earth import EnuFrame

        origin, a, up, n = facade_axes(geo)
        aim_w = origin + aim[0] * a + aim[1] * up
        target = aim_w + float(out["distance_m"]) * n
        lat, lon, alt = EnuFrame(geo.lat, geo.lon, geo.alt).to_geodetic(target)
        out["aim_enu_m"] = aim_w.round(4).tolist()
        out["target_enu_m"] = target.round(4).tolist()
        out["target"] = {"lat": float(lat[0]), "lon": float(lon[0]), "alt_m": round(float(alt[0]), 4)}
        out["gimbal_yaw_deg"] = round(_bearing_deg(-n), 4)
        out["gimbal_pitch_deg"] = 0.0
        if pose_c is not None:
            mv = target - pose_c
            out["move_enu_m"] = mv.round(4).tolist()
            out["move_distance_m"] = round(float(np.linalg.norm(mv)), 4)
    out["notes"] = notes
    return out
