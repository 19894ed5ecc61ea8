"""Synthetic depth-camera scans of stockpiles with exact volumes (``sitelens synth scan``).

The world is local ENU metres (x east, y north, z up). The ground is a gently tilted,
undulating surface ``z = ground_z(x, y)``; on it stand piles — cones, truncated-gaussian
mounds, irregular mounds, frustums, boxes and upright hay-bale cylinders — whose volume
*above the ground surface* is known in closed form (boxes and cylinders: closed form plus a
Gauss–Legendre quadrature of the smooth ground under their flat top).

A drone flies a lawnmower path over the site at ~3 m/s with a forward-tilted depth camera
(frames spread evenly over the flight); Open3D's
``RaycastingScene`` renders each frame through the integer pixel centres of the scan format
(rays K⁻¹ [u, v, 1], not ``create_rays_pinhole``'s u + 0.5). Depth gets a D435-like error
model: noise σ = 0.005 z² (2 % at 4 m, partly spatially correlated), holes at depth edges and
on dark surfaces, 0.3–7 m range, millimetre quantisation. Raw sensors are written too: a
200 Hz IMU in the depth camera's axes with bias and noise, 5 Hz GNSS with 1.5 m noise, and a
30 Hz tracking camera (mounted rotated) whose pose drifts ≈ 1 % of distance.

Written files: see :mod:`sitelens.io.depth`, plus ``truth.json`` (piles, exact volumes,
ground, the tracking camera's mounting rotation) and the raw sensor CSVs.
"""
from __future__ import annotations

import logging
import math
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from sitelens.errors import InputError
from sitelens.io.depth import Intrinsics, write_csv_table, write_depth_png, write_json_atomic, write_tum_poses
from sitelens.outdir import folder_lock, is_os_litter, replace_dir, sigterm_raises, work_dir

logger = logging.getLogger(__name__)

GRAVITY = np.array([0.0, 0.0, -9.81])
IMU_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
GNSS_COLUMNS = ("t", "x", "y", "z")
TRACKING_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "ax", "ay", "az")
KINDS = ("cone", "gaussian", "irregular", "frustum", "box", "cylinder")
#: kinds a scan may also hold when asked (``--kinds``): ``spread``, a low, wide cone (a graded
#: heap of topsoil: 0.4–0.7 m high, 3.5–4.5 m in radius, flanks of 5–11°)
EXTRA_KINDS = ("spread",)
MAX_SIDE_PX = 8192         # a depth frame's width and height at most
MAX_FRAMES = 20_000        # depth frames of one scan at most
MAX_SITE_M = 500.0         # the site's sides at most (its ground is ray-cast on a 0.2 m grid)


@dataclass(frozen=True)
class Ground:
    """``z = sx·x + sy·y + Σ amp_k sin(kx_k x + ky_k y + phase_k)``, metres."""

    sx: float
    sy: float
    waves: tuple[tuple[float, float, float, float], ...]  # (amp, kx, ky, phase)

    def z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        out = self.sx * x + self.sy * y
        for amp, kx, ky, ph in self.waves:
            out = out + amp * np.sin(kx * x + ky * y + ph)
        return out


