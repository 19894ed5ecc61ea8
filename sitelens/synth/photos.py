"""``sitelens synth photos``: a textured synthetic building site seen from many camera poses.

Buildings (boxes whose walls carry crops of real photographs, ``photo_textures/``), a
ground and plain walls of seeded noise, a scaffold of thin poles, ray-cast headless with Open3D's
``RaycastingScene`` and a bilinear texture lookup. Each view is a JPEG with EXIF (make/model,
focal length, capture time, GPS with consumer-grade noise); ``truth.json`` holds the exact
poses, ``gcp.json`` control points (surveyed corners with their pixel positions), ``plan.ifc``
and ``schedule.csv`` the as-planned model and its schedule (truth.json ``plan``: which elements
were built).

World frame: local ENU metres around ``origin`` (WGS84). Cameras: OpenCV axes (x right,
y down, z forward), pinhole, principal point at the image centre, pixel centres at
(u + 0.5, v + 0.5) as in COLMAP. x_cam = R_cam_from_world · x_world + t_cam_from_world.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import piexif
from PIL import Image
from tqdm import tqdm

from sitelens.errors import InputError
from sitelens.io.exif import MAX_PHOTO_ASPECT, MIN_PHOTO_SIDE_PX
from sitelens.outdir import check_out_dir, folder_lock, replace_dir, sigterm_raises, work_dir
from sitelens.synth.texture_atlas import remap_points

logger = logging.getLogger(__name__)

TEXTURE_DIR = Path(__file__).with_name("photo_textures")
SYNTH_MAKE, SYNTH_MODEL = "sitelens", "synthcam"   # sensor 6.4 mm wide in sitelens.io.exif.SENSOR_WIDTH_MM
SENSOR_WIDTH_MM = 6.4
FOCAL_OVER_WIDTH = 0.85                            # f_px = 0.85 · width (≈ 61° horizontal field of view)
ORIGIN = (55.7040, 13.1910, 40.0)                  # a made-up site origin (lat°, lon°, alt m as EXIF GPS gives it)
RTK_SINGLE_SIGMA_M = 1.5       # an RTK drone's fix without corrections (single solution): σ per horizontal axis (m)
RTK_FALSE_FIX_M = (1.0, 3.0)   # a false fix's horizontal error (m, drawn uniformly in this range)
MAX_SIDE_PX = 8192             # a photo's width and height at most
MAX_VIEWS = 5000               # photos of one site at most
MAX_GPS_SIGMA_M = 100.0        # GPS noise σ at most (more puts a photo off the site's map, and off EXIF's range)


@dataclass(frozen=True)
class Quad:
    """A textured rectangle: corners (4, 3) ENU metres p0..p3 (counter-clockwise seen from outside),
    texture file name (None: plain colour), uv (4, 2) texture coordinates of the corners."""

    corners: np.ndarray
    texture: str | None
    uv: np.ndarray
    colour: tuple[float, float, float] = (0.6, 0.6, 0.6)
    noise: bool = False          # plain colour × a seeded multi-scale noise in the quad's own plane


def _box_quads(x0: float, y0: float, w: float, d: float, h: float, walls: list[str | tuple[float, float, float]],
               roof_colour: tuple[float, float, float], z0: float = 0.0) -> list[Quad]:
    """Four walls (a photo texture name, or a render colour for noisy plaster) and a flat roof."""
    p = [np.array(v, float) for v in [(x0, y0, z0), (x0 + w, y0, z0), (x0 + w, y0 + d, z0), (x0, y0 + d, z0)]]
    up = np.array([0, 0, h], float)
    quads = []
    for k in range(4):
        a, b = p[k], p[(k + 1) % 4]
        corners = np.array([a, b, b + up, a + up])
        if isinstance(walls[k], str):
            quads.append(Quad(corners, walls[k], np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)))
        else:
            quads.append(Quad(corners, None, np.zeros((4, 2)), walls[k], noise=True))
    quads.append(Quad(np.array([q + up for q in p]), None, np.zeros((4, 2)), roof_colour, noise=True))
    return quads


def _pole(a: np.ndarray, b: np.ndarray, r: float, colour) -> list[Quad]:
    """A square tube of half-width r from a to b (solid colour)."""
    axis = (b - a) / np.linalg.norm(b - a)
    t = np.cross(axis, [0, 0, 1.0]) if abs(axis[2]) < 0.9 else np.cross(axis, [1.0, 0, 0])
    t /= np.linalg.norm(t)
    s = np.cross(axis, t)
    offs = [r * (t + s), r * (-t + s), r * (-t - s), r * (t - s)]
    uv = np.zeros((4, 2))
    return [Quad(np.array([a + offs[k], a + offs[(k + 1) % 4], b + offs[(k + 1) % 4], b + offs[k]]), None, uv, colour)
            for k in range(4)]


@dataclass(frozen=True)
class Box:
    """A building's footprint corner (x0, y0), size w × d and height h (ENU metres, on z = 0)."""

    x0: float
    y0: float
    w: float
    d: float
    h: float


