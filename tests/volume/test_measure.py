"""Volume methods on analytic shapes: 2.5D integration, convex hull, ground plane, hole filling."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitelens.synth.scan import make_scene
from sitelens.volume.grid import GridAccumulator, HeightGrid
from sitelens.volume.ground import fit_ground_plane
from sitelens.volume.pipeline import measure_grid
from sitelens.volume.segment import fill_holes


def analytic_grid(scene, cell=0.1, ss=5, extent=(-3.0, -3.0, 26.0, 20.0)) -> HeightGrid:
    """Area-mean surface height of the scene per cell (ss×ss supersampling), no noise."""
    x0, y0, w, h = extent
    nx, ny = int(round(w / cell)), int(round(h / cell))
    X, Y = np.meshgrid(x0 + (np.arange(nx) + 0.5) * cell, y0 + (np.arange(ny) + 0.5) * cell)
    Z = np.zeros_like(X)
    for i in range(ss):
        for j in range(ss):
            XX = X + ((i + 0.5) / ss - 0.5) * cell
            YY = Y + ((j + 0.5) / ss - 0.5) * cell
            z = scene.ground.z(XX, YY)
            for p in scene.piles:
                c = p.center_m
                if p.kind == "box":
                    yaw = p.params["yaw"]
                    u = np.cos(yaw) * (XX - c[0]) + np.sin(yaw) * (YY - c[1])
                    v = -np.sin(yaw) * (XX - c[0]) + np.cos(yaw) * (YY - c[1])
                    z = np.where((abs(u) <= p.params["w"] / 2) & (abs(v) <= p.params["l"] / 2), p.params["z_top"], z)
                elif p.kind == "cylinder":
                    z = np.where(np.hypot(XX - c[0], YY - c[1]) <= p.params["r"], p.params["z_top"], z)
                else:
                    z = z + p.height(XX, YY)
            Z += z / ss / ss
    return HeightGrid(x0, y0, cell, Z, np.full(Z.shape, 1e-6), np.ones(Z.shape, np.int32), np.zeros(Z.shape, bool))


def _match(objs, piles):
    out = []
    for p in piles:
        o = min(objs, key=lambda o: math.dist(o.centroid_m[:2], p.center_m))
        assert math.dist(o.centroid_m[:2], p.center_m) < 0.15, p.kind
        out.append((p, o))
    assert len({id(o) for _, o in out}) == len(piles)
    return out


def test_25d_volume_is_exact_on_analytic_shapes():
    scene = make_scene(7)
    grid, plane, seg, objs, secs = measure_grid(analytic_grid(scene))
    assert len(objs) == len(scene.piles)
    for p, o in _match(objs, scene.piles):
        assert o.volume_m3 == pytest.approx(p.volume_m3, rel=0.005), p.kind
        assert o.height_m == pytest.approx(p.height_m, rel=0.05, abs=0.02), p.kind
        assert o.complete
    # the ground plane is the tilt of the generated ground (within the undulation)
    n = plane.plane[:3]
    assert n[2] > 0.99 and abs(n[0] + scene.ground.sx) < 0.02 and abs(n[1] + scene.ground.sy) < 0.02


@pytest.mark.parametrize("cell", [0.05, 0.25])
def test_convex_hull_volume_of_convex_and_concave_shapes(cell):
    """The hull's base covers the footprint's whole cells: at the cells' centres it lay half a
    cell inside, and at 0.25 m the box's and cylinder's hulls were 13 % short of them."""
    scene = make_scene(7)
    _, _, _, objs, _ = measure_grid(analytic_grid(scene, cell=cell, ss=3))
    by_kind = {p.kind: o for p, o in _match(objs, scene.piles)}
    truth = {p.kind: p.volume_m3 for p in scene.piles}
    for kind in ("cone", "frustum", "box", "cylinder"):  # convex solids: hull ≈ volume
        assert by_kind[kind].volume_hull_m3 == pytest.approx(truth[kind], rel=0.04), kind
    # a gaussian mound is concave at its toe: its hull is clearly larger than its volume
    assert by_kind["gaussian"].volume_hull_m3 > 1.03 * truth["gaussian"]
    # footprint of the cone: π R² minus the thin rim under the 5 cm footprint threshold
    cone = next(p for p in scene.piles if p.kind == "cone")
    fp = math.pi * (cone.params["R"] * (1 - 0.05 / cone.params["H"])) ** 2
    assert by_kind["cone"].footprint_m2 == pytest.approx(fp, rel=0.03)


@pytest.mark.parametrize("method", ["mlesac", "ransac"])
def test_ground_plane_recovers_a_known_plane_among_outliers(method):
    rng = np.random.default_rng(3)
    n = np.array([0.05, -0.03, 1.0])
    n /= np.linalg.norm(n)
    xy = rng.uniform(-10, 10, (6000, 2))
    z = -(n[0] * xy[:, 0] + n[1] * xy[:, 1] - 0.7) / n[2] + rng.normal(0, 0.02, 6000)
    pts = np.column_stack([xy, z])
    out = np.column_stack([rng.uniform(-10, 10, (3000, 2)), rng.uniform(0.5, 3, 3000)])
    gp = fit_ground_plane(np.concatenate([pts, out]), threshold_m=0.08, method=method)
    assert gp.plane[:3] @ n > 0.9999
    assert gp.plane[3] == pytest.approx(-0.7, abs=0.01)
    assert gp.inliers == pytest.approx(6000 / 9000, abs=0.03)


def test_fill_holes_interpolates_enclosed_gaps_only():
    ny, nx = 80, 100
    X, Y = np.meshgrid(np.arange(nx) * 0.1, np.arange(ny) * 0.1)
    Z = 0.2 * X + 0.1 * Y
    z = Z.copy()
    z[30:40, 40:55] = np.nan          # enclosed hole
    z[:, :5] = np.nan                 # outside the scanned area
    g = HeightGrid(0, 0, 0.1, z, np.zeros_like(z), np.ones(z.shape, int), np.zeros(z.shape, bool))
    f = fill_holes(g, max_hole_m=3.0)
    assert f.filled[30:40, 40:55].all() and not f.filled[:, :5].any()
    assert np.isnan(f.z[:, :5]).all()
    assert np.abs(f.z[30:40, 40:55] - Z[30:40, 40:55]).max() < 0.08


def test_accumulator_grows_and_averages():
    acc = GridAccumulator(0.5, pad_cells=1)
    acc.add(np.array([[0.1, 0.1, 1.0], [0.2, 0.3, 3.0]]))
    acc.add(np.array([[10.2, -5.1, 4.0]]), np.array([2.0]))
    g = acc.result()
    assert g.shape == (int(round((0.5 + 5.5) / 0.5)), int(round(10.5 / 0.5)))
    X, Y = g.centres()
    i = np.unravel_index(np.nanargmin(np.abs(X - 0.25) + np.abs(Y - 0.25)), X.shape)
    assert g.z[i] == pytest.approx(2.0) and g.count[i] == 2
    assert np.isfinite(g.z).sum() == 2