@dataclass(frozen=True)
class Pile:
    """One object. ``params`` in metres/radians; ``volume_m3`` exact above the ground surface."""

    id: int
    kind: str
    center_m: tuple[float, float]
    radius_m: float  # bounding radius of the footprint
    params: dict = field(default_factory=dict)
    volume_m3: float = 0.0
    footprint_m2: float = 0.0
    height_m: float = 0.0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height above ground (m) for heightfield kinds; zero outside the footprint."""
        p = self.params
        dx, dy = x - self.center_m[0], y - self.center_m[1]
        r = np.hypot(dx, dy)
        if self.kind in ("cone", "spread"):
            return p["H"] * np.clip(1 - r / p["R"], 0, None)
        if self.kind == "frustum":
            R, rt, H = p["R"], p["r_top"], p["H"]
            return np.where(r <= rt, H, H * np.clip((R - r) / (R - rt), 0, None))
        if self.kind == "gaussian":
            A, s, R = p["A"], p["sigma"], p["R"]
            eR = math.exp(-R * R / (2 * s * s))
            return np.where(r < R, A * (np.exp(-r * r / (2 * s * s)) - eR) / (1 - eR), 0.0)
        if self.kind == "irregular":
            th = np.arctan2(dy, dx)
            Rt = p["R0"] * (1 + sum(e * np.cos(k * th + ph) for k, e, ph in p["modes"]))
            return p["H"] * np.clip(1 - (r / Rt) ** 2, 0, None)
        raise ValueError(f"{self.kind} is not a heightfield pile")


def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return x, w


def _mean_ground_rect(g: Ground, c: tuple[float, float], w: float, l: float, yaw: float) -> float:
    """∫ ground_z over a rotated w×l rectangle (m³), Gauss–Legendre 48×48."""
    x, wt = _gauss_legendre(48)
    U, V = np.meshgrid(x * w / 2, x * l / 2, indexing="ij")
    W = np.outer(wt, wt) * (w / 2) * (l / 2)
    cs, sn = math.cos(yaw), math.sin(yaw)
    X = c[0] + cs * U - sn * V
    Y = c[1] + sn * U + cs * V
    return float(np.sum(W * g.z(X, Y)))


def _int_ground_disc(g: Ground, c: tuple[float, float], r: float) -> float:
    """∫ ground_z over a disc (m³): Gauss–Legendre in radius, trapezoid (spectral) in angle."""
    x, wt = _gauss_legendre(48)
    rr = (x + 1) * r / 2
    wr = wt * r / 2 * rr
    th = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    Rg, Tg = np.meshgrid(rr, th, indexing="ij")
    W = wr[:, None] * (2 * np.pi / 256)
    return float(np.sum(W * g.z(c[0] + Rg * np.cos(Tg), c[1] + Rg * np.sin(Tg))))


def make_pile(rng: np.random.Generator, pid: int, kind: str, c: tuple[float, float], ground: Ground,
              scale: float = 1.0) -> Pile:
    """A pile of ``kind`` at ``c`` with random size (× ``scale``) and its exact volume."""
    s = scale
    if kind == "cone":
        R, H = rng.uniform(1.6, 2.6) * s, rng.uniform(0.9, 1.6) * s
        p = {"R": R, "H": H}
        return Pile(pid, kind, c, R, p, math.pi * R * R * H / 3, math.pi * R * R, H)
    if kind == "spread":
        R, H = rng.uniform(3.5, 4.5) * s, rng.uniform(0.4, 0.7) * s
        p = {"R": R, "H": H}
        return Pile(pid, kind, c, R, p, math.pi * R * R * H / 3, math.pi * R * R, H)
    if kind == "frustum":
        R, H = rng.uniform(1.6, 2.4) * s, rng.uniform(0.6, 1.1) * s
        rt = R * rng.uniform(0.35, 0.55)
        p = {"R": R, "r_top": rt, "H": H}
        return Pile(pid, kind, c, R, p, math.pi * H / 3 * (R * R + R * rt + rt * rt), math.pi * R * R, H)
    if kind == "gaussian":
        R, A = rng.uniform(1.8, 2.6) * s, rng.uniform(0.8, 1.4) * s
        sg = R / 2.2
        eR = math.exp(-R * R / (2 * sg * sg))
        vol = A / (1 - eR) * (2 * math.pi * sg * sg * (1 - eR) - math.pi * R * R * eR)
        p = {"A": A, "sigma": sg, "R": R}
        return Pile(pid, kind, c, R, p, vol, math.pi * R * R, A)
    if kind == "irregular":
        R0, H = rng.uniform(1.6, 2.3) * s, rng.uniform(0.8, 1.3) * s
        modes = [(k, float(rng.uniform(0.04, 0.12)), float(rng.uniform(0, 2 * np.pi))) for k in (2, 3, 5)]
        e2 = sum(e * e for _, e, _ in modes)
        # ∫∫ H (1 - (r/R(θ))²) r dr dθ = H/4 ∫ R(θ)² dθ = H/4 · R0² (2π + π Σ e²)
        vol = H / 4 * R0 * R0 * (2 * math.pi + math.pi * e2)
        fp = 0.5 * R0 * R0 * (2 * math.pi + math.pi * e2)
        rmax = R0 * (1 + sum(e for _, e, _ in modes))
        return Pile(pid, kind, c, rmax, {"R0": R0, "H": H, "modes": modes}, vol, fp, H)
    if kind == "box":
        w, l, H = rng.uniform(1.2, 2.0) * s, rng.uniform(0.8, 1.4) * s, rng.uniform(0.6, 1.0) * s
        yaw = float(rng.uniform(0, np.pi))
        z_top = float(ground.z(c[0], c[1])) + H
        vol = z_top * w * l - _mean_ground_rect(ground, c, w, l, yaw)
        return Pile(pid, kind, c, math.hypot(w, l) / 2, {"w": w, "l": l, "H": H, "yaw": yaw, "z_top": z_top},
                    vol, w * l, H)
    if kind == "cylinder":
        r, H = rng.uniform(0.6, 0.8) * s, rng.uniform(1.0, 1.4) * s
        z_top = float(ground.z(c[0], c[1])) + H
        vol = z_top * math.pi * r * r - _int_ground_disc(ground, c, r)
        return Pile(pid, kind, c, r, {"r": r, "H": H, "z_top": z_top}, vol, math.pi * r * r, H)
    raise InputError(f"unknown pile kind {kind!r} (one of {', '.join(KINDS + EXTRA_KINDS)})")


@dataclass(frozen=True)
class ScanScene:
    """A synthetic site: ground, piles, extent (x0, y0, x1, y1) of the piled area in metres."""

    ground: Ground
    piles: tuple[Pile, ...]
    extent_m: tuple[float, float, float, float]
    dark_spots: tuple[tuple[float, float, float], ...]  # (x, y, radius) where depth drops out


def make_scene(seed: int, site_m: tuple[float, float] = (20.0, 14.0), kinds: tuple[str, ...] = KINDS,
               gap_m: float = 1.2, scale: float = 1.0) -> ScanScene:
    """Random ground and one pile of each of ``kinds`` on a ``site_m`` area, ≥ ``gap_m`` apart."""
    rng = np.random.default_rng(seed)
    waves = []
    for _ in range(3):
        lam = rng.uniform(18, 40)  # long-wave undulation: smooth at the scale of a pile
        th = rng.uniform(0, np.pi)
        k = 2 * np.pi / lam
        waves.append((float(rng.uniform(0.04, 0.10)), float(k * math.cos(th)), float(k * math.sin(th)),
                      float(rng.uniform(0, 2 * np.pi))))
    ground = Ground(float(rng.uniform(-0.03, 0.03)), float(rng.uniform(-0.03, 0.03)), tuple(waves))
    W, Hh = site_m
    for _restart in range(50):
        piles: list[Pile] = []
        for i, kind in enumerate(kinds):
            for _attempt in range(300):
                c = (float(rng.uniform(0, W)), float(rng.uniform(0, Hh)))
                p = make_pile(rng, i, kind, c, ground, scale)
                inside = p.radius_m <= c[0] <= W - p.radius_m and p.radius_m <= c[1] <= Hh - p.radius_m
                if inside and all(math.hypot(c[0] - q.center_m[0], c[1] - q.center_m[1])
                                  > p.radius_m + q.radius_m + gap_m for q in piles):
                    piles.append(p)
                    break
            else:
                break
        if len(piles) == len(kinds):
            break
    else:
        raise InputError(f"could not place {len(kinds)} piles ({', '.join(kinds)}) on a {W}×{Hh} m site; "
                         "make the site larger")
    spots = tuple((float(rng.uniform(0, W)), float(rng.uniform(0, Hh)), float(rng.uniform(0.3, 0.6)))
                  for _ in range(max(2, int(W * Hh / 40))))
    return ScanScene(ground, tuple(piles), (0.0, 0.0, float(W), float(Hh)), spots)


def _grid_mesh(xs: np.ndarray, ys: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A heightfield on a regular grid → (V (n,3) float32, F (m,3) uint32)."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1).astype(np.float32)
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny, dtype=np.uint32).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


def build_raycasting_scene(scene: ScanScene, margin_m: float = 9.0, ground_res_m: float = 0.2,
                           pile_res_m: float = 0.02):
    """Open3D RaycastingScene of the ground (coarse heightfield), heightfield piles (fine patches
    on top of it), boxes and cylinders (closed meshes sunk into the ground)."""
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    x0, y0, x1, y1 = scene.extent_m
    xs = np.arange(x0 - margin_m, x1 + margin_m + 1e-9, ground_res_m)
    ys = np.arange(y0 - margin_m, y1 + margin_m + 1e-9, ground_res_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V, F = _grid_mesh(xs, ys, scene.ground.z(X, Y))
    rs.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
    for p in scene.piles:
        cx, cy = p.center_m
        if p.kind in ("cone", "spread", "frustum", "gaussian", "irregular"):
            n = int(math.ceil(2 * (p.radius_m + 0.1) / pile_res_m)) + 1
            xs = cx - p.radius_m - 0.1 + pile_res_m * np.arange(n)
            ys = cy - p.radius_m - 0.1 + pile_res_m * np.arange(n)
            X, Y = np.meshgrid(xs, ys, indexing="ij")
            h = p.height(X, Y)
            Z = scene.ground.z(X, Y) + np.where(h > 0, h, -0.01)
            V, F = _grid_mesh(xs, ys, Z)
        elif p.kind == "box":
            w, l, yaw = p.params["w"], p.params["l"], p.params["yaw"]
            z_bot = p.params["z_top"] - p.params["H"] - 0.3
            m = o3d.geometry.TriangleMesh.create_box(w, l, p.params["z_top"] - z_bot)
            m.translate((-w / 2, -l / 2, z_bot))
            m.rotate(Rotation.from_euler("z", yaw).as_matrix(), center=(0, 0, 0))
            m.translate((cx, cy, 0))
            V, F = np.asarray(m.vertices, np.float32), np.asarray(m.triangles, np.uint32)
        else:  # cylinder: polygon radius chosen so the polygon's area is exactly π r²
            n = 128
            r = p.params["r"] * math.sqrt(2 * math.pi / (n * math.sin(2 * math.pi / n)))
            z_bot = p.params["z_top"] - p.params["H"] - 0.3
            hgt = p.params["z_top"] - z_bot
            m = o3d.geometry.TriangleMesh.create_cylinder(r, hgt, resolution=n, split=1)
            m.translate((cx, cy, z_bot + hgt / 2))
            V, F = np.asarray(m.vertices, np.float32), np.asarray(m.triangles, np.uint32)
        rs.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
    return rs


@dataclass(frozen=True)
class Trajectory:
    """Smooth drone trajectory; ``world_from_cam(t)`` (N,4,4), velocity/acceleration in world m/s, m/s²."""

    pos: CubicSpline
    t0: float
    t1: float
    yaw: float
    tilt: float
    wobble: tuple[tuple[float, float, float], ...]  # (amp rad, freq Hz, phase) for roll, pitch, yaw

    def rotation(self, t: np.ndarray) -> Rotation:
        t = np.atleast_1d(t)
        heading = np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])
        z = math.cos(self.tilt) * np.array([0, 0, -1.0]) + math.sin(self.tilt) * heading
        y = -(heading - np.dot(heading, z) * z)
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        base = Rotation.from_matrix(np.stack([x, y, z], 1))
        ang = np.stack([a * np.sin(2 * np.pi * f * t + ph) for a, f, ph in self.wobble], 1)
        return base * Rotation.from_rotvec(ang)

    def world_from_cam(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(t)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = self.rotation(t).as_matrix()
        T[:, :3, 3] = self.pos(t)
        return T


def make_trajectory(scene: ScanScene, rng: np.random.Generator, speed_m_s: float, altitude_m: float,
                    footprint_m: float) -> Trajectory:
    """A lawnmower path over the site at ``altitude_m`` above z = 0, lines ``0.45·footprint_m``
    apart, flown at about ``speed_m_s`` (its duration follows from the path length)."""
    x0, y0, x1, y1 = scene.extent_m
    spacing = max(0.45 * footprint_m, 0.5)
    nlines = max(2, int(math.ceil((y1 - y0) / spacing)) + 1)
    ys = np.linspace(y0, y1, nlines)
    pts = []
    for i, y in enumerate(ys):
        xa, xb = (x0 - 1.0, x1 + 1.0) if i % 2 == 0 else (x1 + 1.0, x0 - 1.0)
        pts += [(xa, y), (xb, y)]
    pts = np.array(pts)
    pts = np.column_stack([pts, altitude_m + 0.2 * np.sin(np.arange(len(pts)))])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    duration_s = float(seg.sum() / speed_m_s)
    knots = np.concatenate([[0], np.cumsum(seg)]) / seg.sum() * duration_s
    pos = CubicSpline(knots, pts, bc_type="clamped")
    wob = tuple((float(rng.uniform(0.01, 0.03)), float(rng.uniform(0.1, 0.4)), float(rng.uniform(0, 6.28)))
                for _ in range(3))
    return Trajectory(pos, 0.0, duration_s, yaw=float(rng.uniform(-0.3, 0.3)) + math.pi / 2,
                      tilt=math.radians(18), wobble=wob)


def camera_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions K⁻¹ [u, v, 1] through integer pixel centres (z = 1)."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)


def render_depth(rs, rays_cam: np.ndarray, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one frame: (H, W) true depth z in metres (inf where nothing is hit) and hit xy (H, W, 2)."""
    import open3d as o3d

    R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
    d = rays_cam.reshape(-1, 3) @ R.T
    rays = np.concatenate([np.broadcast_to(t, d.shape), d], 1).astype(np.float32)
    hit = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
    z = hit.reshape(rays_cam.shape[:2])
    xy = (t[:2] + d[:, :2] * np.where(np.isfinite(hit), hit, 0)[:, None]).reshape(*rays_cam.shape[:2], 2)
    return z, xy