def site_boxes(rng: np.random.Generator) -> list[Box]:
    """The three buildings of the synthetic site (their position jittered by ±0.5 m)."""
    jitter = rng.uniform(-0.5, 0.5, size=6)
    return [Box(-14 + jitter[0], 3 + jitter[1], 12, 8, 9), Box(4 + jitter[2], 4 + jitter[3], 10, 10, 12),
            Box(-6 + jitter[4], -14 + jitter[5], 14, 6, 7)]


def site_quads(rng: np.random.Generator, boxes: list[Box] | None = None) -> list[Quad]:
    """Three buildings (``boxes``, else drawn from rng), ground, and a scaffold in front of the
    tallest building (ENU metres)."""
    q: list[Quad] = []
    # ground and plain walls: colour × a seeded multi-scale noise, unique everywhere. Each photo
    # is used once: a repeated (even mirrored) facade would be matched across buildings and
    # fold the reconstruction (facades are nearly mirror-symmetric).
    g = 40.0
    q.append(Quad(np.array([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]], float), None, np.zeros((4, 2)),
                  (0.58, 0.53, 0.46), noise=True))
    b1, b2, b3 = boxes if boxes is not None else site_boxes(rng)
    plaster = [(0.85, 0.8, 0.7), (0.7, 0.72, 0.75), (0.8, 0.65, 0.5), (0.75, 0.75, 0.65)]
    q += _box_quads(b1.x0, b1.y0, b1.w, b1.d, b1.h,
                    ["facade_dom_berlin01.jpg", plaster[0], "facade_white_lund20.jpg", plaster[1]], (0.35, 0.2, 0.18))
    q += _box_quads(b2.x0, b2.y0, b2.w, b2.d, b2.h,
                    ["facade_brick_lund12.jpg", "facade_yellow_lund03.jpg", plaster[2], plaster[3]], (0.4, 0.4, 0.42))
    q += _box_quads(b3.x0, b3.y0, b3.w, b3.d, b3.h,
                    ["facade_redbrick_lund26.jpg", plaster[1], plaster[2], plaster[0]], (0.3, 0.3, 0.3))
    # scaffold: standards and ledgers 1.2 m in front of building 2's south wall
    y = b2.y0 - 1.2
    x0 = b2.x0
    steel, wood = (0.75, 0.72, 0.65), (0.55, 0.38, 0.2)
    for i in range(5):
        x = x0 + 0.5 + i * 2.25
        q += _pole(np.array([x, y, 0.0]), np.array([x, y, 10.5]), 0.05, steel)
    for k in range(1, 6):
        z = 2.0 * k
        q += _pole(np.array([x0 + 0.4, y, z]), np.array([x0 + 9.6, y, z]), 0.04, steel)
        q += _pole(np.array([x0 + 0.4, y + 0.3, z - 0.05]), np.array([x0 + 9.6, y + 0.3, z - 0.05]), 0.12, wood)
    return q


