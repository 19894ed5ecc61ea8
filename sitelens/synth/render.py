"""Ray-cast rendering of the synthetic facade through a pinhole camera (Open3D RaycastingScene).

Frames of reference: the facade frame F of :mod:`sitelens.synth.facade_geometry` (metres, z out
of the main plane); camera axes are OpenCV's (x right, y down, z forward) and pixel centres sit
at integer pixel coordinates, so the ray of pixel (u, v) is ``K⁻¹ [u, v, 1]`` — exactly the
convention in which the scene's truth (poses, homographies, marker corners) is given.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from sitelens.geo.camera import Intrinsics

from sitelens.synth import facade_geometry as fg
from sitelens.synth.texture_atlas import FacadeTextures, remap_points, sample

SUN_F = np.array([-0.35, 0.62, 0.70]) / np.linalg.norm([-0.35, 0.62, 0.70])
PAPER_WHITE = 228.0
PAPER_BLACK = 26.0
MAIN_PLANE_TOL_M = 1e-3


@dataclass(frozen=True)
class PinholeCamera(Intrinsics):
    """Pinhole intrinsics in pixels (OpenCV convention: pixel centres at integers), with the rays
    the renderer casts."""

    def rays_cam(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unnormalised ray directions (N, 3), camera frame, through pixels ``(u, v)``."""
        return np.column_stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)])