def depth_error_model(z: np.ndarray, xy: np.ndarray, scene: ScanScene, rng: np.random.Generator,
                      max_range_m: float = 7.0) -> np.ndarray:
    """D435-like measured depth in metres (0 = hole) from true depth ``z`` (H, W)."""
    import cv2

    valid = np.isfinite(z) & (z > 0.3) & (z < max_range_m)
    zf = np.where(valid, z, 0.0).astype(np.float32)
    sigma = 0.005 * zf ** 2
    white = rng.standard_normal(z.shape).astype(np.float32)
    corr = cv2.GaussianBlur(rng.standard_normal(z.shape).astype(np.float32), (0, 0), 2.0)
    corr /= max(float(corr.std()), 1e-6)
    out = zf + sigma * (0.6 * white + 0.8 * corr)
    # holes at depth edges (the stereo matcher loses the occluded side)
    k = np.ones((3, 3), np.uint8)
    zz = np.where(valid, zf, 0).astype(np.float32)
    grad = cv2.dilate(zz, k) - cv2.erode(np.where(valid, zf, 1e3).astype(np.float32), k)
    edge = grad > 0.06 * zf + 0.08
    edge = cv2.dilate(edge.astype(np.uint8), k).astype(bool) & (rng.random(z.shape) < 0.8)
    # holes on dark surfaces
    dark = np.zeros(z.shape, bool)
    for sx, sy, r in scene.dark_spots:
        dark |= np.hypot(xy[..., 0] - sx, xy[..., 1] - sy) < r
    dark &= rng.random(z.shape) < 0.85
    drop = rng.random(z.shape) < 0.01
    return np.where(valid & ~edge & ~dark & ~drop, out, 0.0)


