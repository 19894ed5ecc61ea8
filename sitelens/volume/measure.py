"""Per-object measurements on the fused height grid.

``volume_m3``: 2.5D integration of the surface height above a base surface under the object
(a quadratic fitted to the ground in a ring around it, beyond any flank the segmentation
found, as survey tools fit a base to a stockpile's toe), signed, over the object grown by
``margin_m`` and by a cell at least (so thin toes below the segmentation threshold count, the
cell across the toe is not taken for ground, and noise on the ground around it averages out);
holes were filled beforehand by interpolation. ``volume_hull_m3``: the convex hull
(``scipy.spatial.ConvexHull``) of the object's surface points and the base under its footprint
(``hull_volume_m3``), as the seed measured. World metres.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from sitelens.volume.grid import HeightGrid
from sitelens.volume.segment import Segmentation, dilate

logger = logging.getLogger(__name__)

#: Cells finer than this (metres) are not independent samples of the base: depth noise and the
#: ground's own relief are correlated over about as much, so the base's uncertainty is counted
#: over the ring's area in such squares, not over its cells (at a 0.02 m grid that is 25× fewer).
BASE_CORRELATION_M = 0.10

#: Surface slope (rise over run) above which a cell counts as part of a step: piles of loose
#: material stand at under 45°, a smeared wall of a box or cylinder at far over 60°.
STEEP_SLOPE = math.tan(math.radians(60))

#: The 1σ volume error of a step, as a share of (sideways smear of the points, m) × (the step's
#: rise integrated along it, m²). Depth noise along oblique rays smears a tall object's edge
#: sideways, and which way the smeared cells lean (towards the top or the ground) depends on
#: how densely each side was seen. On the synthetic scans of seeds 1 and 2 at 0.10, 0.05 and
#: 0.02 m grids, the boxes' and cylinders' errors were −0.14 to +0.26 of that product (RMS 0.19).
STEP_ERROR_SHARE = 0.2


@dataclass(frozen=True)
class VolumeObject:
    """One measured object. Units in the names; ``centroid_m`` [x, y, z] world frame (volume
    centroid); ``volume_error_m3``: 1σ estimate from cell noise, base-surface uncertainty and
    the grid's edge discretisation and, for a grid fused from depth frames, the smear of steep
    sides by depth noise along oblique rays (``step_error_m3``); ``filled_fraction``: footprint share that was interpolated;
    ``complete``: False if the object touches the edge of the scanned area."""

    id: int
    volume_m3: float
    volume_hull_m3: float
    footprint_m2: float
    height_m: float
    centroid_m: tuple[float, float, float]
    volume_error_m3: float
    filled_fraction: float
    complete: bool
    bbox_m: tuple[float, float, float, float]

    def to_json(self) -> dict:
        return {"id": self.id, "volume_m3": round(self.volume_m3, 4), "volume_hull_m3": round(self.volume_hull_m3, 4),
                "footprint_m2": round(self.footprint_m2, 4), "height_m": round(self.height_m, 4),
                "centroid_m": [round(c, 4) for c in self.centroid_m],
                "volume_error_m3": round(self.volume_error_m3, 4),
                "volume_error_pct": round(100 * self.volume_error_m3 / self.volume_m3, 2) if self.volume_m3 > 0 else None,
                "filled_fraction": round(self.filled_fraction, 4), "complete": self.complete,
                "bbox_m": [round(b, 3) for b in self.bbox_m]}


def _quad_design(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])


def fit_base(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, cx: float, cy: float) -> tuple[np.ndarray, float, int]:
    """Least-squares quadratic z(x, y) around (cx, cy) with 2 rounds of 3σ rejection.
    Returns (coefficients (6,), residual RMS m, cells used)."""
    x, y = X - cx, Y - cy
    keep = np.ones(len(Z), bool)
    coef = np.zeros(6)
    rms = float("nan")
    for _ in range(3):
        A = _quad_design(x[keep], y[keep])
        if len(A) < 12:
            A = A[:, :3]
        c, *_ = np.linalg.lstsq(A, Z[keep], rcond=None)
        coef = np.zeros(6)
        coef[:len(c)] = c
        r = Z - _quad_design(x, y) @ coef
        rms = float(np.sqrt(np.mean(r[keep] ** 2)))
        keep = np.abs(r) < max(3 * rms, 1e-3)
    return coef, rms, int(keep.sum())


def step_error_m3(grid: HeightGrid, h: np.ndarray, region: np.ndarray, ring: np.ndarray,
                  ys: slice, xs: slice) -> float:
    """1σ volume error (m³) of an object's steps: ``STEP_ERROR_SHARE`` × the points' sideways
    smear σ_h (m) × the rise of its steep cells (slope over ``STEEP_SLOPE``) integrated over
    them (m²; a wall of height H and length L gives about H·L). σ_h is the vertical scatter of
    the points on the ground ring around it (median over its cells) times √(mean tan² θ) of the
    fused rays; 0 for a grid without rays (a point cloud). ``h``: height above the base over the
    window (ys, xs) of the grid, 0 outside ``region``; ``ring``: the base's cells there."""
    if grid.ray_tan2 is None or not ring.any():
        return 0.0
    scatter = grid.var[ys, xs][ring] * np.maximum(grid.count[ys, xs][ring], 1)   # per point, m²
    if not np.isfinite(scatter).any():
        return 0.0
    sigma_h = math.sqrt(float(np.nanmedian(scatter)) * grid.ray_tan2)
    hs = ndimage.gaussian_filter(h, max(0.5, 0.02 / grid.cell))    # a cell's own noise is no slope
    gy, gx = np.gradient(hs, grid.cell)
    slope = np.hypot(gx, gy)
    steep = region & (slope > STEEP_SLOPE)
    rise_m2 = float(slope[steep].sum()) * grid.cell ** 2
    return STEP_ERROR_SHARE * sigma_h * rise_m2