def _load_textures(names: set[str]) -> dict[str, np.ndarray]:
    out = {}
    for n in names:
        p = TEXTURE_DIR / n
        if not p.is_file():
            raise InputError(f"{p}: texture missing from the package")
        out[n] = np.asarray(Image.open(p).convert("RGB"), dtype=np.float32) / 255.0
    return out


def _sample(tex: np.ndarray, uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at (N,) pixel coordinates, the texture tiled beyond its edges."""
    return remap_points(tex, uu, vv, border=cv2.BORDER_WRAP)


class SiteRenderer:
    """Ray-casts the quads; ``render(K, R_cam_from_world, t, w, h)`` → (h, w, 3) uint8 RGB and (h, w) z depth m."""

    def __init__(self, quads: list[Quad], seed: int):
        self.quads = quads
        verts, tris, uvs = [], [], []
        for i, qd in enumerate(quads):
            verts.append(qd.corners)
            tris += [[4 * i, 4 * i + 1, 4 * i + 2], [4 * i, 4 * i + 2, 4 * i + 3]]
            uvs += [qd.uv[[0, 1, 2]], qd.uv[[0, 2, 3]]]
        self.vertices = np.concatenate(verts).astype(np.float32)
        self.triangles = np.array(tris, dtype=np.uint32)
        self.tri_uv = np.array(uvs, dtype=np.float32)                          # (T, 3, 2)
        self.tri_quad = np.repeat(np.arange(len(quads)), 2)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
        self.textures = _load_textures({qd.texture for qd in quads if qd.texture})
        self.tex_names = sorted(self.textures)
        # a smooth world-space brightness field makes repeated texture tiles distinguishable
        rng = np.random.default_rng(seed + 7)
        # gravel: octaves of 4 m, 1 m and 0.25 m cells over ±48 m
        self.ground_fields = [(rng.uniform(-1, 1, (int(96 / c) + 1,) * 2).astype(np.float32), c, a)
                              for c, a in ((4.0, 0.25), (1.0, 0.2), (0.25, 0.3))]
        self.noise_k = rng.normal(size=(8, 3)) * 0.25
        self.noise_p = rng.uniform(0, 2 * np.pi, size=8)
        normals = []
        for qd in quads:
            n = np.cross(qd.corners[1] - qd.corners[0], qd.corners[3] - qd.corners[0])
            normals.append(n / (np.linalg.norm(n) + 1e-12))
        sun = np.array([0.4, -0.5, 0.77])
        sun /= np.linalg.norm(sun)
        self.shade = np.array([0.55 + 0.45 * abs(float(n @ sun)) for n in normals], dtype=np.float32)

    def _brightness(self, x: np.ndarray) -> np.ndarray:
        b = 1.0 + 0.12 * np.sin(x @ self.noise_k.T + self.noise_p).mean(axis=1) * 2
        return b

    def _plane_noise(self, qi: int, x: np.ndarray) -> np.ndarray:
        """Multi-scale noise (mean 1) at world points x (N, 3) on quad qi, in its own 2-D coordinates."""
        c = self.quads[qi].corners
        e1 = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
        e2 = (c[3] - c[0]) / np.linalg.norm(c[3] - c[0])
        s_ = np.mod((x - c[0]) @ e1 + 48 + 17.0 * qi, 96.0).astype(np.float32)
        t_ = np.mod((x - c[0]) @ e2 + 48 + 11.0 * qi, 96.0).astype(np.float32)
        f = np.ones(len(x), np.float32)
        for grid, cell, amp in self.ground_fields:
            f += amp * _sample(np.repeat(grid[..., None], 3, 2), s_ / cell, t_ / cell)[:, 0]
        return f

    def render(self, K: np.ndarray, R_cam_from_world: np.ndarray, t_cam_from_world: np.ndarray,
               width: int, height: int, sky: tuple[float, float, float] = (0.62, 0.75, 0.92)
               ) -> tuple[np.ndarray, np.ndarray]:
        """The view of a pinhole camera (K, world → camera R, t; OpenCV axes, pixel centres at
        +0.5): RGB (height, width, 3) uint8 and depth (height, width), the z of each pixel's
        surface point in the camera frame (metres; inf where a ray hits nothing)."""
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
        d_cam = pix @ np.linalg.inv(K).T
        d_world = d_cam @ R_cam_from_world          # = (R^T d_cam^T)^T
        centre = -R_cam_from_world.T @ t_cam_from_world
        rays = np.concatenate([np.broadcast_to(centre, d_world.shape), d_world], 1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        buv = ans["primitive_uvs"].numpy()
        hit = np.isfinite(t_hit)
        img = np.empty((len(rays), 3), np.float32)
        sky_v = np.array(sky, np.float32)
        img[:] = sky_v * (0.9 + 0.1 * (v.reshape(-1) / height))[:, None]
        idx = np.nonzero(hit)[0]
        pr = prim[idx]
        b1, b2 = buv[idx, 0], buv[idx, 1]
        tuv = self.tri_uv[pr]
        uvh = tuv[:, 0] * (1 - b1 - b2)[:, None] + tuv[:, 1] * b1[:, None] + tuv[:, 2] * b2[:, None]
        qidx = self.tri_quad[pr]
        col = np.empty((len(idx), 3), np.float32)
        for qi in np.unique(qidx):
            sel = qidx == qi
            qd = self.quads[qi]
            if qd.texture is None:
                col[sel] = qd.colour
                continue
            tex = self.textures[qd.texture]
            th, tw = tex.shape[:2]
            uu = np.mod(uvh[sel, 0], 1.0) * (tw - 1)
            vv = np.mod(uvh[sel, 1], 1.0) * (th - 1)
            col[sel] = _sample(tex, uu, vv)
        xw = centre + d_world[idx] * t_hit[idx, None]
        bright = self._brightness(xw)
        for qi in np.unique(qidx):
            if self.quads[qi].noise:
                sel = qidx == qi
                bright[sel] *= self._plane_noise(int(qi), xw[sel])
        img[idx] = col * (self.shade[qidx] * bright)[:, None]
        # the rays are K⁻¹ (u, v, 1), of camera z 1: the ray parameter of the hit is its z depth
        depth = np.where(hit, t_hit, np.inf)
        rgb = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3)
        return rgb, depth.reshape(height, width)

    def visible(self, centre: np.ndarray, x: np.ndarray) -> bool:
        """Is world point x (3,) seen from centre without occlusion?"""
        d = x - centre
        ans = self.scene.cast_rays(o3d.core.Tensor(np.concatenate([centre, d])[None].astype(np.float32)))
        return bool(ans["t_hit"].numpy()[0] > 0.999)


def look_at(centre: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """R_cam_from_world (3, 3) of an OpenCV camera at centre looking at target, world up = +z."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R


def camera_poses(n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """n (centre, R_cam_from_world) on a loop around the site: handheld (1.6 m) and mast/drone (5–9 m) heights."""
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n + rng.uniform(-0.03, 0.03)
        r = 27.0 + rng.uniform(-2, 2)
        h = 1.6 + rng.uniform(-0.1, 0.1) if i % 3 else rng.uniform(5.0, 9.0)
        c = np.array([r * math.cos(a), r * math.sin(a), h])
        target = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(3, 5)])
        poses.append((c, look_at(c, target, rng.uniform(-3, 3))))
    return poses