@dataclass(frozen=True)
class Pose:
    """Camera pose in the facade frame: ``x_cam = R_cam_from_F (p_F − C_F)``."""

    R_cam_from_F: np.ndarray   # (3, 3)
    C_F: np.ndarray            # (3,) camera centre, metres

    def project(self, cam: PinholeCamera, p_F: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depth (N,) of points ``p_F`` (N, 3); ``w = 0`` rows are directions."""
        p = np.asarray(p_F, float).reshape(-1, 3)
        if w is None:
            x = rotate(p - self.C_F, self.R_cam_from_F)
        else:
            x = rotate(p - self.C_F * w[:, None], self.R_cam_from_F)
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.column_stack([cam.fx * x[:, 0] / z + cam.cx, cam.fy * x[:, 1] / z + cam.cy])
        return uv, z

    def H_frame_from_drawing(self, cam: PinholeCamera) -> np.ndarray:
        """(3, 3) homography of the main plane z = 0: drawing metres → frame pixels."""
        t = -self.R_cam_from_F @ self.C_F
        return cam.K @ np.column_stack([self.R_cam_from_F[:, 0], self.R_cam_from_F[:, 1], t])


@dataclass(frozen=True)
class Hits:
    """First hits of N rays. ``material`` is −1 for sky; ``point`` is NaN there."""

    t: np.ndarray          # (N,) ray parameter (rays not normalised), inf for sky
    material: np.ndarray   # (N,) int
    normal: np.ndarray     # (N, 3) facing the ray origin
    point: np.ndarray      # (N, 3) facade frame


class FacadeWorld:
    """The static scene plus the moving crane, ray-cast together (one Open3D scene per instant)."""

    def __init__(self, layout: fg.FacadeLayout, textures: FacadeTextures) -> None:
        self.layout = layout
        self.textures = textures
        self._static = fg.build_static_mesh(layout).arrays()
        self._key: float | None = None
        self._scene = None
        self._materials = None
        self._marker_bits = _marker_bits(layout)

    def _at(self, t_frac: float):
        if self._key != t_frac:
            sv, st, sm = self._static
            dv, dt, dm = fg.build_dynamic_mesh(t_frac).arrays()
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.concatenate([sv, dv])),
                                o3d.core.Tensor(np.concatenate([st, dt + np.uint32(len(sv))])))
            self._scene, self._materials, self._key = scene, np.concatenate([sm, dm]), t_frac
        return self._scene, self._materials

    def cast(self, origins: np.ndarray, dirs: np.ndarray, t_frac: float) -> Hits:
        """First hits of rays ``origins + t·dirs`` (both (N, 3), facade frame) at flight fraction ``t_frac``."""
        scene, materials = self._at(t_frac)
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        r = scene.cast_rays(o3d.core.Tensor(rays))
        t = r["t_hit"].numpy()
        prim = r["primitive_ids"].numpy()
        hit = np.isfinite(t)
        mat = np.full(len(t), -1, np.int32)
        mat[hit] = materials[prim[hit]]
        n = r["primitive_normals"].numpy()
        flip = (n[:, 0] * dirs[:, 0] + n[:, 1] * dirs[:, 1] + n[:, 2] * dirs[:, 2]) > 0
        n[flip] *= -1
        point = rays[:, :3] + t[:, None] * rays[:, 3:]
        point[~hit] = np.nan
        return Hits(t=t, material=mat, normal=n, point=point)

    def shade(self, hits: Hits, dirs: np.ndarray, footprint_m: np.ndarray, shadowed: np.ndarray | None) -> np.ndarray:
        """Colour (N, 3) float32 BGR in [0, 255+] of each hit; sky where there is none."""
        tx = self.textures
        out = np.zeros((len(hits.t), 3), np.float32)
        p, m, nrm = hits.point, hits.material, hits.normal
        groups: dict[int, np.ndarray] = {}
        order = np.argsort(m, kind="stable")
        ms = m[order]
        bounds = np.flatnonzero(np.diff(ms)) + 1
        for chunk in np.split(order, bounds):
            if len(chunk):
                groups[int(m[chunk[0]])] = chunk
        for mat, idx in groups.items():
            q, fp = p[idx], footprint_m[idx]
            if mat < 0:
                out[idx] = self._sky(dirs[idx])
                continue
            if mat == fg.WALL:
                col = sample(tx.wall, q[:, 0], q[:, 1], fp)
                self._paint_markers(q, col)
            elif mat == fg.GLASS:
                col = sample(tx.glass, q[:, 0], q[:, 1], fp)
                self._paint_window_frames(q, col)
            elif mat == fg.DOOR:
                col = sample(tx.door, q[:, 0], q[:, 1], fp)
            elif mat == fg.GROUND:
                col = sample(tx.ground, q[:, 0], q[:, 2], fp)
            elif mat in (fg.RELIEF, fg.REVEAL, fg.ROOF):
                col = _triplanar(tx.relief, q, nrm[idx], fp)
                if mat == fg.ROOF:
                    col *= 0.42
            elif mat == fg.NEIGHBOUR_L:
                col = _triplanar(tx.neighbour_l, q, nrm[idx], fp)
            elif mat == fg.NEIGHBOUR_R:
                col = _triplanar(tx.neighbour_r, q, nrm[idx], fp)
            elif mat == fg.LOAD:
                col = _triplanar(tx.load, q, nrm[idx], fp)
            elif mat == fg.METAL:
                col = np.tile(np.float32([58, 60, 62]), (len(idx), 1))
            elif mat == fg.SCAFFOLD:
                col = np.tile(np.float32([170, 172, 168]), (len(idx), 1))
            elif mat == fg.CRANE:
                col = np.tile(np.float32([30, 185, 235]), (len(idx), 1))
            else:  # pragma: no cover - every material is listed above
                raise AssertionError(f"material {mat}")
            nn = nrm[idx]
            lam = np.clip(nn[:, 0] * SUN_F[0] + nn[:, 1] * SUN_F[1] + nn[:, 2] * SUN_F[2], 0.0, 1.0)
            if shadowed is not None:
                lam = np.where(shadowed[idx], 0.0, lam)
            out[idx] = col * (0.50 + 0.62 * lam)[:, None].astype(np.float32)
        return out

    def _sky(self, d: np.ndarray) -> np.ndarray:
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        elev = np.arcsin(np.clip(dn[:, 1], -1, 1))
        az = np.arctan2(dn[:, 0], dn[:, 2])
        k = np.clip(elev / (np.pi / 2), 0, 1)[:, None]
        horizon = np.float32([232, 214, 196])
        zenith = np.float32([205, 140, 70])
        grad = (1 - k) * horizon + k * zenith
        sky = self.textures.sky
        h, w = sky.shape[:2]
        u = np.mod(az / (np.pi / 3) * w, w)                       # one photo per 60° of azimuth
        v = np.clip((1.0 - elev / np.radians(35.0)) * (h - 1), 0, h - 1)
        photo = remap_points(sky, u, v)
        blend = np.clip(1.0 - elev / np.radians(40.0), 0, 1)[:, None] * 0.8
        return (blend * photo + (1 - blend) * grad).astype(np.float32)

    def _paint_markers(self, q: np.ndarray, col: np.ndarray) -> None:
        x, y = q[:, 0], q[:, 1]
        for c in self.layout.clusters:
            r = c.grow(fg.MARKER_SIZE_M / 2 + fg.MARKER_BORDER_M + 0.01)
            sel = np.flatnonzero((x >= r.x0) & (x <= r.x1) & (y >= r.y0) & (y <= r.y1))
            if len(sel) == 0:
                continue
            xs, ys = x[sel], y[sel]
            for mk in self.layout.markers:
                s = mk.sheet
                if not (s.x0 < r.x1 and s.x1 > r.x0 and s.y0 < r.y1 and s.y1 > r.y0):
                    continue
                inside = (xs >= s.x0) & (xs < s.x1) & (ys >= s.y0) & (ys < s.y1)
                if not inside.any():
                    continue
                ii = sel[inside]
                col[ii] = PAPER_WHITE
                cell = mk.size / 6.0
                cx = np.floor((xs[inside] - mk.x0) / cell).astype(int)
                cy = np.floor((mk.y0 + mk.size - ys[inside]) / cell).astype(int)
                ok = (cx >= 0) & (cx < 6) & (cy >= 0) & (cy < 6)
                bits = self._marker_bits[mk.id]
                val = np.where(bits[np.clip(cy, 0, 5), np.clip(cx, 0, 5)] > 0, PAPER_WHITE, PAPER_BLACK)
                col[ii[ok]] = val[ok][:, None]

    def _paint_window_frames(self, q: np.ndarray, col: np.ndarray) -> None:
        x, y = q[:, 0], q[:, 1]
        fw = 0.07
        for r in self.layout.windows:
            sel = np.flatnonzero((x >= r.x0 - 1e-3) & (x <= r.x1 + 1e-3) & (y >= r.y0 - 1e-3) & (y <= r.y1 + 1e-3))
            if len(sel) == 0:
                continue
            xs, ys = x[sel], y[sel]
            xm = 0.5 * (r.x0 + r.x1)
            ym = r.y0 + 0.68 * (r.y1 - r.y0)
            frame = ((xs - r.x0 < fw) | (r.x1 - xs < fw) | (ys - r.y0 < fw) | (r.y1 - ys < fw)
                     | (np.abs(xs - xm) < fw / 2) | (np.abs(ys - ym) < fw / 2))
            col[sel[frame]] = np.float32([222, 226, 228])


def _marker_bits(layout: fg.FacadeLayout) -> dict[int, np.ndarray]:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    return {m.id: cv2.aruco.generateImageMarker(d, m.id, 6, borderBits=1) for m in layout.markers}


def _triplanar(tex, q: np.ndarray, nrm: np.ndarray, fp: np.ndarray) -> np.ndarray:
    a = np.abs(nrm)
    out = np.empty((len(q), 3), np.float32)
    kz = (a[:, 2] >= a[:, 0]) & (a[:, 2] >= a[:, 1])
    kx = ~kz & (a[:, 0] >= a[:, 1])
    ky = ~kz & ~kx
    for k, (i, j) in ((kz, (0, 1)), (kx, (2, 1)), (ky, (0, 2))):
        if k.any():
            out[k] = sample(tex, q[k, i], q[k, j], fp[k])
    return out


def render_sharp(world: FacadeWorld, cam: PinholeCamera, pose: Pose, t_frac: float, *,
                 supersample: int = 3, shadows: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render one instant: ``(image (H, W, 3) float32 BGR, points (H, W, 3) F-frame, NaN for sky)``.

    Adaptive anti-aliasing: one ray through each pixel centre first; every pixel next to a
    change of surface, depth, normal, shadow or a strong colour edge (marker cells, window
    frames) — both pixels of the pair — is then re-rendered as the mean of ``supersample²`` rays on a regular sub-pixel grid
    (a box filter over [u−½, u+½] × [v−½, v+½]), so edges and marker corners are area-sampled.
    ``points`` are the hits of the centre rays; sun shadows are cast once per pixel.
    """
    H, W, s = cam.height, cam.width, supersample
    R = pose.R_cam_from_F.astype(np.float32)
    C = pose.C_F.astype(np.float32)
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    d0 = _pixel_dirs(cam, uu, vv, R)
    h0 = world.cast(np.broadcast_to(C, d0.shape), d0, t_frac)
    shadowed = np.zeros(H * W, bool)
    if shadows:
        hit = np.flatnonzero(np.isfinite(h0.t))
        if len(hit):
            o2 = h0.point[hit] + h0.normal[hit] * np.float32(2e-3)
            h2 = world.cast(o2, np.broadcast_to(SUN_F.astype(np.float32), o2.shape), t_frac)
            shadowed[hit] = np.isfinite(h2.t)
    col = world.shade(h0, d0, _footprint(h0, d0, cam.fx), shadowed)
    if s > 1:
        idx = np.flatnonzero(_needs_antialiasing(h0, shadowed, col, H, W))
        if len(idx):
            acc = np.zeros((len(idx), 3), np.float32)
            offs = (np.arange(s) + 0.5) / s - 0.5
            for oy in offs:
                for ox in offs:
                    d = _pixel_dirs(cam, uu.ravel()[idx] + np.float32(ox), vv.ravel()[idx] + np.float32(oy), R)
                    hs = world.cast(np.broadcast_to(C, d.shape), d, t_frac)
                    acc += world.shade(hs, d, _footprint(hs, d, cam.fx * s), shadowed[idx])
            col[idx] = acc / (s * s)
    return col.reshape(H, W, 3), h0.point.reshape(H, W, 3)


def _needs_antialiasing(h: Hits, shadowed: np.ndarray, col: np.ndarray, H: int, W: int) -> np.ndarray:
    """(H·W,) bool: both pixels of every neighbouring pair that differ in material, shadow, depth
    (> 1 %), normal or strongly in colour (> 90 grey levels: marker cells, window frames)."""
    mat = h.material.reshape(H, W)
    hit = mat >= 0
    t = np.where(hit.ravel(), h.t, 1e6).reshape(H, W)
    n = h.normal.reshape(H, W, 3)
    sh = shadowed.reshape(H, W)
    c = col.reshape(H, W, 3)
    edge = np.zeros((H, W), bool)
    for sl_a, sl_b in (((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                       ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))):
        both = hit[sl_a] & hit[sl_b]
        e = (mat[sl_a] != mat[sl_b]) | (sh[sl_a] != sh[sl_b])
        e |= both & (np.abs(t[sl_a] - t[sl_b]) > 0.01 * np.minimum(t[sl_a], t[sl_b]))
        e |= both & ((n[sl_a] * n[sl_b]).sum(axis=-1) < 0.995)
        e |= np.abs(c[sl_a] - c[sl_b]).max(axis=-1) > 90.0
        edge[sl_a] |= e
        edge[sl_b] |= e
    return edge.ravel()


def _pixel_dirs(cam: PinholeCamera, u: np.ndarray, v: np.ndarray, R_cam_from_F: np.ndarray) -> np.ndarray:
    """Ray directions (N, 3) float32 in F through pixels ``(u, v)`` (unnormalised, z_cam = 1)."""
    x = ((u.ravel() - np.float32(cam.cx)) / np.float32(cam.fx))[:, None]
    y = ((v.ravel() - np.float32(cam.cy)) / np.float32(cam.fy))[:, None]
    R = R_cam_from_F.astype(np.float32)
    return x * R[0] + y * R[1] + R[2]   # = [x, y, 1] @ R_cam_from_F, without BLAS


def rotate(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``p @ R.T`` for (N, 3) points by broadcasting (BLAS threads crawl on a shared CPU)."""
    R = R.astype(p.dtype, copy=False)
    return p[:, 0:1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2]


def _footprint(hits: Hits, d: np.ndarray, f_px: float) -> np.ndarray:
    """Size (N,) in metres of one sample on the surface it hits, for mip-level selection."""
    dn = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    n = hits.normal
    cosang = np.abs(n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]) / dn
    fp = hits.t * dn / f_px / np.maximum(cosang, 0.2)
    return np.where(np.isfinite(fp), fp, 0.0).astype(np.float32)


def motion_blur(img: np.ndarray, points_F: np.ndarray, cam: PinholeCamera, pose: Pose,
                pose_open: Pose, pose_close: Pose, max_steps: int = 15) -> np.ndarray:
    """Blur ``img`` (rendered at ``pose``, mid-exposure) along each pixel's image motion while the
    shutter is open (``pose_open`` → ``pose_close``): the mean of the sharp image resampled along
    the per-pixel flow. Sky pixels move with the rotation only."""
    H, W = img.shape[:2]
    p = points_F.reshape(-1, 3).copy()
    w = np.ones(len(p))
    sky = ~np.isfinite(p[:, 0])
    if sky.any():
        vv, uu = np.mgrid[0:H, 0:W]
        d = rotate(cam.rays_cam(uu.ravel()[sky].astype(float), vv.ravel()[sky].astype(float)), pose.R_cam_from_F.T)
        p[sky] = d
        w[sky] = 0.0
    a, _ = pose_open.project(cam, p, w)
    b, _ = pose_close.project(cam, p, w)
    flow = (b - a).reshape(H, W, 2)
    flow = np.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0)
    mag = float(np.percentile(np.linalg.norm(flow, axis=2), 99))
    steps = int(min(max_steps, np.ceil(mag)))
    if steps < 2:
        return img
    gy, gx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = np.zeros_like(img)
    for k in range(steps):
        f = (k + 0.5) / steps - 0.5
        out += cv2.remap(img, gx - f * flow[..., 0].astype(np.float32), gy - f * flow[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out / steps


def finish_exposure(img: np.ndarray, rng: np.random.Generator, *, gain: float, read_noise: float = 1.8,
                    shot_noise: float = 0.35, vignette: float = 0.18) -> np.ndarray:
    """Sensor and exposure effects on a rendered image (H, W, 3) float32 → uint8 BGR:
    exposure ``gain``, radial vignetting, Gaussian shot + read noise, clipping."""
    H, W = img.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    lin = img * np.float32(gain) * (1.0 - np.float32(vignette) * r2)[..., None]
    sigma = np.sqrt(read_noise ** 2 + shot_noise ** 2 * np.maximum(lin, 0.0))
    lin = lin + sigma * rng.standard_normal(lin.shape, dtype=np.float32)
    return np.clip(lin + 0.5, 0, 255).astype(np.uint8)