def hull_volume_m3(fp: np.ndarray, z: np.ndarray, base: np.ndarray, x0: float, y0: float, cell: float) -> float:
    """Volume (m³) of the convex hull of the footprint's surface and base: the surface ``z`` at
    the centres of the cells of ``fp`` (its samples), the base under the whole of each cell's
    square (corner at x0, y0; ``cell`` metres; at each corner the lowest ``base`` of the
    footprint's cells that share it). A hull of the base at the cells' centres lay half a cell
    inside the footprint on every side: on 1 m cells a third smaller than the volume it is
    compared with, and 13 % short of a box's at 0.25 m; one of whole columns (the surface at the
    corners too) is as much too large."""
    if not fp.any():
        return 0.0
    ny, nx = fp.shape
    bot = np.full((ny + 1, nx + 1), np.inf)
    zb = np.where(fp, base, np.inf)
    for dy in (0, 1):
        for dx in (0, 1):
            v = (slice(dy, dy + ny), slice(dx, dx + nx))
            bot[v] = np.minimum(bot[v], zb)
    iy, ix = np.nonzero(np.isfinite(bot))
    cy, cx = np.nonzero(fp)
    pts = np.concatenate([np.column_stack([x0 + (cx + 0.5) * cell, y0 + (cy + 0.5) * cell, z[fp]]),
                          np.column_stack([x0 + ix * cell, y0 + iy * cell, bot[iy, ix]])])
    try:
        return float(ConvexHull(pts).volume)
    except QhullError:                   # flat or too few points: no volume
        return 0.0