def _rational(x: float, den: int = 10000) -> tuple[int, int]:
    f = Fraction(x).limit_denominator(den)
    return f.numerator, f.denominator


def _dms(deg: float) -> tuple[tuple[int, int], ...]:
    deg = abs(deg)
    d = int(deg)
    m = int((deg - d) * 60)
    s = (deg - d - m / 60) * 3600
    return (d, 1), (m, 1), (int(round(s * 1e6)), 1_000_000)


def exif_bytes(width: int, height: int, focal_mm: float, when: datetime, lat: float, lon: float, alt: float) -> bytes:
    """EXIF (piexif) with make/model, focal length, capture time and GPS (lat°, lon°, alt m)."""
    zeroth = {piexif.ImageIFD.Make: SYNTH_MAKE, piexif.ImageIFD.Model: SYNTH_MODEL}
    exif = {piexif.ExifIFD.FocalLength: _rational(focal_mm),
            piexif.ExifIFD.FocalLengthIn35mmFilm: int(round(focal_mm / SENSOR_WIDTH_MM * 36)),
            piexif.ExifIFD.DateTimeOriginal: when.strftime("%Y:%m:%d %H:%M:%S"),
            piexif.ExifIFD.PixelXDimension: width, piexif.ExifIFD.PixelYDimension: height}
    gps = {piexif.GPSIFD.GPSLatitudeRef: "N" if lat >= 0 else "S", piexif.GPSIFD.GPSLatitude: _dms(lat),
           piexif.GPSIFD.GPSLongitudeRef: "E" if lon >= 0 else "W", piexif.GPSIFD.GPSLongitude: _dms(lon),
           piexif.GPSIFD.GPSAltitudeRef: 0 if alt >= 0 else 1, piexif.GPSIFD.GPSAltitude: _rational(abs(alt), 1000)}
    return piexif.dump({"0th": zeroth, "Exif": exif, "GPS": gps, "1st": {}, "thumbnail": None})