@dataclass(frozen=True)
class SynthScanConfig:
    """Settings of :func:`synth_scan`."""

    frames: int = 300
    width: int = 848
    height: int = 480
    site_m: tuple[float, float] = (20.0, 14.0)
    altitude_m: float = 4.5
    speed_m_s: float = 3.0
    kinds: tuple[str, ...] = KINDS
    pile_scale: float = 1.0
    pile_res_m: float = 0.02


def synth_scan(out: Path, seed: int, config: SynthScanConfig = SynthScanConfig()) -> dict:
    """Write a synthetic scan folder to ``out`` (atomically: built in a temp folder, then renamed).

    Returns the truth dict (also written as ``truth.json``).
    """
    out = Path(out)
    if out.name in ("", ".", ".."):     # name the folder itself
        out = out.resolve()
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"--seed: a whole number of 0 or more, got {seed}")
    if config.frames < 2 or config.width < 16 or config.height < 16:
        raise InputError(f"synth scan: need ≥ 2 frames and ≥ 16×16 pixels, got {config.frames} at "
                         f"{config.width}×{config.height}")
    if config.frames > MAX_FRAMES:
        raise InputError(f"--frames: at most {MAX_FRAMES} frames, got {config.frames}")
    if config.width > MAX_SIDE_PX or config.height > MAX_SIDE_PX:
        raise InputError(f"--size: at most {MAX_SIDE_PX}x{MAX_SIDE_PX} pixels, got {config.width}x{config.height}")
    if not all(np.isfinite(v) and 0 < v <= MAX_SITE_M for v in config.site_m):
        raise InputError(f"--site: sides above 0 and at most {MAX_SITE_M:g} m, got {config.site_m[0]:g}x{config.site_m[1]:g}")
    _check_out(out)
    with sigterm_raises(), folder_lock(out):
        return _synth_scan(out, seed, config)


