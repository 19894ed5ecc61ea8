"""``synth_facade``: write a whole synthetic facade scene with exact ground truth.

The layout on disk is docs/SCENE_FORMAT.md. A 24 m × 14 m facade with relief (pilasters,
cornice, balconies, recessed windows), a ground plane, neighbours, a scaffold and a tower crane
whose load swings across the front is ray-cast (Open3D ``RaycastingScene``) through a moving
pinhole camera; textures come from real photographs (:mod:`sitelens.synth.texture_atlas`).

World frame: local ENU metres, origin at the drawing origin; the facade frame F of
:mod:`sitelens.synth.facade_geometry` is ``p_world = R_world_from_F p_F``.
"""
from __future__ import annotations

import json
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from sitelens.errors import InputError
from sitelens.outdir import folder_lock, is_os_litter, replace_dir, sigterm_raises, work_dir
from sitelens.synth import facade_geometry as fg
from sitelens.synth.drawing import render_drawing
from sitelens.synth.flight import (FlightPath, TelemetryRow, attitude_from_R, enu_to_geodetic, format_csv,
                                   format_srt, gauss_markov, look_at, make_path, telemetry_errors)
from sitelens.synth.render import (FacadeWorld, PinholeCamera, Pose, finish_exposure, motion_blur,
                                   render_sharp, rotate)
from sitelens.synth.texture_atlas import build_textures

logger = logging.getLogger(__name__)

PX_PER_M = 50.0
GEO = {"lat": 55.705830, "lon": 13.193210, "alt": 60.0, "azimuth_deg": 67.0}   # near Lund cathedral
HOME_F = np.array([12.0, 0.0, 18.0])            # take-off point on the ground, facade frame
EVAL_GRID = (16, 9)
CLICK_NOISE_PX = 0.7
GPS_TAU_S = 20.0
ROUTE_S = 30.0                                  # the route's duration at its natural speed
REFERENCE_T_FRAC = 2.0                          # the crane's load is far away on the survey day


@dataclass(frozen=True)
class FacadeScene:
    """Paths of everything :func:`synth_facade` wrote (absolute)."""

    root: Path
    scene: Path
    drawing: Path
    camera: Path
    frames: tuple[Path, ...]
    references: tuple[tuple[Path, Path], ...]     # (image, pairs) per reference photo
    markers: Path
    srt: Path
    csv: Path
    truth: Path


def _camera(size: tuple[int, int]) -> PinholeCamera:
    """A DJI Mavic 3-like 24 mm-equivalent camera cropped to 16:9 (HFOV ≈ 71°)."""
    w, h = size
    f = 0.70 * w
    return PinholeCamera(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2 + 0.004 * w, cy=(h - 1) / 2 - 0.003 * h)


MAX_SIDE_PX = 8192
MAX_FRAMES = 10_000                              # truth of a frame ≈ 100 kB in memory until written
MAX_DURATION_S = 3600.0


def check_args(frames: int, size: tuple[int, int], duration_s: float) -> None:
    """InputError naming the option (``--frames``, ``--size``, ``--duration``) that
    :func:`synth_facade` cannot write. Frames must be at least 160×90 and 9/16 as high as wide
    (16:9, 4:3, ...): the reference photos keep an 8 px margin and need 8 pair points each,
    which smaller or wider frames do not see."""
    if not isinstance(frames, (int, np.integer)) or isinstance(frames, bool) or not 2 <= frames <= MAX_FRAMES:
        raise InputError(f"--frames: a whole number of frames in 2..{MAX_FRAMES}, got {frames}")
    if (not isinstance(size, (tuple, list)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in size)
            or not (160 <= size[0] <= MAX_SIDE_PX and 90 <= size[1] <= MAX_SIDE_PX) or 16 * size[1] < 9 * size[0]):
        raise InputError(f"--size: frames of 160x90 to {MAX_SIDE_PX}x{MAX_SIDE_PX} pixels, at least 9/16 as high as "
                         f"wide (e.g. 1280x720), got {'x'.join(map(str, size)) if isinstance(size, (tuple, list)) else size}")
    if not (isinstance(duration_s, (int, float, np.number)) and np.isfinite(duration_s)
            and 0 < duration_s <= MAX_DURATION_S):
        raise InputError(f"--duration: seconds above 0 and at most {MAX_DURATION_S:.0f}, got {duration_s}")


def _check_out(out: Path) -> None:
    """The folder is new or empty (a file browser's litter aside): a scene never replaces one."""
    if out.exists() and (not out.is_dir() or any(not is_os_litter(e.name) for e in out.iterdir())):
        raise InputError(f"{out}: already exists and is not an empty folder")