def control_points(renderer: SiteRenderer, quads: list[Quad]) -> list[np.ndarray]:
    """Surveyed points: the top and bottom corners of every building wall, (3,) ENU metres each."""
    pts = []
    for qd in quads:
        if (qd.texture is None and not qd.noise) or abs(qd.corners[0, 2] - qd.corners[1, 2]) > 1e-6 or qd.corners[2, 2] <= 0.1:
            continue
        if abs(qd.corners[0, 2] - qd.corners[2, 2]) < 1e-6:
            continue  # roof
        pts += [qd.corners[0] + [0, 0, 0.5], qd.corners[3] - [0, 0, 0.5]]
    uniq = []
    for p in pts:
        if all(np.linalg.norm(p - u) > 0.5 for u in uniq):
            uniq.append(p)
    return uniq


@dataclass(frozen=True)
class SiteDraw:
    """What one seed of ``write_photo_site`` draws before rendering: the site's boxes and quads,
    the camera poses ((centre ENU m, R_cam_from_world) each), the GPS error of each photo (ENU m,
    (N, 3)) and the scene extent (m: diagonal of the bounding box of the structures and cameras;
    ``structures_extent_m``: of the buildings and scaffold alone, about half of it, since the
    cameras circle the site some 25 m out)."""

    boxes: list
    quads: list
    poses: list[tuple[np.ndarray, np.ndarray]]
    gps_noise_m: np.ndarray
    extent_m: float
    structures_extent_m: float


def draw_site(rng: np.random.Generator, n_views: int, gps_sigma_m: float, gps_sigma_v_m: float) -> SiteDraw:
    """The site, camera poses and GPS errors ``write_photo_site`` renders, from ``rng`` (the
    rest of its draws, the control points' pixel noise, follow from the same generator). Cheap:
    GPS alignment can be studied over many seeds without rendering a photo."""
    boxes = site_boxes(rng)
    quads = site_quads(rng, boxes)
    poses = camera_poses(n_views, rng)
    noise = np.column_stack([rng.normal(0, gps_sigma_m, (n_views, 2)), rng.normal(0, gps_sigma_v_m, n_views)])
    struct = np.concatenate([qd.corners for qd in quads[1:]])   # quads[0] is the ground
    allp = np.concatenate([struct, np.array([c for c, _ in poses])])
    return SiteDraw(boxes, quads, poses, noise, float(np.linalg.norm(allp.max(0) - allp.min(0))),
                    float(np.linalg.norm(struct.max(0) - struct.min(0))))


