"""The ground plane by MLESAC (default) or RANSAC (Open3D ``segment_plane``).

Plane ``[a, b, c, d]`` with ``a x + b y + c z + d = 0``, unit normal (a, b, c) pointing up (c > 0),
world metres.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from sitelens.errors import InputError

logger = logging.getLogger(__name__)

#: The steepest ground plane taken (degrees from horizontal), before and after the refit.
MAX_TILT_DEG = 45.0
#: Below this share of the points within the threshold the "ground" is warned of: the synthetic
#: scans give 0.89, the LiDAR tile of houses and trees (tests/volume, autzen_trim) 0.33, a cloud
#: that is one heap (a cone or mound filling it) 0.12–0.19.
LOW_INLIER_FRACTION = 0.25


@dataclass(frozen=True)
class GroundPlane:
    """``plane``: (4,) as above; ``inliers``: fraction of points within ``threshold_m``;
    ``rms_m``: RMS distance of the inliers; ``method``: "mlesac" or "ransac"."""

    plane: np.ndarray
    inliers: float
    rms_m: float
    threshold_m: float
    method: str

    def height(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Signed distance above the plane, metres."""
        a, b, c, d = self.plane
        return a * x + b * y + c * z + d

    def z_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        a, b, c, d = self.plane
        return -(a * x + b * y + d) / c


def _refine(pts: np.ndarray) -> np.ndarray:
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[2]
    if n[2] < 0:
        n = -n
    return np.array([*n, -n @ c])


def fit_ground_plane(points: np.ndarray, threshold_m: float = 0.15, method: str = "mlesac",
                     iterations: int = 500, max_points: int = 20000, seed: int = 0,
                     label: str | None = None) -> GroundPlane:
    """Fit the dominant near-horizontal plane to (N, 3) points (metres, world, z up).

    MLESAC (Torr & Zisserman 2000): hypotheses from 3 random points, each scored by the negative
    log-likelihood of a Gaussian-inlier (σ = threshold/2) + uniform-outlier mixture whose inlier
    share is re-estimated by EM; planes steeper than ``MAX_TILT_DEG`` are rejected. RANSAC: Open3D
    ``segment_plane``. Both end with a least-squares refit on the inliers, which is checked
    against ``MAX_TILT_DEG`` again (a thin strip's inliers refit to a wall). ``label`` (the scan
    or file measured) begins every error and warning. InputError when no near-horizontal plane
    is found; a warning when under ``LOW_INLIER_FRACTION`` of the points lie on the plane.
    """
    where = f"{label}: ground plane" if label else "ground plane"
    pts = np.asarray(points, float)
    pts = pts[np.all(np.isfinite(pts), 1)]
    if len(pts) < 3:
        raise InputError(f"{where}: need at least 3 points, got {len(pts)}")
    rng = np.random.default_rng(seed)
    sub = pts[rng.choice(len(pts), max_points, replace=False)] if len(pts) > max_points else pts
    if method == "ransac":
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub))
        model, _ = pcd.segment_plane(threshold_m, 3, iterations)
        best = np.asarray(model, float)
        best /= np.linalg.norm(best[:3])
        if best[2] < 0:
            best = -best
    elif method == "mlesac":
        s = threshold_m / 2
        span = float(np.ptp(sub[:, 2])) + 2 * threshold_m
        tri = sub[rng.integers(0, len(sub), (iterations, 3))]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-9
        n = n[ok] / norm[ok, None]
        n *= np.sign(n[:, 2:3] + 1e-12)
        ok2 = n[:, 2] > np.cos(np.radians(MAX_TILT_DEG))
        n, p0 = n[ok2], tri[ok][ok2, 0]
        if len(n) == 0:
            raise InputError(f"{where}: no near-horizontal plane in the points")
        evalp = sub[rng.choice(len(sub), min(len(sub), 4000), replace=False)]
        r = (evalp @ n.T) - np.sum(n * p0, 1)  # (M, K) residuals
        g_in = np.exp(-0.5 * (r / s) ** 2) / (np.sqrt(2 * np.pi) * s)
        g_out = 1.0 / span
        gamma = np.full(len(n), 0.5)
        for _ in range(5):
            pin = gamma * g_in
            z = pin / (pin + (1 - gamma) * g_out)
            gamma = z.mean(0)
        nll = -np.log(gamma * g_in + (1 - gamma) * g_out).sum(0)
        k = int(np.argmin(nll))
        best = np.array([*n[k], -n[k] @ p0[k]])
    else:
        raise InputError(f"{where}: unknown method {method!r} (mlesac or ransac)")
    for _ in range(3):
        dist = np.abs(sub @ best[:3] + best[3])
        inl = sub[dist < threshold_m]
        if len(inl) < 3:
            break
        best = _refine(inl)
    if not abs(best[2]) > np.cos(np.radians(MAX_TILT_DEG)):   # NaN fails this too
        tilt = float(np.degrees(np.arccos(np.clip(abs(best[2]), 0.0, 1.0))))
        raise InputError(f"{where}: no near-horizontal plane in the points (the best fit is {tilt:.0f}° from "
                         f"horizontal, normal {np.round(best[:3], 4).tolist()}; at most {MAX_TILT_DEG:g}° is "
                         "taken for ground)")
    dist = np.abs(pts @ best[:3] + best[3])
    inl = dist < threshold_m
    rms = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("nan")
    if inl.mean() < LOW_INLIER_FRACTION:
        logger.warning("%s: only %.0f %% of the surface lies within %.2f m of the plane: the scan may show "
                       "little flat ground (one heap filling it?), so the ground and the volumes above it are "
                       "uncertain", where, 100 * inl.mean(), threshold_m)
    return GroundPlane(best, float(inl.mean()), rms, threshold_m, method)