def _check_out(out: Path) -> None:
    """The folder is new or empty (a file browser's litter aside): a scan never replaces one."""
    if out.exists() and (not out.is_dir() or any(not is_os_litter(e.name) for e in out.iterdir())):
        raise InputError(f"{out}: output folder exists and is not empty")


def _synth_scan(out: Path, seed: int, config: SynthScanConfig) -> dict:
    rng = np.random.default_rng(seed + 1000)
    scene = make_scene(seed, config.site_m, config.kinds, scale=config.pile_scale)
    # D435 depth: 87° × 58° field of view
    fx = config.width / 2 / math.tan(math.radians(87 / 2))
    fy = config.height / 2 / math.tan(math.radians(58 / 2))
    intr = Intrinsics(config.width, config.height, fx, fy, (config.width - 1) / 2, (config.height - 1) / 2, 0.001)
    traj = make_trajectory(scene, rng, config.speed_m_s, config.altitude_m,
                           footprint_m=2 * config.altitude_m * math.tan(math.radians(58 / 2)))
    duration = traj.t1
    rs = build_raycasting_scene(scene, pile_res_m=config.pile_res_m)
    rays = camera_rays(intr)

    tmp = work_dir(out)
    try:
        (tmp / "depth").mkdir()
        times = np.linspace(0.0, duration, config.frames)
        poses = traj.world_from_cam(times)
        for t, T in tqdm(list(zip(times, poses)), desc="render depth", unit="frame", disable=None):
            z, xy = render_depth(rs, rays, T)
            zm = depth_error_model(z, xy, scene, rng)
            write_depth_png(tmp / "depth" / f"{t:013.6f}.png", np.round(zm / intr.depth_scale))
        write_json_atomic(tmp / "intrinsics.json", intr.to_json())
        write_tum_poses(tmp / "poses.txt", times, poses)
        calib = _write_raw_sensors(tmp, traj, duration, rng)
        truth = {
            "seed": seed,
            "world": "local ENU metres, z up; poses camera-to-world, OpenCV camera axes",
            "piles": [{"id": p.id, "kind": p.kind, "center_m": list(p.center_m), "radius_m": p.radius_m,
                       "volume_m3": p.volume_m3, "footprint_m2": p.footprint_m2, "height_m": p.height_m,
                       "params": p.params} for p in scene.piles],
            "ground": {"sx": scene.ground.sx, "sy": scene.ground.sy, "waves": scene.ground.waves},
            "extent_m": list(scene.extent_m),
            "dark_spots": [list(s) for s in scene.dark_spots],
            "config": {**asdict(config)},
            **calib,
        }
        write_json_atomic(tmp / "truth.json", truth)
        _check_out(out)         # again: files put there while this ran
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote %d frames to %s", config.frames, out)
    return truth