def dji_rtk_xmp(sigma_h_m: float, sigma_v_m: float, flag: int = 50) -> bytes:
    """An XMP packet as an RTK drone writes it (DJI's drone-dji namespace): the solution RtkFlag
    (50 fixed, 34 float, 16 single) with its stated σ's (RtkStdLon, RtkStdLat, RtkStdHgt, metres)."""
    return ('<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
            '<rdf:Description rdf:about="" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
            f'drone-dji:RtkFlag="{flag}" drone-dji:RtkStdLon="{sigma_h_m:.5f}" drone-dji:RtkStdLat="{sigma_h_m:.5f}" '
            f'drone-dji:RtkStdHgt="{sigma_v_m:.5f}"/></rdf:RDF></x:xmpmeta>').encode()


@dataclass(frozen=True)
class RtkFaults:
    """Which photos of an RTK flight ``rtk_faults`` spoils, and how: ``single`` lost the RTK fix
    (a single-point solution, consumer-grade noise, stated as such); ``false_fix`` state a fixed
    solution with centimetre σ's but lie metres off (a wrong fix, as multipath near structures
    gives). ``noise_m``: the replacement GPS errors (ENU m) of those photos."""

    single: tuple[int, ...] = ()
    false_fix: tuple[int, ...] = ()
    noise_m: dict[int, np.ndarray] = field(default_factory=dict)


def rtk_faults(seed: int, n_views: int, n_single: int, n_false: int) -> RtkFaults:
    """Draw ``n_single`` photos that lose the fix (horizontal σ ``RTK_SINGLE_SIGMA_M`` per axis,
    vertical twice that) and ``n_false`` with a false fix (an error of ``RTK_FALSE_FIX_M`` metres
    horizontally in a random direction, up to ±1 m vertically), from a generator of their own:
    the site and every other photo's noise are those of the same seed without faults."""
    if n_single < 0 or n_false < 0 or n_single + n_false > n_views:
        raise InputError(f"--rtk-single/--rtk-false-fix: 0 to {n_views} photos in all, got {n_single} and {n_false}")
    if n_single == n_false == 0:
        return RtkFaults()
    rng = np.random.default_rng([seed, 4242])
    pick = rng.permutation(n_views)
    single = tuple(sorted(int(i) for i in pick[:n_single]))
    false = tuple(sorted(int(i) for i in pick[n_single:n_single + n_false]))
    noise = {i: np.r_[rng.normal(0, RTK_SINGLE_SIGMA_M, 2), rng.normal(0, 2 * RTK_SINGLE_SIGMA_M)] for i in single}
    for i in false:
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(*RTK_FALSE_FIX_M)
        noise[i] = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(-1.0, 1.0)])
    return RtkFaults(single, false, noise)


