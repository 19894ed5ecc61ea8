"""Depth frames placed in the world by their poses, ICP between neighbouring frames, fused on a grid.

Frames of reference: camera (OpenCV: x right, y down, z forward) → world by ``world_from_cam``;
ICP corrections ``C_i`` are world-frame rigid transforms applied on the left
(``world_from_cam' = C_i · world_from_cam``).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from tqdm import tqdm

from sitelens.errors import InputError
from sitelens.io.depth import Intrinsics, read_depth_png
from sitelens.volume.grid import GridAccumulator, HeightGrid
from sitelens.volume.scan import Scan

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FusionConfig:
    """``grid_m``: cell size; ``stride``: pixel decimation (None: from the grid size); ``icp``:
    refine neighbouring frames; ``min_normal_z``: points on surfaces steeper than this (walls)
    do not vote for the height of their cell; ``min/max_depth_m``: valid depth range;
    ``ray_power``: points are also weighted by cos(ray angle from vertical)^ray_power, since
    depth noise along an oblique ray moves a point sideways (it fattens the edges of tall
    objects): 4 lowered the mean volume error on the synthetic scans from 2.1 % to 1.6 %."""

    grid_m: float = 0.10
    stride: int | None = None
    frame_step: int = 1
    icp: bool = True
    icp_stride: int = 10
    icp_voxel_m: float = 0.2
    icp_max_dist_m: float = 0.3
    icp_max_correction_m: float = 0.15
    icp_max_correction_deg: float = 1.5
    icp_damping: float = 0.9
    icp_every: int = 3
    min_depth_m: float = 0.2
    max_depth_m: float = 10.0
    min_normal_z: float = 0.5
    weight_power: float = 0.0
    ray_power: float = 4.0


@dataclass(frozen=True)
class Fused:
    """Fusion result: the grid, the corrected poses (N, 4, 4), per-frame ICP statistics, seconds.
    ``frames_empty``: frames with no depth at all; ``frames_out_of_range``: frames whose depth
    all lies outside [min_depth_m, max_depth_m] (skipped)."""

    grid: HeightGrid
    world_from_cam: np.ndarray
    frames_used: int
    frames_empty: int
    icp_accepted: int
    icp_rejected: int
    seconds: dict = field(default_factory=dict)
    frames_out_of_range: int = 0


#: Fusing is refused when less than this share of a scan's valid depth pixels lies in the fused
#: depth range, and warned of below ``WARN_IN_RANGE_FRACTION``: the rest is dropped, and depth in
#: other units than ``depth_scale`` says looks like this (an oblique view past the range may too,
#: hence only a warning in between).
MIN_IN_RANGE_FRACTION = 0.15
WARN_IN_RANGE_FRACTION = 0.5


def auto_stride(intr: Intrinsics, grid_m: float, typical_depth_m: float) -> int:
    """Pixel step giving about two points per grid cell width at ``typical_depth_m``."""
    px_m = typical_depth_m / max(intr.fx, intr.fy)  # ground footprint of one pixel
    return int(max(1, min(16, math.floor(grid_m / (2 * px_m)))))


def _rays(intr: Intrinsics, stride: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(0, intr.width, stride), np.arange(0, intr.height, stride))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)


def backproject(depth_units: np.ndarray, intr: Intrinsics, world_from_cam: np.ndarray | None = None,
                stride: int = 1, min_depth_m: float = 0.0, max_depth_m: float = float("inf")) -> np.ndarray:
    """(H, W) depth units → (N, 3) points in metres (world frame if ``world_from_cam`` is given,
    else camera frame); pixel (u, v) at integer centres, every ``stride``-th pixel, valid range only."""
    z = depth_units[::stride, ::stride].astype(np.float64) * intr.depth_scale
    ok = (z > min_depth_m) & (z < max_depth_m) & (z > 0)
    P = _rays(intr, stride)[ok] * z[ok, None]
    if world_from_cam is not None:
        P = P @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    return P


def _normal_z(P: np.ndarray, valid: np.ndarray, R: np.ndarray, blur: int = 3, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World-up component of surface normals of an organised cloud ``P`` (h, w, 3) camera frame,
    from ``blur``×``blur`` smoothed central differences ``k`` cells apart (1 where it cannot be
    computed), and the smoothed depth (h, w) in metres (noise-free enough to weight by)."""
    vf = valid.astype(np.float32)
    den = np.maximum(cv2.blur(vf, (blur, blur)), 1e-6)
    Ps = np.stack([cv2.blur((P[..., i] * vf).astype(np.float32), (blur, blur)) for i in range(3)], -1) / den[..., None]
    du = np.zeros_like(Ps)
    dv = np.zeros_like(Ps)
    du[:, k:-k] = Ps[:, 2 * k:] - Ps[:, :-2 * k]
    dv[k:-k] = Ps[2 * k:] - Ps[:-2 * k]
    n = np.cross(du, dv) @ R.T.astype(np.float32)
    norm = np.linalg.norm(n, axis=-1)
    nz = np.where(norm > 1e-9, np.abs(n[..., 2]) / np.maximum(norm, 1e-12), 1.0)
    return nz, Ps[..., 2]


