"""The fused 2.5D height grid: weighted mean surface height per cell of a regular xy grid.

Cell (iy, ix) covers x ∈ [x0 + ix·cell, x0 + (ix+1)·cell), y likewise; row = y (north up when
flipped for display). Heights are world z in metres; NaN where no point fell.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitelens.errors import InputError

#: Most cells a grid may have. Fusion, segmentation and measurement hold about 140 bytes a cell
#: at their peak (the LiDAR tile at 0.1 m: 6.8 M cells, 1.2 GB), so this is about 3.5 GB.
MAX_GRID_CELLS = 25_000_000

#: The coarsest --grid (metres) the volume command takes.
MAX_GRID_M = 5.0
#: The finest --grid (metres) it takes: finer than a depth camera or survey resolves (a grid of
#: 1e-300 m overflowed the cell indices).
MIN_GRID_M = 0.001


#: A depth scan's default grid (m).
SCAN_GRID_M = 0.10
#: A point cloud's default grid holds about this many points a cell where it was surveyed.
AUTO_POINTS_PER_CELL = 4.0
#: The grids (m) a point cloud's default is chosen from: never finer than a depth scan's (finer
#: grids cost memory, and dense clouds measure well at 0.10 m), never coarser than --grid allows.
AUTO_GRID_STEPS_M = (SCAN_GRID_M, 0.20, 0.25, 0.50, 1.0, 2.0, 2.5, MAX_GRID_M)
#: Below this many points a cell on average (where surveyed), most cells of a grid are empty (61 %).
SPARSE_POINTS_PER_CELL = 0.5


def surveyed_density(xy: np.ndarray, block_m: float = 2.0) -> float:
    """Points per m² of (N, 2) positions (metres) around the typical point: the median, over the
    points, of the density of the ``block_m`` square each lies in (empty ground beyond the survey
    does not count, nor does a sparse fringe that spans more squares than the dense core)."""
    if len(xy) == 0:
        return 0.0
    k = np.floor((xy - xy.min(0)) / block_m).astype(np.int64)
    _, inverse, counts = np.unique(k[:, 0] * (int(k[:, 1].max()) + 1) + k[:, 1], return_inverse=True,
                                   return_counts=True)
    return float(np.median(counts[inverse.ravel()])) / block_m ** 2


def auto_grid_m(density_per_m2: float) -> float:
    """The grid (m) of ``AUTO_GRID_STEPS_M`` nearest (in ratio) to the cell that holds
    ``AUTO_POINTS_PER_CELL`` points at this density."""
    if not density_per_m2 > 0:
        return AUTO_GRID_STEPS_M[-1]
    want = math.sqrt(AUTO_POINTS_PER_CELL / density_per_m2)
    return min(AUTO_GRID_STEPS_M, key=lambda g: abs(math.log(g / want)))


@dataclass(frozen=True)
class HeightGrid:
    """``z``: (ny, nx) metres, NaN = empty; ``var``: (ny, nx) m², variance of the cell mean;
    ``count``: (ny, nx) points per cell; ``filled``: cells whose z was interpolated;
    ``ray_tan2``: for a grid fused from depth frames, the weighted mean tan² of the points' ray
    angles from vertical (depth noise along a ray moves a point sideways by tan θ times its
    vertical scatter); None for a point cloud, whose rays are not known."""

    x0: float
    y0: float
    cell: float
    z: np.ndarray
    var: np.ndarray
    count: np.ndarray
    filled: np.ndarray
    ray_tan2: float | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.z.shape

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(ny, nx) x and y of cell centres, metres."""
        ny, nx = self.z.shape
        return np.meshgrid(self.x0 + (np.arange(nx) + 0.5) * self.cell, self.y0 + (np.arange(ny) + 0.5) * self.cell)


def check_grid_cells(ny: int, nx: int, cell: float, label: str = "grid", max_cells: int = MAX_GRID_CELLS) -> None:
    """InputError naming ``label`` (the scan or file) and suggesting a larger ``--grid`` when a
    dense (ny, nx) grid of ``cell`` metres would exceed ``max_cells``, before it is allocated."""
    n = int(ny) * int(nx)
    if n > max_cells:
        need = cell * math.sqrt(n / max_cells)
        e = 10.0 ** (math.floor(math.log10(need)) - 1)
        need = round(math.ceil(need / e) * e, 10)  # two significant digits, rounded up
        if need > MAX_GRID_M:      # advice the command would refuse: the area itself is the fault
            raise InputError(f"{label}: an area of {nx * cell:.0f} × {ny * cell:.0f} m is too large to measure at "
                             f"any --grid up to {MAX_GRID_M:g} m: crop it, or remove the far points (outliers) "
                             "that stretch it")
        raise InputError(f"{label}: an area of {nx * cell:.0f} × {ny * cell:.0f} m at --grid {cell:g} m needs "
                         f"{n / 1e6:.0f} M grid cells, more than the {max_cells / 1e6:.0f} M allowed: use "
                         f"--grid {need:g} or larger")


class GridAccumulator:
    """Streams weighted points into a growing dense grid (origin at a multiple of ``cell``).
    ``label`` names the input in the InputError of a grid larger than ``max_cells`` (checked
    before each allocation)."""

    def __init__(self, cell: float, pad_cells: int = 64, label: str = "grid", max_cells: int = MAX_GRID_CELLS):
        self.cell = float(cell)
        self.pad = pad_cells
        self.label = label
        self.max_cells = max_cells
        self.ix0 = self.iy0 = 0
        self.sw = self.swz = self.swz2 = None
        self.n = None

    def _ensure(self, ixa: int, ixb: int, iya: int, iyb: int) -> None:
        if self.sw is None:
            self.ix0, self.iy0 = ixa - self.pad, iya - self.pad
            shape = (iyb - iya + 1 + 2 * self.pad, ixb - ixa + 1 + 2 * self.pad)
            check_grid_cells(*shape, self.cell, self.label, self.max_cells)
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
        check_grid_cells(ny2, nx2, self.cell, self.label, self.max_cells)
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


def grid_from_points(xyz: np.ndarray, cell: float, label: str = "grid") -> HeightGrid:
    """Mean height per cell of (N, 3) points (a point cloud input, metres). The grid's size is
    checked against ``MAX_GRID_CELLS`` from the points' extent before anything is allocated."""
    lo, hi = xyz[:, :2].min(0), xyz[:, :2].max(0)
    with np.errstate(over="ignore", invalid="ignore"):
        span = np.floor(hi / cell) - np.floor(lo / cell) + 1
    if not np.all(np.isfinite(span)) or span.max() > 2.0 ** 62:   # cell indices past int64
        raise InputError(f"{label}: --grid {cell:g} m is too fine to index this area's cells")
    check_grid_cells(int(span[1]), int(span[0]), cell, label)
    acc = GridAccumulator(cell, pad_cells=0, label=label)
    for i in range(0, len(xyz), 2_000_000):
        acc.add(xyz[i:i + 2_000_000])
    return acc.result()
