"""Objects above the ground: hole filling on the grid, a smooth ground surface, region growing.

All on a :class:`~sitelens.volume.grid.HeightGrid` (metres, world frame). Regions are grown
from cells standing clearly above the ground (seeds) through connected cells above a lower
threshold (8-connected components, ``scipy.ndimage.label``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from sitelens.volume.grid import HeightGrid
from sitelens.volume.ground import GroundPlane

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegmentConfig:
    """Thresholds in metres: ``seed_m`` above the plane starts an object; ``grow_m`` above the
    ground surface grows it; objects under ``min_area_m2`` or lower than ``min_height_m`` are
    dropped; ``margin_m`` around objects is excluded from the ground surface; ``block_m`` is the
    ground surface's smoothing scale; holes larger than ``max_hole_m`` across stay empty; on grids
    finer than ``decide_m`` the thresholds apply to heights averaged over ``decide_m``; seed cells
    need at least ``seed_min_count_frac`` of the median number of points per cell. A seeded
    object's flank is left out of the ground surface out to its toe (at most ``flank_m``): where
    the mean height in rings ``flank_ring_m`` wide around it stops falling by ``flank_slope``
    (m per m), the ground ``flank_beyond_m`` beyond it no longer falling so."""

    seed_m: float = 0.3
    grow_m: float = 0.08
    min_area_m2: float = 0.25
    min_height_m: float = 0.2
    margin_m: float = 0.4
    block_m: float = 1.0
    max_hole_m: float = 3.0
    decide_m: float = 0.05
    seed_min_count_frac: float = 0.3
    flank_m: float = 4.0
    flank_slope: float = 0.05
    flank_ring_m: float = 0.25
    flank_beyond_m: float = 1.0
    flank_max_rim_slope: float = 0.35


def dilate(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """Disc dilation by a Euclidean distance transform (fast for large radii)."""
    if radius_cells <= 0 or not mask.any():
        return mask.copy()
    return ndimage.distance_transform_edt(~mask) <= radius_cells


def fill_holes(grid: HeightGrid, max_hole_m: float = 3.0) -> HeightGrid:
    """Fill empty cells enclosed by data (holes narrower than ``max_hole_m``) by pyramid
    interpolation (each level averages the valid cells 2×2; holes take the coarser value,
    then one smoothing pass keeps them continuous). Cells outside the scanned area stay NaN."""
    z = grid.z
    valid = np.isfinite(z)
    r = max(1.0, max_hole_m / grid.cell / 2)
    closed = ndimage.distance_transform_edt(dilate(valid, r)) > r  # disc closing, O(N) at any radius
    interior = ndimage.binary_fill_holes(valid) | (closed & ~_touches_border(closed & ~valid))
    holes = interior & ~valid
    if not holes.any():
        return grid
    filled = _pyramid_fill(np.where(valid, z, 0.0), valid.astype(float))
    zf = np.where(holes, filled, z)
    var = np.where(holes, np.nanmedian(grid.var) * 4 if np.isfinite(grid.var).any() else 0.0, grid.var)
    return replace(grid, z=zf, var=var, filled=grid.filled | holes)


def _touches_border(mask: np.ndarray) -> np.ndarray:
    """Cells of ``mask`` in components that touch the array border (open to the outside)."""
    lab, n = ndimage.label(mask)
    if n == 0:
        return np.zeros_like(mask)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    return np.isin(lab, edge[edge > 0])


def _pyramid_fill(zw: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Values at every cell from weighted values ``zw`` (0 where w == 0) by push-pull."""
    if min(zw.shape) <= 1 or w.all():
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(w > 0, zw / np.where(w > 0, w, 1), np.nan)
        if np.isnan(out).all():
            return np.zeros_like(zw)
        return np.where(np.isnan(out), np.nanmean(out), out)
    h, wd = zw.shape
    H2, W2 = (h + 1) // 2 * 2, (wd + 1) // 2 * 2
    zp = np.zeros((H2, W2))
    wp = np.zeros((H2, W2))
    zp[:h, :wd] = zw
    wp[:h, :wd] = w
    zwc = zp.reshape(H2 // 2, 2, W2 // 2, 2).sum((1, 3))
    wc = wp.reshape(H2 // 2, 2, W2 // 2, 2).sum((1, 3))
    coarse = _pyramid_fill(zwc, wc)
    up = np.repeat(np.repeat(coarse, 2, 0), 2, 1)[:h, :wd]
    up = ndimage.uniform_filter(up, 3, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        here = zw / np.where(w > 0, w, 1)
    return np.where(w > 0, here, up)


def ground_surface(grid: HeightGrid, ground_mask: np.ndarray, block_m: float) -> np.ndarray:
    """A smooth ground height (ny, nx) from the cells in ``ground_mask``: block means at
    ``block_m`` filled by push-pull across objects, bilinearly resampled to the grid."""
    b = max(1, int(round(block_m / grid.cell)))
    z = np.where(ground_mask, grid.z, 0.0)
    w = ground_mask.astype(float)
    ny, nx = z.shape
    NY, NX = -(-ny // b) * b, -(-nx // b) * b
    zp = np.zeros((NY, NX))
    wp = np.zeros((NY, NX))
    zp[:ny, :nx], wp[:ny, :nx] = z, w
    zs = zp.reshape(NY // b, b, NX // b, b).sum((1, 3))
    ws = wp.reshape(NY // b, b, NX // b, b).sum((1, 3))
    coarse = _pyramid_fill(zs, ws)
    # block centres at (k + 0.5) b - 0.5 in cell units: map cells to block coordinates
    yy = (np.arange(ny) + 0.5) / b - 0.5
    xx = (np.arange(nx) + 0.5) / b - 0.5
    Y, X = np.meshgrid(yy, xx, indexing="ij")
    return ndimage.map_coordinates(coarse, [Y, X], order=1, mode="nearest")


def flanks(objects: np.ndarray, h: np.ndarray, sampled: np.ndarray, cell: float, cfg: SegmentConfig) -> np.ndarray:
    """Cells of the flanks that fall away from ``objects`` down to each one's toe, at most
    ``cfg.flank_m`` out: a low, wide pile's flank, below the height that starts an object, was
    taken for ground and raised the ground surface into the pile. Around each object (the cells
    nearer to it than to any other) the ``sampled`` cells' mean height ``h`` (m) is taken in rings
    ``cfg.flank_ring_m`` wide; its toe is where the rings stop falling by ``cfg.flank_slope`` (m
    per m), and the ground ``cfg.flank_beyond_m`` beyond it must not fall by as much again. Flat
    ground around an object, a wall's foot, or a slope it stands on gives no flank."""
    lab, n = ndimage.label(objects, structure=np.ones((3, 3), int))
    out = np.zeros_like(objects)
    if n == 0:
        return out
    w = max(cfg.flank_ring_m, cell)
    nf = int(np.ceil(cfg.flank_m / w))                    # rings a flank may span
    k = max(1, int(np.ceil(cfg.flank_beyond_m / w)))      # rings beyond its toe that must not fall
    nb = nf + k + 1
    dist, (iy, ix) = ndimage.distance_transform_edt(~objects, return_indices=True)
    # d: metres from the object's outermost cells' outer side (0 for a cell next to it), so that
    # ring 0 holds the cells next to the object on any grid, not only on cells finer than w
    within = ~objects & ((dist - 1) * cell < nb * w)     # the cells that may be a flank, 1-D from here
    owner = lab[iy[within], ix[within]]
    del iy, ix
    d = (dist[within] - 1) * cell
    ring = np.minimum((d / w).astype(np.int64), nb - 1)
    s = sampled[within]
    key = (owner[s] - 1) * nb + ring[s]
    cnt = np.bincount(key, minlength=n * nb).reshape(n, nb)
    mean = np.bincount(key, weights=h[within][s], minlength=n * nb).reshape(n, nb) / np.maximum(cnt, 1)
    # each ring must lie flank_slope × w below the one inside it (both sampled)
    falls = (cnt[:, 1:] > 0) & (cnt[:, :-1] > 0) & (mean[:, :-1] - mean[:, 1:] >= cfg.flank_slope * w)
    toe = np.argmin(np.concatenate([falls, np.zeros((n, 1), bool)], axis=1), axis=1)  # the first that does not
    # ground that goes on falling beyond the toe is a slope the object stands on, not its flank
    at, past = np.minimum(toe, nb - 1), np.minimum(toe + k, nb - 1)
    rows = np.arange(n)
    flat_beyond = (cnt[rows, past] > 0) & (mean[rows, at] - mean[rows, past] < cfg.flank_slope * k * w)
    toe_rings = np.where((toe >= 1) & (toe <= nf) & flat_beyond, toe, 0)
    toe_m = np.concatenate([[0.0], toe_rings * w])[owner]
    out[within] = d < toe_m
    return out


def heaps(objects: np.ndarray, h: np.ndarray, valid: np.ndarray, cell: float, cfg: SegmentConfig) -> np.ndarray:
    """The ``objects`` (8-connected components) that may have a flank: with a seed (``h`` above
    ``cfg.seed_m``), ``cfg.min_area_m2`` at least (noise on a raised ground has neither), and a
    rim 0.5 m wide whose median slope is under ``cfg.flank_max_rim_slope`` (a wall's or a crown's
    edge is steep, and what lies below their seed height is no wider than the margin)."""
    lab, n = ndimage.label(objects, structure=np.ones((3, 3), int))
    keep = np.zeros(n + 1, bool)
    if n == 0:
        return keep[lab]
    keep[np.unique(lab[objects & (h > cfg.seed_m)])] = True
    keep[0] = False
    keep &= np.bincount(lab.ravel(), minlength=n + 1) * cell ** 2 >= cfg.min_area_m2
    gy, gx = np.gradient(np.where(valid, h, 0.0).astype(np.float32), cell)      # float32: a large grid
    rim = objects & (ndimage.distance_transform_edt(objects) <= max(1.0, 0.5 / cell))
    rim_slope = ndimage.median(np.hypot(gx, gy), np.where(rim, lab, 0), np.arange(1, n + 1))
    keep[1:] &= np.asarray(rim_slope) < cfg.flank_max_rim_slope
    return keep[lab]


@dataclass(frozen=True)
class Segmentation:
    """``labels``: (ny, nx) int, 0 = ground/none, k = object k; ``ground_z``: (ny, nx) smooth
    ground surface (m); ``ground_mask``: cells used as ground; ``flank``: cells of heaps' flanks
    left out of it (``flanks``), None where none was looked for."""

    labels: np.ndarray
    n_objects: int
    ground_z: np.ndarray
    ground_mask: np.ndarray
    flank: np.ndarray | None = None


def _masked_mean(a: np.ndarray, valid: np.ndarray, k: int) -> np.ndarray:
    """Mean of ``a`` over the valid cells of a k×k window (the cell itself where none)."""
    w = ndimage.uniform_filter(valid.astype(np.float32), k, mode="constant")
    s = ndimage.uniform_filter(np.where(valid, a, 0.0).astype(np.float32), k, mode="constant")
    return np.where(w > 0, s / np.maximum(w, 1e-6), a)


def segment_objects(grid: HeightGrid, plane: GroundPlane, cfg: SegmentConfig = SegmentConfig()) -> Segmentation:
    """Label objects standing on the ground (see module docstring). Two rounds: a ground surface
    from cells away from seed regions, then objects grown above that surface; in the second, the
    ground surface also leaves out the flanks of the first round's seeded objects (``flanks``)."""
    X, Y = grid.centres()
    valid = np.isfinite(grid.z)
    hp = np.where(valid, plane.height(X, Y, np.where(valid, grid.z, 0)), 0.0)
    # on grids finer than the noise scale, decide "object or not" on heights averaged over ~5 cm
    k = int(round(cfg.decide_m / grid.cell))
    smooth = (lambda a: _masked_mean(a, valid, k)) if k > 1 else (lambda a: a)
    hp = smooth(hp)
    margin = cfg.margin_m / grid.cell
    objects = valid & (hp > cfg.seed_m)
    gz = None
    flank = None
    for _round in range(2):
        excluded = dilate(objects, margin)
        if _round and cfg.flank_m > 0:
            flank = flanks(heaps(objects, hp, valid, grid.cell, cfg), hp, valid & ~grid.filled, grid.cell, cfg)
            excluded |= flank
        gmask = valid & ~excluded & ~grid.filled
        if gz is not None:
            gmask &= np.abs(grid.z - gz) < max(cfg.seed_m, 3 * cfg.grow_m)
        gz = ground_surface(grid, gmask, cfg.block_m)
        h = smooth(np.where(valid, grid.z - gz, 0.0))
        objects = valid & (h > cfg.grow_m)
    # seeds only where the surface is well sampled (the far fringe of a scan is seen by few, noisy rays)
    well = grid.count >= max(1.0, cfg.seed_min_count_frac * float(np.median(grid.count[valid & ~grid.filled])))
    seeds = valid & (h > cfg.seed_m) & well & ~grid.filled
    lab, n = ndimage.label(objects, structure=np.ones((3, 3), int))
    keep = np.zeros(n + 1, bool)
    if n:
        has_seed = ndimage.maximum(seeds, lab, np.arange(1, n + 1)).astype(bool)
        area = ndimage.sum(np.ones_like(h), lab, np.arange(1, n + 1)) * grid.cell ** 2
        hmax = ndimage.maximum(h, lab, np.arange(1, n + 1))
        keep[1:] = has_seed & (area >= cfg.min_area_m2) & (hmax >= cfg.min_height_m)
    order = np.cumsum(keep) * keep
    labels = order[lab]
    return Segmentation(labels.astype(np.int32), int(keep.sum()), gz, gmask, flank)