def write_photo_site(out: Path, *, seed: int = 0, n_views: int = 36, width: int = 1024, height: int = 768,
                     gps_sigma_m: float = 2.0, gps_sigma_v_m: float | None = None, gcp_px_sigma: float = 0.5,
                     quality: int = 92, rtk: bool = False, rtk_single: int = 0, rtk_false_fix: int = 0) -> dict:
    """Render the site into out/ (images/view_NNN.jpg, truth.json, gcp.json, and the as-planned
    plan.ifc with its schedule.csv: ``sitelens.synth.plan``); returns a summary dict.

    gps_sigma_m: horizontal GPS noise (m, per axis, independent per photo); vertical noise is
    gps_sigma_v_m (default 1.5 × horizontal). rtk: the photos also carry an RTK drone's XMP
    (``dji_rtk_xmp``) stating a fixed solution with those σ's (give σ's of centimetres then);
    rtk_single / rtk_false_fix photos of them are spoilt as ``rtk_faults`` draws (truth.json
    names them per view: "gps_rtk" single, "gps_fault" false_fix).
    Written to a temp folder, renamed at the end.
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"--seed: a whole number of 0 or more, got {seed}")
    if not 3 <= n_views <= MAX_VIEWS:
        raise InputError(f"--views: 3 to {MAX_VIEWS} views, got {n_views}")
    if min(width, height) < MIN_PHOTO_SIDE_PX or max(width, height) > MAX_PHOTO_ASPECT * min(width, height):
        raise InputError(f"--width/--height: at least {MIN_PHOTO_SIDE_PX} pixels each and at most "
                         f"{MAX_PHOTO_ASPECT:.0f}:1, got {width}×{height} (what reconstruct reads as a photo)")
    for name, v in (("--width", width), ("--height", height)):
        if v > MAX_SIDE_PX:
            raise InputError(f"{name}: at most {MAX_SIDE_PX} pixels, got {v}")
    for name, v in (("--gps-sigma-m", gps_sigma_m), ("gps_sigma_v_m", gps_sigma_v_m)):
        if v is not None and not (np.isfinite(v) and 0 <= v <= MAX_GPS_SIGMA_M):
            raise InputError(f"{name}: a GPS noise σ of 0 m or more, at most {MAX_GPS_SIGMA_M:g} m, got {v}")
    sv = 1.5 * gps_sigma_m if gps_sigma_v_m is None else gps_sigma_v_m
    if (rtk_single or rtk_false_fix) and not rtk:
        raise InputError("--rtk-single/--rtk-false-fix: spoil an RTK flight's fixes; give --rtk too")
    faults = rtk_faults(seed, n_views, rtk_single, rtk_false_fix)
    out = Path(out)
    if out.name in ("", ".", ".."):     # name the folder itself
        out = out.resolve()
    check_out_dir(out, _is_photo_site, "synthetic photo site")
    with sigterm_raises(), folder_lock(out):
        return _write_photo_site(out, seed=seed, n_views=n_views, width=width, height=height,
                                 gps_sigma_m=gps_sigma_m, sv=sv, gcp_px_sigma=gcp_px_sigma, quality=quality,
                                 rtk=rtk, faults=faults)


def _is_photo_site(d: Path) -> bool:
    """Whether ``d`` is a folder ``write_photo_site`` wrote (which a later run may replace)."""
    return (d / "truth.json").is_file() and (d / "images").is_dir()


def _write_photo_site(out: Path, *, seed: int, n_views: int, width: int, height: int, gps_sigma_m: float,
                      sv: float, gcp_px_sigma: float, quality: int, rtk: bool, faults: RtkFaults) -> dict:
    from sitelens.reconstruct.georegister import EnuOrigin

    rng = np.random.default_rng(seed)
    site = draw_site(rng, n_views, gps_sigma_m, sv)
    boxes, quads, poses, noise, extent = site.boxes, site.quads, site.poses, site.gps_noise_m.copy(), site.extent_m
    for i, e in faults.noise_m.items():
        noise[i] = e
    renderer = SiteRenderer(quads, seed)
    f_px = FOCAL_OVER_WIDTH * width
    K = np.array([[f_px, 0, width / 2], [0, f_px, height / 2], [0, 0, 1.0]])
    focal_mm = f_px / max(width, height) * SENSOR_WIDTH_MM   # the sensor's width lies along the longer side
    origin = EnuOrigin(*ORIGIN)
    work = work_dir(out)
    try:
        (work / "images").mkdir()
        t0 = datetime(2026, 5, 4, 9, 0, 0)
        views = []
        centres = np.array([c for c, _ in poses])
        gps_lla = origin.to_wgs84(centres + noise)
        true_lla = origin.to_wgs84(centres)
        for i, (c, R) in enumerate(tqdm(poses, desc="render photos", unit="view", disable=None)):
            t = -R @ c
            rgb, _ = renderer.render(K, R, t, width, height)
            name = f"images/view_{i:03d}.jpg"
            lat, lon, alt = gps_lla[i]
            single = i in faults.single
            xmp = (dji_rtk_xmp(RTK_SINGLE_SIGMA_M, 2 * RTK_SINGLE_SIGMA_M, flag=16) if single
                   else dji_rtk_xmp(gps_sigma_m, sv))
            Image.fromarray(rgb).save(work / name, quality=quality,
                                      exif=exif_bytes(width, height, focal_mm, t0 + timedelta(seconds=20 * i), lat, lon, alt),
                                      **({"xmp": xmp} if rtk else {}))
            fault = ({"gps_rtk": "single" if single else "fixed"} if rtk else {}) | (
                {"gps_fault": "false_fix"} if i in faults.false_fix else {})
            views.append({"image": name.split("/", 1)[1], "R_cam_from_world": R.tolist(), "t_cam_from_world": t.tolist(),
                          "center_enu_m": c.tolist(), "lat": true_lla[i, 0], "lon": true_lla[i, 1], "alt": true_lla[i, 2],
                          "gps_lat": lat, "gps_lon": lon, "gps_alt": alt,
                          "gps_error_m": float(np.linalg.norm(noise[i])), **fault})
        # control points seen (unoccluded, inside the frame) in at least 3 views
        gcps = []
        for k, X in enumerate(control_points(renderer, quads)):
            obs = []
            for v, (c, R) in zip(views, poses):
                xc = R @ X + np.array(v["t_cam_from_world"])
                if xc[2] <= 0.5:
                    continue
                uv = (K @ xc)[:2] / xc[2]
                if not (5 <= uv[0] < width - 5 and 5 <= uv[1] < height - 5) or not renderer.visible(c, X):
                    continue
                obs.append({"image": v["image"], "px": (uv + rng.normal(0, gcp_px_sigma, 2)).tolist()})
            if len(obs) >= 3:
                gcps.append({"name": f"GCP{k:02d}", "enu_m": X.tolist(), "observations": obs})
        truth = {"origin": origin.to_dict(), "frame": "enu", "width": width, "height": height, "K": K.tolist(),
                 "camera": {"model": "PINHOLE", "fx": f_px, "fy": f_px, "cx": width / 2, "cy": height / 2},
                 "scene_extent_m": extent, "scene_extent_definition":
                     "diagonal of the bounding box of the buildings, scaffold and camera centres",
                 "structures_extent_m": site.structures_extent_m, "structures_extent_definition":
                     "diagonal of the bounding box of the buildings and scaffold alone",
                 "pixel_convention": "COLMAP's: the top-left pixel's centre is (0.5, 0.5), so cx = width / 2",
                 "gps_sigma_m": gps_sigma_m, "gps_sigma_v_m": sv, "gps_rtk": rtk, "seed": seed, "views": views}
        from sitelens.synth.plan import write_plan_ifc, write_schedule
        planned = write_plan_ifc(work / "plan.ifc", boxes, ORIGIN)
        write_schedule(work / "schedule.csv", planned)
        truth["plan"] = {"file": "plan.ifc", "schedule": "schedule.csv", "elements": planned}
        (work / "truth.json").write_text(json.dumps(truth, indent=1))
        (work / "gcp.json").write_text(json.dumps({"crs": "enu", "origin": origin.to_dict(), "points": gcps}, indent=1))
        check_out_dir(out, _is_photo_site, "synthetic photo site")   # again: files put there while this ran
        replace_dir(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return {"out": str(out), "images": str(out / "images"), "truth": str(out / "truth.json"),
            "gcp": str(out / "gcp.json"), "plan": str(out / "plan.ifc"), "schedule": str(out / "schedule.csv"),
            "views": n_views, "control_points": len(gcps),
            "scene_extent_m": extent, "focal_px": f_px}
