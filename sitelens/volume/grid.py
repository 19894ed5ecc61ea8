"""The fused 2.5D height grid: weighted mean surface height per cell of a regular xy grid.

Cell (iy, ix) covers x ∈ [x0 + ix·cell, x0 + (ix+1)·cell), y likewise; row = y (north up when
flipped for display). Heights are world z in metres; NaN where no point fell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HeightGrid:
    """``z``: (ny, nx) metres, NaN = empty; ``var``: (ny, nx) m², variance of the cell mean;
    ``count``: (ny, nx) points per cell; ``filled``: cells whose z was interpolated."""

    x0: float
    y0: float
    cell: float
    z: np.ndarray
    var: np.ndarray
    count: np.ndarray
    filled: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.z.shape

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(ny, nx) x and y of cell centres, metres."""
        ny, nx = self.z.shape
        return np.meshgrid(self.x0 + (np.arange(nx) + 0.5) * self.cell, self.y0 + (np.arange(ny) + 0.5) * self.cell)


class GridAccumulator:
    """Streams weighted points into a growing dense grid (origin at a multiple of ``cell``)."""

    def __init__(self, cell: float, pad_cells: int = 64):
        self.cell = float(cell)
        self.pad = pad_cells
        self.ix0 = self.iy0 = 0
        self.sw = self.swz = self.swz2 = None
        self.n = None

    def _ensure(self, ixa: int, ixb: int, iya: int, iyb: int) -> None:
        if self.sw is None:
            self.ix0, self.iy0 = ixa - self.pad, iya - self.pad
            shape = (iyb - iya + 1 + 2 * self.pad, ixb - ixa + 1 + 2 * self.pad)
            self.sw, self.swz, self.swz2 = (np.zeros(shape) for _ in range(3))
            self.n = np.zeros(shape, np.int32)
            return
        ny, nx = self.sw.shape
        if ixa >= self.ix0 and iya >= self.iy0 and ixb < self.ix0 + nx and iyb < self.iy0 + ny:
            return
        nix0 = min(self.ix0, ixa - self.pad)
        niy0 = min(self.iy0, iya - self.pad)
        nx2 = max(self.ix0 + nx, ixb + 1 + self.pad) - nix0
        ny2 = max(self.iy0 + ny, iyb + 1 + self.pad) - niy0
        ox, oy = self.ix0 - nix0, self.iy0 - niy0
        arrs = []
        for a in (self.sw, self.swz, self.swz2, self.n):
            b = np.zeros((ny2, nx2), a.dtype)
            b[oy:oy + ny, ox:ox + nx] = a
            arrs.append(b)
        self.sw, self.swz, self.swz2, self.n = arrs
        self.ix0, self.iy0 = nix0, niy0

    def add(self, xyz: np.ndarray, w: np.ndarray | None = None) -> None:
        """Add (N, 3) world points with weights (N,) (default 1)."""
        if len(xyz) == 0:
            return
        ix = np.floor(xyz[:, 0] / self.cell).astype(np.int64)
        iy = np.floor(xyz[:, 1] / self.cell).astype(np.int64)
        ixa, ixb, iya, iyb = int(ix.min()), int(ix.max()), int(iy.min()), int(iy.max())
        self._ensure(ixa, ixb, iya, iyb)
        wx, wy = ixb - ixa + 1, iyb - iya + 1
        flat = (iy - iya) * wx + (ix - ixa)
        w = np.ones(len(xyz)) if w is None else w
        z = xyz[:, 2]
        sl = (slice(iya - self.iy0, iya - self.iy0 + wy), slice(ixa - self.ix0, ixa - self.ix0 + wx))
        m = wx * wy
        self.sw[sl] += np.bincount(flat, w, m).reshape(wy, wx)
        self.swz[sl] += np.bincount(flat, w * z, m).reshape(wy, wx)
        self.swz2[sl] += np.bincount(flat, w * z * z, m).reshape(wy, wx)
        self.n[sl] += np.bincount(flat, None, m).reshape(wy, wx).astype(np.int32)

    def result(self, min_points: int = 1) -> HeightGrid:
        """The weighted-mean grid cropped to the occupied cells."""
        if self.sw is None or not np.any(self.n >= min_points):
            raise ValueError("no points were accumulated")
        occ = self.n >= min_points
        rows, cols = np.nonzero(occ.any(1))[0], np.nonzero(occ.any(0))[0]
        sl = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        sw, swz, swz2, n = self.sw[sl], self.swz[sl], self.swz2[sl], self.n[sl]
        ok = n[...] >= min_points
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(ok, swz / sw, np.nan)
            var_pt = np.maximum(swz2 / sw - z * z, 0)
            var = np.where(ok, var_pt / np.maximum(n, 1), np.nan)
        return HeightGrid((self.ix0 + cols[0]) * self.cell, (self.iy0 + rows[0]) * self.cell, self.cell,
                          z, var, n.copy(), np.zeros(z.shape, bool))


def grid_from_points(xyz: np.ndarray, cell: float) -> HeightGrid:
    """Mean height per cell of (N, 3) points (a point cloud input)."""
    acc = GridAccumulator(cell, pad_cells=0)
    for i in range(0, len(xyz), 2_000_000):
        acc.add(xyz[i:i + 2_000_000])
    return acc.result()