def _cloud(points: np.ndarray, voxel: float, normals: bool):
    import open3d as o3d

    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
    if normals:
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=16))
        c.orient_normals_to_align_with_direction((0, 0, 1))
    return c


def icp_correction(src: np.ndarray, target, cfg: FusionConfig) -> np.ndarray | None:
    """Point-to-plane ICP (Open3D legacy, Tukey-robust) of (N, 3) world points onto ``target``
    (an Open3D cloud with normals). Returns the world-frame correction (4, 4), or None when it
    is not trusted: low overlap, no RMS improvement, or larger than the configured limits."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    s = _cloud(src, cfg.icp_voxel_m, normals=False)
    if len(s.points) < 50:
        return None
    before = reg.evaluate_registration(s, target, cfg.icp_max_dist_m, np.eye(4))
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=cfg.icp_max_dist_m / 2))
    res = reg.registration_icp(s, target, cfg.icp_max_dist_m, np.eye(4), est,
                               reg.ICPConvergenceCriteria(max_iteration=20))
    dT = np.asarray(res.transformation)
    ang = math.degrees(math.acos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
    ok = (res.fitness >= 0.6 and res.inlier_rmse < 0.95 * before.inlier_rmse
          and np.linalg.norm(dT[:3, 3]) < cfg.icp_max_correction_m and ang < cfg.icp_max_correction_deg)
    return dT if ok else None


def _damp(C: np.ndarray, lam: float) -> np.ndarray:
    """C^λ for a small rigid transform (rotation vector and translation scaled by λ)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(lam * Rotation.from_matrix(C[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = lam * C[:3, 3]
    return out


def fuse_frames(scan: Scan, cfg: FusionConfig = FusionConfig()) -> Fused:
    """Back-project every ``frame_step``-th frame (decimated by ``stride``), correct neighbours by
    point-to-plane ICP (every ``icp_every``-th frame onto the previous such frame, corrected; a correction is kept only
    when it improves the overlap RMS, and decays by ``icp_damping`` per frame so that the given
    poses anchor the map and ICP cannot drift), and fuse into a HeightGrid of
    weighted mean heights. Weight z^``weight_power`` (default 0: none): 2 weighs each point by the
    ground area its pixel covers (the sampling density falls as 1/z²), −4 would be inverse-variance
    (σ ∝ z²). Both move the height of cells straddling a tall object's edge, towards the farther
    or the nearer surface: on the synthetic scans of seeds 1 and 2 at 0.1 m, the mean absolute
    volume error was 0.81 % with 0, 1.22 % with 2 (boxes and cylinders from +0.1 to −5.7 %) and
    2.63 % with −4 (them up to +8.7 %).

    A frame with no depth in [``min_depth_m``, ``max_depth_m``] is skipped (counted in
    ``frames_out_of_range``, warned). InputError when less than ``MIN_IN_RANGE_FRACTION`` of the
    scan's valid depth pixels is in that range (it names ``depth_scale``: depth in other units
    than declared looks like this; a warning below ``WARN_IN_RANGE_FRACTION``), or when no point
    was accumulated."""
    if scan.world_from_cam is None:
        raise InputError(f"{scan.root}: no poses (give poses.txt or use --fuse)")
    intr = scan.intrinsics
    secs = {"read_s": 0.0, "backproject_s": 0.0, "icp_s": 0.0, "accumulate_s": 0.0}
    idx = list(range(0, scan.frames, max(1, cfg.frame_step)))
    acc = GridAccumulator(cfg.grid_m, label=str(scan.root))
    stride = cfg.stride
    rays = rays_icp = None
    C = np.eye(4)
    target = None
    poses = scan.world_from_cam.copy()
    used = empty = far = acc_ok = acc_bad = 0
    w_sum = tan2_sum = 0.0  # the accumulated points' weights, and their weighted tan² θ
    n_px = n_in = 0  # valid (non-zero) and in-range depth pixels (decimated by stride)
    medians = []     # per-frame median depth, m
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=2)  # PNG decoding releases the GIL: read ahead
    ahead = 6
    futures = {j: pool.submit(read_depth_png, scan.depth_paths[i]) for j, i in enumerate(idx[:ahead])}
    try:
        for j, i in enumerate(tqdm(idx, desc="fuse frames", unit="frame", disable=None)):
            t0 = time.perf_counter()
            if j + ahead < len(idx):
                futures[j + ahead] = pool.submit(read_depth_png, scan.depth_paths[idx[j + ahead]])
            d = futures.pop(j).result()
            if d.shape != (intr.height, intr.width):
                raise InputError(f"{scan.depth_paths[i]}: frame is {d.shape[1]}×{d.shape[0]}, other frames and "
                                 f"intrinsics.json are {intr.width}×{intr.height}")
            t1 = time.perf_counter()
            secs["read_s"] += t1 - t0
            if not np.any(d):
                empty += 1
                continue
            if stride is None:
                med = float(np.median(d[d > 0])) * intr.depth_scale
                stride = auto_stride(intr, cfg.grid_m, min(max(med, cfg.min_depth_m), cfg.max_depth_m))
                logger.info("pixel stride %d for grid %.3f m", stride, cfg.grid_m)
            if rays is None:
                rays = _rays(intr, stride)
                rays_icp = _rays(intr, cfg.icp_stride)
            T = poses[i]
            R, t = T[:3, :3], T[:3, 3]
            z = d[::stride, ::stride].astype(np.float64) * intr.depth_scale
            valid = (z > cfg.min_depth_m) & (z < cfg.max_depth_m)
            has_depth = z > 0
            n_px += int(np.count_nonzero(has_depth))
            n_in += int(np.count_nonzero(valid))
            if has_depth.any():
                medians.append(float(np.median(z[has_depth])))
            if not valid.any():  # every pixel too near or too far: nothing to place or to match
                far += 1
                continue
            P = rays * z[..., None]
            nz, zs = _normal_z(P, valid, R)
            keep = valid & (nz >= cfg.min_normal_z)
            pts = P[keep] @ R.T + t
            # weights from the smoothed depth: a weight that depends on each point's own noise biases the mean
            w = np.maximum(zs[keep], 0.3) ** cfg.weight_power
            dw = rays[keep] @ R.T
            cos2 = np.maximum(dw[:, 2] ** 2 / np.einsum("ij,ij->i", dw, dw), 1e-6)   # ray from vertical
            if cfg.ray_power:
                # steep rays spread depth noise sideways least (edges of tall objects stay sharp)
                w = w * cos2 ** (cfg.ray_power / 2)
            w_sum += float(w.sum())
            tan2_sum += float((w * (1 - cos2) / cos2).sum())
            t2 = time.perf_counter()
            secs["backproject_s"] += t2 - t1
            if cfg.icp:
                zi = d[::cfg.icp_stride, ::cfg.icp_stride].astype(np.float64) * intr.depth_scale
                vi = (zi > cfg.min_depth_m) & (zi < cfg.max_depth_m)
                pi = (rays_icp[vi] * zi[vi, None]) @ R.T + t
                C = _damp(C, cfg.icp_damping)  # corrections decay back to the given poses
                pi = pi @ C[:3, :3].T + C[:3, 3]
                if target is not None and used % max(1, cfg.icp_every) == 0:
                    dT = icp_correction(pi, target, cfg)
                    if dT is not None:
                        C = dT @ C
                        pi = pi @ dT[:3, :3].T + dT[:3, 3]
                        acc_ok += 1
                    else:
                        acc_bad += 1
                if (target is None or used % max(1, cfg.icp_every) == 0) and len(pi) >= 50:
                    target = _cloud(pi, cfg.icp_voxel_m, normals=True)  # too few points: keep the last
                pts = pts @ C[:3, :3].T + C[:3, 3]
                poses[i] = C @ T
            t3 = time.perf_counter()
            secs["icp_s"] += t3 - t2
            acc.add(pts, w)
            used += 1
            secs["accumulate_s"] += time.perf_counter() - t3
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    rng_txt = f"{cfg.min_depth_m:g}–{cfg.max_depth_m:g} m"
    if n_px and n_in < WARN_IN_RANGE_FRACTION * n_px:
        said = (f"{scan.root / 'intrinsics.json'}: field 'depth_scale' = {intr.depth_scale:g} m/unit puts "
                f"{100 * (1 - n_in / n_px):.0f} % of the valid depth pixels outside the fused range "
                f"{rng_txt} (median depth {np.median(medians):.3g} m); is the depth in other units?")
        if n_in < MIN_IN_RANGE_FRACTION * n_px:
            raise InputError(said)
        logger.warning("%s (they are left out)", said)
    if used == 0:
        raise InputError(f"{scan.root / 'depth'}: every depth frame is all zero")
    if far:
        logger.warning("%s: %d of %d depth frames have no depth in the fused range %s and were skipped",
                       scan.root, far, len(idx), rng_txt)
    t4 = time.perf_counter()
    try:
        grid = replace(acc.result(), ray_tan2=tan2_sum / w_sum if w_sum > 0 else None)
    except ValueError:
        raise InputError(f"{scan.root}: no depth point of {used} frames in the fused range {rng_txt} lies on a "
                         f"surface flat enough to measure (depth_scale {intr.depth_scale:g} m/unit)") from None
    secs["accumulate_s"] += time.perf_counter() - t4
    return Fused(grid, poses, used, empty, acc_ok, acc_bad, secs, far)