def _rng(seed: int, stream: int) -> np.random.Generator:
    """Independent random streams, so that e.g. the texture does not depend on the frame count."""
    return np.random.default_rng([int(seed), stream])   # the whole seed: the same as before below 2**32


def _write_jpeg(path: Path, img: np.ndarray, quality: int) -> None:
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise OSError(f"{path}: could not write JPEG")


def _dump(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1))


def _l(a: np.ndarray, nd: int = 9) -> list:
    return np.round(np.asarray(a, float), nd).tolist()


# ---------------------------------------------------------------------------------------------
# Truth
# ---------------------------------------------------------------------------------------------
def plane_hits(pose: Pose, cam: PinholeCamera, px: np.ndarray) -> np.ndarray:
    """Exact (float64) intersection of the rays of pixels ``px`` (N, 2) with the main plane z = 0
    of F: (N, 3) points, NaN where the ray is parallel or points away."""
    d = rotate(cam.rays_cam(px[:, 0], px[:, 1]), pose.R_cam_from_F.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -pose.C_F[2] / d[:, 2]
    p = pose.C_F + t[:, None] * d
    p[~(t > 0)] = np.nan
    return p


def eval_points(world: FacadeWorld, cam: PinholeCamera, pose: Pose, t_frac: float) -> list[dict]:
    """The evaluation grid: what each grid pixel really sees (ray-cast)."""
    nx, ny = EVAL_GRID
    u = (np.arange(nx) + 0.5) * cam.width / nx - 0.5
    v = (np.arange(ny) + 0.5) * cam.height / ny - 0.5
    uu, vv = np.meshgrid(u, v)
    px = np.column_stack([uu.ravel(), vv.ravel()])
    d = rotate(cam.rays_cam(px[:, 0], px[:, 1]), pose.R_cam_from_F.T)
    hits = world.cast(np.broadcast_to(pose.C_F, d.shape), d, t_frac)
    exact = plane_hits(pose, cam, px)
    out = []
    for i in range(len(px)):
        mat = int(hits.material[i])
        if mat < 0:
            out.append({"px": _l(px[i]), "drawing_m": None, "on_main_plane": False, "surface": "sky", "depth_m": None})
            continue
        q = hits.point[i].astype(float)
        on_main = (mat == fg.WALL and abs(q[2]) < 1e-3 and np.isfinite(exact[i, 0])
                   and np.linalg.norm(exact[i] - q) < 1e-3 * max(1.0, float(hits.t[i])))
        xy = exact[i, :2] if on_main else q[:2]
        out.append({"px": _l(px[i]), "drawing_m": _l(xy), "on_main_plane": bool(on_main),
                    "surface": fg.SURFACE_OF_MATERIAL[mat], "depth_m": 0.0 if on_main else round(float(q[2]), 6)})
    return out


def visible_markers(world: FacadeWorld, cam: PinholeCamera, pose: Pose, t_frac: float,
                    margin_px: float = 2.0, samples: int = 7) -> list[dict]:
    """Markers entirely inside the frame and unoccluded: a 7×7 grid of rays over the black square
    (grown by 1 cm) all reach the wall. The rest of the white quiet border may be occluded."""
    out = []
    g = np.linspace(0.0, 1.0, samples)
    gx, gy = np.meshgrid(g, g)
    for m in world.layout.markers:
        corners = np.column_stack([m.corners_drawing_m(), np.zeros(4)])
        uv, z = pose.project(cam, corners)
        if not (np.all(z > 0.05) and np.all(uv[:, 0] >= margin_px) and np.all(uv[:, 1] >= margin_px)
                and np.all(uv[:, 0] <= cam.width - 1 - margin_px) and np.all(uv[:, 1] <= cam.height - 1 - margin_px)):
            continue
        s = m.rect.grow(0.01)           # the black square and 1 cm of its white border
        pts = np.column_stack([s.x0 + gx.ravel() * (s.x1 - s.x0), s.y0 + gy.ravel() * (s.y1 - s.y0), np.zeros(gx.size)])
        d = pts - pose.C_F
        hits = world.cast(np.broadcast_to(pose.C_F, d.shape), d, t_frac)
        if np.all(hits.material == fg.WALL) and np.all(hits.t > 1.0 - 1e-4):
            out.append({"id": m.id, "corners_px": _l(uv)})
    return out


# ---------------------------------------------------------------------------------------------
# Reference photos
# ---------------------------------------------------------------------------------------------
REFERENCE_VIEWS = (  # camera (x, y, z) in F, looked-at drawing point
    ((4.0, 3.5, 11.0), (4.0, 3.8)), ((12.0, 3.5, 11.0), (12.0, 3.8)), ((20.0, 3.5, 11.0), (20.0, 3.8)),
    ((4.0, 10.0, 11.0), (4.0, 9.6)), ((12.0, 10.0, 11.0), (12.0, 9.6)), ((20.0, 10.0, 11.0), (20.0, 9.6)),
    ((8.0, 7.0, 16.0), (8.0, 7.0)), ((16.0, 7.0, 16.0), (16.0, 7.0)),
)


def pair_candidates(layout: fg.FacadeLayout) -> np.ndarray:
    """Points a surveyor clicks on the main plane: the top corners of window and door openings, (N, 2)."""
    pts = []
    for r in layout.windows + layout.doors:
        pts += [(r.x0, r.y1), (r.x1, r.y1)]
    return np.array(pts, float)


def reference_pairs(world: FacadeWorld, cam: PinholeCamera, pose: Pose, rng: np.random.Generator,
                    margin_px: float = 8.0) -> list[dict]:
    """Pixel ↔ drawing pairs at visible candidate points; pixels carry click noise (σ = 0.7 px)."""
    pts = pair_candidates(world.layout)
    P = np.column_stack([pts, np.zeros(len(pts))])
    uv, z = pose.project(cam, P)
    inside = (z > 0) & (uv[:, 0] > margin_px) & (uv[:, 1] > margin_px) & \
        (uv[:, 0] < cam.width - 1 - margin_px) & (uv[:, 1] < cam.height - 1 - margin_px)
    d = P - pose.C_F
    hits = world.cast(np.broadcast_to(pose.C_F, d.shape), d, REFERENCE_T_FRAC)
    seen = inside & (hits.t > 1.0 - 1e-4)
    pairs = []
    for i in np.flatnonzero(seen):
        noisy = uv[i] + rng.normal(0.0, CLICK_NOISE_PX, 2)
        pairs.append({"px": _l(noisy, 3), "drawing_m": _l(pts[i], 6)})
    return pairs


def reference_pose(view: tuple, R_world_from_F: np.ndarray, rng: np.random.Generator) -> Pose:
    C = np.array(view[0], float) + rng.uniform(-0.3, 0.3, 3)
    T = np.array([view[1][0], view[1][1], 0.0]) + np.append(rng.uniform(-0.4, 0.4, 2), 0.0)
    return Pose(R_cam_from_F=look_at(C, T, float(rng.uniform(-1.5, 1.5)), R_world_from_F), C_F=C)


# ---------------------------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------------------------
def synth_facade(out: Path, *, seed: int = 0, frames: int = 120, size: tuple[int, int] = (1280, 720),
                 texture: str | Path = "default", progress: bool = True, duration_s: float = 30.0) -> FacadeScene:
    """Write a synthetic facade scene to ``out`` (docs/SCENE_FORMAT.md) and return its paths.

    ``frames`` frames of a ``duration_s`` flight (fps = frames / duration_s), each ``size`` =
    (width, height) pixels. The drone flies one route that takes ``ROUTE_S`` = 30 s at 2–3 m/s; a
    shorter ``duration_s`` records only its first ``duration_s`` seconds (e.g. 150 frames over 5 s:
    a 30 fps clip), a longer one flies it more slowly. ``texture``: ``"default"`` (shipped
    photographs) or a folder of photos. The same arguments give the same scene. Writes into a temporary sibling folder and renames it
    into place, so a failure leaves nothing half-written.
    """
    out = Path(out)
    if out.name in ("", ".", ".."):     # name the folder itself
        out = out.resolve()
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"--seed: a whole number of 0 or more, got {seed}")
    check_args(frames, size, duration_s)
    size = (int(size[0]), int(size[1]))
    _check_out(out)
    with sigterm_raises(), folder_lock(out):
        tmp = work_dir(out)
        try:
            _write_scene(tmp, seed=seed, frames=frames, size=size, texture=texture, progress=progress,
                         duration_s=duration_s)
            _check_out(out)         # again: files put there while this ran
            replace_dir(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    root = out.resolve()
    scene = json.loads((root / "scene.json").read_text())
    return FacadeScene(
        root=root, scene=root / "scene.json", drawing=root / scene["drawing"], camera=root / scene["camera"],
        frames=tuple(root / f for f in scene["frames"]),
        references=tuple((root / r["image"], root / r["pairs"]) for r in scene["references"]),
        markers=root / scene["markers"], srt=root / "flight.srt", csv=root / "flight.csv", truth=root / "truth.json")


def _write_scene(root: Path, *, seed: int, frames: int, size: tuple[int, int], texture: str | Path,
                 progress: bool, duration_s: float) -> None:
    layout = fg.default_layout()
    cam = _camera(size)
    R_world_from_F = fg.R_world_from_facade(GEO["azimuth_deg"])
    wall_px_per_m = float(np.clip(200.0 * size[0] / 1280.0, 60.0, 260.0))
    textures = build_textures(texture, layout.width_m, layout.height_m, _rng(seed, 1), wall_px_per_m=wall_px_per_m)
    world = FacadeWorld(layout, textures)
    fps = frames / duration_s
    bar = tqdm(total=frames + len(REFERENCE_VIEWS), desc="synth facade", unit="img", file=sys.stderr,
               disable=None if progress else True)

    (root / "frames").mkdir()
    (root / "references").mkdir()
    if not cv2.imwrite(str(root / "drawing.png"), render_drawing(layout, PX_PER_M)):
        raise OSError(f"{root / 'drawing.png'}: could not write")
    _dump(root / "camera.json", cam.to_json())
    _dump(root / "markers.json", {"dictionary": "DICT_4X4_50", "marker_size_m": fg.MARKER_SIZE_M,
                                  "markers": [{"id": m.id, "corners_drawing_m": _l(m.corners_drawing_m(), 6)}
                                              for m in layout.markers]})

    # reference photos, taken on a calm survey day: no blur, little noise
    rrng = _rng(seed, 2)
    refs = []
    for i, view in enumerate(REFERENCE_VIEWS):
        pose = reference_pose(view, R_world_from_F, rrng)
        img, _ = render_sharp(world, cam, pose, REFERENCE_T_FRAC)
        jpg = finish_exposure(img, rrng, gain=float(rrng.uniform(0.95, 1.05)), read_noise=1.2, shot_noise=0.2)
        name = f"references/ref_{i:02d}"
        _write_jpeg(root / f"{name}.jpg", jpg, 95)
        pairs = reference_pairs(world, cam, pose, rrng)
        if len(pairs) < 8:
            raise InputError(f"--size: {size[0]}x{size[1]} frames are too small: reference view {i} sees only "
                             f"{len(pairs)} of the 8 pair points it needs; give a larger --size")
        _dump(root / f"{name}.pairs.json", pairs)
        refs.append({"image": f"{name}.jpg", "pairs": f"{name}.pairs.json"})
        bar.update(1)

    # the flight
    route_s = max(duration_s, ROUTE_S)
    path = make_path(_rng(seed, 3), route_s, R_world_from_F)
    t = np.arange(frames) / fps
    erng = _rng(seed, 4)
    ev_err = 0.28 * gauss_markov(erng, t, 3.0, 1)[:, 0]
    shutter = 1.0 / np.clip(260.0 * 2.0 ** (0.5 * gauss_markov(erng, t, 6.0, 1)[:, 0]), 120.0, 640.0)
    quality = erng.integers(80, 93, frames)
    frng = _rng(seed, 5)
    truth_frames = []
    poses = []
    frame_names = []
    for i in range(frames):
        t_frac = float(t[i] / route_s)          # fraction of the route (the crane moves with it)
        pose = path.pose(float(t[i]))
        poses.append(pose)
        _check_clear(layout, pose, t_frac)
        img, pts = render_sharp(world, cam, pose, t_frac)
        img = motion_blur(img, pts, cam, pose, path.pose(float(t[i] - shutter[i] / 2)),
                          path.pose(float(t[i] + shutter[i] / 2)))
        sky_frac = float(np.mean(~np.isfinite(pts[..., 0])))
        gain = float(2.0 ** ev_err[i] * (1.0 - 0.3 * sky_frac))
        name = f"frames/frame_{i:04d}.jpg"
        _write_jpeg(root / name, finish_exposure(img, frng, gain=gain), int(quality[i]))
        frame_names.append(name)
        truth_frames.append(_frame_truth(world, cam, pose, path, float(t[i]), t_frac, R_world_from_F, name,
                                         shutter=float(shutter[i]), gain=gain, quality=int(quality[i])))
        bar.update(1)
    bar.close()

    # telemetry with realistic errors
    errs = telemetry_errors(_rng(seed, 6), t, tau_s=GPS_TAU_S)
    home = enu_to_geodetic(R_world_from_F @ HOME_F, GEO["lat"], GEO["lon"], GEO["alt"])[0]
    rows = []
    for i, (pose, tf) in enumerate(zip(poses, truth_frames)):
        C_w = np.asarray(tf["center_enu_m"]) + errs.enu_m[i]
        lat, lon, alt = enu_to_geodetic(C_w, GEO["lat"], GEO["lon"], GEO["alt"])[0]
        a = errs.attitude_deg[i]
        rows.append(TelemetryRow(frame=i, t_s=float(t[i]), lat=float(lat), lon=float(lon), abs_alt_m=float(alt),
                                 rel_alt_m=float(alt - home[2]), yaw_deg=float((tf["yaw_deg"] + a[0]) % 360.0),
                                 pitch_deg=float(tf["pitch_deg"] + a[1]), roll_deg=float(tf["roll_deg"] + 0.3 * a[2]),
                                 iso=int(100 + 10 * round(4 * max(0.0, -ev_err[i]))), shutter_s=float(shutter[i]), ev=0))
    (root / "flight.srt").write_text(format_srt(rows, fps))
    (root / "flight.csv").write_text(format_csv(rows))

    truth = {"markers": {"reference_ids": layout.reference_ids, "test_ids": layout.test_ids,
                         "clusters": [{"reference_ids": [m.id for m in layout.markers if m.cluster == c and m.role == "reference"],
                                       "test_ids": [m.id for m in layout.markers if m.cluster == c and m.role == "test"]}
                                      for c in range(len(layout.clusters))]},
             "telemetry_error": {"horizontal_rms_m": errs.horizontal_rms_m, "vertical_rms_m": round(errs.vertical_rms_m, 4),
                                 "tau_s": GPS_TAU_S, "attitude_sigma_deg": 1.0},
             "home": {"lat": float(home[0]), "lon": float(home[1]), "alt": float(home[2])},
             "frames": truth_frames}
    _dump(root / "truth.json", truth)
    scene = {"px_per_m": PX_PER_M, "drawing": "drawing.png", "geo": dict(GEO), "camera": "camera.json",
             "fps": fps, "duration_s": duration_s, "frames": frame_names, "references": refs,
             "markers": "markers.json", "telemetry": ["flight.srt", "flight.csv"], "seed": int(seed),
             "texture": "default" if str(texture) == "default" else str(Path(texture).resolve()),
             "truth": "truth.json"}
    _dump(root / "scene.json", scene)


def _check_clear(layout: fg.FacadeLayout, pose: Pose, t_frac: float) -> None:
    hook = fg.crane_hook(t_frac)
    if np.linalg.norm(pose.C_F - hook) < 1.2 or pose.C_F[2] < 2.5 or pose.C_F[1] < 0.5:
        raise RuntimeError(f"flight path collides with the scene at t_frac={t_frac:.3f}: {pose.C_F}")


def _frame_truth(world: FacadeWorld, cam: PinholeCamera, pose: Pose, path: FlightPath, t_s: float, t_frac: float,
                 R_world_from_F: np.ndarray, name: str, *, shutter: float, gain: float, quality: int) -> dict:
    R_cw = pose.R_cam_from_F @ R_world_from_F.T
    C_w = R_world_from_F @ pose.C_F
    t_cw = -R_cw @ C_w
    yaw, pitch, roll = attitude_from_R(R_cw.T)
    lat, lon, alt = enu_to_geodetic(C_w, GEO["lat"], GEO["lon"], GEO["alt"])[0]
    H_fd = pose.H_frame_from_drawing(cam)
    H_df = np.linalg.inv(H_fd)
    H_df /= H_df[2, 2]
    axis = pose.R_cam_from_F[2]
    return {"frame": name, "t_s": round(t_s, 6), "K": _l(cam.K), "R_cam_from_world": _l(R_cw, 12),
            "t_cam_from_world": _l(t_cw, 9), "center_enu_m": _l(C_w, 9),
            "lat": float(lat), "lon": float(lon), "alt": float(alt),
            "yaw_deg": round(yaw, 6), "pitch_deg": round(pitch, 6), "roll_deg": round(roll, 6),
            "H_drawing_from_frame": _l(H_df, 15),
            "distance_m": round(float(pose.C_F[2]), 4),
            "out_of_plane_deg": round(float(np.degrees(np.arctan2(axis[0], -axis[2]))), 3),
            "speed_m_s": round(path.speed(t_s), 4), "shutter_s": round(shutter, 6), "exposure_gain": round(gain, 4),
            "jpeg_quality": quality,
            "eval_points": eval_points(world, cam, pose, t_frac),
            "markers_visible": visible_markers(world, cam, pose, t_frac)}