def _write_raw_sensors(folder: Path, traj: Trajectory, duration: float, rng: np.random.Generator) -> dict:
    """imu.csv (200 Hz, depth-camera axes), gnss.csv (5 Hz), tracking.csv (30 Hz); returns truth."""
    # IMU: specific force f = Rᵀ (a − g) and body rate ω, from the analytic trajectory
    t = np.arange(0.0, duration, 1 / 200)
    dt = 1e-3
    R = traj.rotation(t)
    R2 = traj.rotation(t + dt)
    omega = (R.inv() * R2).as_rotvec() / dt  # body-frame angular velocity, rad/s
    acc_w = traj.pos(t, 2)
    f = R.inv().apply(acc_w - GRAVITY)
    ba = rng.normal(0, 0.05, 3)
    bg = rng.normal(0, 0.002, 3)
    imu = np.column_stack([t, f + ba + rng.normal(0, 0.04, f.shape), omega + bg + rng.normal(0, 0.002, omega.shape)])
    write_csv_table(folder / "imu.csv", IMU_COLUMNS, imu, fmt="%.7f")
    # GNSS: local ENU metres, 1.5 m noise
    tg = np.arange(0.0, duration, 1 / 5)
    gnss = np.column_stack([tg, traj.pos(tg) + rng.normal(0, 1.5, (len(tg), 3))])
    write_csv_table(folder / "gnss.csv", GNSS_COLUMNS, gnss)
    # tracking camera: mounted rotated; its odometry frame starts at the world frame and drifts:
    # velocity scaled by 1.006 and slowly yawing (0.3°/min), integrated to a position.
    R_cam_from_trk = Rotation.from_euler("xyz", [rng.uniform(-3, 3), 180 + rng.uniform(-3, 3), rng.uniform(85, 95)],
                                         degrees=True)
    tt = np.arange(0.0, duration, 1 / 30)
    v_true = traj.pos(tt, 1)
    drift = Rotation.from_euler("z", (np.radians(0.3 / 60) * tt)[:, None])
    v_meas = 1.006 * drift.apply(v_true) + rng.normal(0, 0.02, v_true.shape)
    p = traj.pos(tt[:1]) + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (v_meas[1:] + v_meas[:-1]) / 30, 0)])
    Rt = drift * traj.rotation(tt) * R_cam_from_trk  # world(odometry)_from_trk
    acc_trk = (traj.rotation(tt) * R_cam_from_trk).inv().apply(traj.pos(tt, 2) - GRAVITY)
    acc_trk += rng.normal(0, 0.04, acc_trk.shape)
    track = np.column_stack([tt, p, Rt.as_quat(), v_meas, acc_trk])
    write_csv_table(folder / "tracking.csv", TRACKING_COLUMNS, track, fmt="%.7f")
    return {"R_cam_from_trk": R_cam_from_trk.as_matrix().tolist(), "imu_bias_acc": ba.tolist(),
            "imu_bias_gyro": bg.tolist()}