def measure_objects(grid: HeightGrid, seg: Segmentation, ring_m: float = 1.5, margin_m: float = 0.6,
                    footprint_m: float = 0.05) -> list[VolumeObject]:
    """Measure every labelled object (see module docstring). ``footprint_m``: height above the
    base that counts as the object's footprint."""
    X, Y = grid.centres()
    z = grid.z
    valid = np.isfinite(z)
    cell2 = grid.cell ** 2
    out: list[VolumeObject] = []
    # outside the scanned area: cells beyond the closed coverage (small unfilled gaps inside do not count)
    r = max(1.0, 0.03 / grid.cell)
    coverage = ndimage.binary_fill_holes(ndimage.distance_transform_edt(dilate(valid, r)) > r)
    edge = ~coverage
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
    slices = ndimage.find_objects(seg.labels)
    # cells: at least one whole cell, for the cell across an object's toe is part object
    margin = max(margin_m / grid.cell, 1.0)
    pad = int(math.ceil(margin + ring_m / grid.cell)) + 3
    for k, sl in enumerate(slices, 1):
        if sl is None:
            continue
        ys = slice(max(0, sl[0].start - pad), min(z.shape[0], sl[0].stop + pad))
        xs = slice(max(0, sl[1].start - pad), min(z.shape[1], sl[1].stop + pad))
        lab = seg.labels[ys, xs]
        obj = lab == k
        others = (lab > 0) & ~obj
        zz, vv, Xs, Ys = z[ys, xs], valid[ys, xs], X[ys, xs], Y[ys, xs]
        near = dilate(obj, margin)
        ring = dilate(obj, margin + ring_m / grid.cell) & ~near & vv & ~dilate(others, margin)
        ring &= ~grid.filled[ys, xs]
        if seg.flank is not None:
            # not on a heap's flank; the ground mask itself would cut off the ground's upper noise
            ring &= ~seg.flank[ys, xs]
        w_obj = obj.sum()
        cx, cy = float(Xs[obj].mean()), float(Ys[obj].mean())
        if ring.sum() >= 6:
            coef, rms, n_ring = fit_base(Xs[ring], Ys[ring], zz[ring], cx, cy)
            base = _quad_design((Xs - cx).ravel(), (Ys - cy).ravel()) @ coef
            base = base.reshape(zz.shape)
        else:
            base, rms, n_ring = seg.ground_z[ys, xs], float("nan"), 0
        region = near & vv & ~others
        h = np.where(region, zz - base, 0.0)
        vol = float(h.sum() * cell2)
        above, _n = ndimage.label(region & (h > footprint_m), structure=np.ones((3, 3), int))
        touching = np.unique(above[obj & (above > 0)])
        fp = np.isin(above, touching[touching > 0])  # the footprint connected to the object
        area = float(fp.sum() * cell2)
        hs = ndimage.median_filter(np.where(obj, h, 0.0), 3)
        height = float(hs[obj].max()) if w_obj else 0.0
        hp = np.clip(h, 0, None)
        sw = hp.sum()
        if sw > 0:
            cen = (float((Xs * hp).sum() / sw), float((Ys * hp).sum() / sw),
                   float(((base + hp / 2) * hp).sum() / sw))
        else:
            cen = (cx, cy, float(np.nanmean(zz[obj])))
        hull = hull_volume_m3(fp, zz, base, float(Xs[0, 0]) - grid.cell / 2, float(Ys[0, 0]) - grid.cell / 2, grid.cell)
        # error estimate (1σ): cell noise, base uncertainty over the footprint, edge
        # discretisation, and the smear of steps (walls) where the points' rays are known
        var = grid.var[ys, xs]
        noise = math.sqrt(float(np.nansum(np.where(region, var, 0.0)))) * cell2
        n_base = min(n_ring, n_ring * cell2 / BASE_CORRELATION_M ** 2)
        base_err = (rms / math.sqrt(max(n_base / 6.0, 1.0))) * area if math.isfinite(rms) else 0.1 * area
        perim = float((ndimage.binary_erosion(fp) ^ fp).sum()) * grid.cell if fp.any() else 0.0
        edge_h = float(np.median(h[fp & ~ndimage.binary_erosion(fp)])) if fp.any() else 0.0
        disc = 0.25 * perim * grid.cell * max(edge_h, 0.0)
        step = step_error_m3(grid, h, region, ring, ys, xs)
        err = math.sqrt(noise ** 2 + base_err ** 2 + disc ** 2 + step ** 2)
        filled = float((grid.filled[ys, xs] & fp).sum() / max(fp.sum(), 1))
        complete = not bool((dilate(obj, max(2.0, 0.2 / grid.cell)) & edge[ys, xs]).any())
        bbox = (float(Xs[fp].min() - grid.cell / 2), float(Ys[fp].min() - grid.cell / 2),
                float(Xs[fp].max() + grid.cell / 2), float(Ys[fp].max() + grid.cell / 2)) if fp.any() else (cx, cy, cx, cy)
        out.append(VolumeObject(k, vol, hull, area, height, cen, err, filled, complete, bbox))
    return out
