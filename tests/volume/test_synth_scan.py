"""The synthetic scan generator: exact volumes, file format, pixel-centre convention."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.io.depth import read_depth_png, read_intrinsics, read_tum_poses
from sitelens.synth.scan import (Ground, Intrinsics, ScanScene, build_raycasting_scene, camera_rays, make_scene,
                                 render_depth)


def _numeric_volume(scene, p, h=0.002):
    c, r = p.center_m, p.radius_m + 0.05
    xs = np.arange(c[0] - r, c[0] + r, h) + h / 2
    ys = np.arange(c[1] - r, c[1] + r, h) + h / 2
    X, Y = np.meshgrid(xs, ys)
    if p.kind == "box":
        yaw = p.params["yaw"]
        u = np.cos(yaw) * (X - c[0]) + np.sin(yaw) * (Y - c[1])
        v = -np.sin(yaw) * (X - c[0]) + np.cos(yaw) * (Y - c[1])
        inside = (abs(u) <= p.params["w"] / 2) & (abs(v) <= p.params["l"] / 2)
        return float(((p.params["z_top"] - scene.ground.z(X, Y)) * inside).sum() * h * h)
    if p.kind == "cylinder":
        inside = np.hypot(X - c[0], Y - c[1]) <= p.params["r"]
        return float(((p.params["z_top"] - scene.ground.z(X, Y)) * inside).sum() * h * h)
    return float(p.height(X, Y).sum() * h * h)


def test_closed_form_volumes_match_numeric_integration():
    scene = make_scene(11)
    assert {p.kind for p in scene.piles} == {"cone", "gaussian", "irregular", "frustum", "box", "cylinder"}
    for p in scene.piles:
        num = _numeric_volume(scene, p, h=0.004)
        # smooth heightfields converge fast; flat-topped solids have a 4 mm staircase rim
        tol = 1e-5 if p.kind not in ("box", "cylinder") else 1e-3
        assert abs(num - p.volume_m3) / p.volume_m3 < tol, (p.kind, num, p.volume_m3)


def test_a_spread_is_a_low_wide_cone_of_exact_volume():
    scene = make_scene(3, site_m=(14.0, 10.0), kinds=("spread", "cone"))
    spread = scene.piles[0]
    assert spread.kind == "spread" and 0.4 <= spread.height_m <= 0.7 and 3.5 <= spread.radius_m <= 4.5
    assert abs(_numeric_volume(scene, spread, h=0.004) - spread.volume_m3) / spread.volume_m3 < 1e-5


def test_piles_are_separated():
    scene = make_scene(5)
    for i, a in enumerate(scene.piles):
        for b in scene.piles[i + 1:]:
            d = math.dist(a.center_m, b.center_m)
            assert d > a.radius_m + b.radius_m + 1.0


def test_rays_go_through_integer_pixel_centres():
    """A camera 3 m above a plane tilted 30° about x: every back-projected pixel (u, v) at the
    rendered depth lies on the plane. A half-pixel ray offset would miss it by ~1 cm."""
    flat = ScanScene(Ground(0.0, math.tan(math.radians(30)), ()), (), (0.0, 0.0, 1.0, 1.0), ())
    rs = build_raycasting_scene(flat, margin_m=20.0, ground_res_m=1.0)
    intr = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5, 0.001)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down, image up = north
    T[:3, 3] = (0.3, 0.2, 3.0)
    rays = camera_rays(intr)
    z, _ = render_depth(rs, rays, T)
    assert np.all(np.isfinite(z))
    P = (rays * z[..., None]).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    resid = P[:, 2] - math.tan(math.radians(30)) * P[:, 1]
    assert np.abs(resid).max() < 1e-4
    # and the principal pixel (cx, cy) = (31.5, 23.5) lies between pixels: check the centre ray
    assert rays[23, 31, 0] == pytest.approx(-0.5 / 40.0)


def test_scan_folder_format(small_scan):
    scan, truth = small_scan
    intr = read_intrinsics(scan / "intrinsics.json")
    assert (intr.width, intr.height, intr.depth_scale) == (212, 120, 0.001)
    frames = sorted((scan / "depth").glob("*.png"))
    assert len(frames) == 30
    d = read_depth_png(frames[10])
    assert d.dtype == np.uint16 and d.shape == (120, 212)
    valid = d[d > 0] * intr.depth_scale
    assert 0.8 < valid.mean() < 7.0 and valid.max() < 7.6  # 7 m range on the true depth, plus noise
    assert 0.005 < np.mean(d == 0) < 0.6  # holes exist, but most pixels are valid
    t, T = read_tum_poses(scan / "poses.txt")
    assert len(t) == 30 and np.allclose(T[:, 3, :], [0, 0, 0, 1])
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)
    assert t == pytest.approx([float(f.stem) for f in frames], abs=1e-6)
    for name, cols in (("imu.csv", 7), ("gnss.csv", 4), ("tracking.csv", 14)):
        a = np.loadtxt(scan / name, delimiter=",", skiprows=1)
        assert a.shape[1] == cols
    imu = np.loadtxt(scan / "imu.csv", delimiter=",", skiprows=1)
    assert np.median(np.diff(imu[:, 0])) == pytest.approx(1 / 200, rel=1e-3)
    assert np.linalg.norm(imu[:, 1:4], axis=1).mean() == pytest.approx(9.81, abs=0.5)
    assert json.loads((scan / "truth.json").read_text())["piles"][0]["volume_m3"] > 0


def test_synth_refuses_a_site_too_small(tmp_path):
    from sitelens.synth.scan import SynthScanConfig, synth_scan

    with pytest.raises(InputError, match="site"):
        synth_scan(tmp_path / "x", 0, SynthScanConfig(frames=2, width=32, height=24, site_m=(3.0, 3.0)))
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("kinds", [",", "", " , "])
def test_synth_scan_with_no_pile_kind_is_refused(tmp_path, capsys, kinds):
    """--kinds , wrote a scan with 0 piles and exit 0."""
    from testutil import cli_fails

    cli_fails(capsys, ["synth", "scan", str(tmp_path / "s"), "--frames", "2", "--kinds", kinds], "--kinds:")
    assert not (tmp_path / "s").exists()
