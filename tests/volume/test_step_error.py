"""The step term of volume_error_m3: the sideways smear of a tall object's walls by depth noise
along oblique rays, counted where a grid was fused from depth frames (its rays known)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sitelens.synth.scan import make_scene
from sitelens.volume.fusion import FusionConfig, fuse_frames
from sitelens.volume.grid import grid_from_points
from sitelens.volume.measure import STEP_ERROR_SHARE
from sitelens.volume.pipeline import measure_grid
from sitelens.volume.scan import open_scan

from .test_measure import _match, analytic_grid


def _errors(grid):
    _, _, _, objs, _ = measure_grid(grid)
    return objs


def test_walls_add_their_smear_and_slopes_do_not():
    """On the exact heights of a scene, with points scattered 0.1 m vertically (4 a cell) and
    rays of mean tan² θ 0.16 (σ_h = 0.04 m): a box's or cylinder's error grows by about
    STEP_ERROR_SHARE × σ_h × (its height × its perimeter); a pile's slopes (under 45°) add
    next to nothing; without rays (a point cloud) nothing is added."""
    scene = make_scene(7)
    g0 = analytic_grid(scene)
    g0 = replace(g0, var=np.full(g0.z.shape, 0.1 ** 2 / 4), count=np.full(g0.z.shape, 4, np.int32))
    plain = _match(_errors(g0), scene.piles)
    fused = _match(_errors(replace(g0, ray_tan2=0.16)), scene.piles)
    for (p, a), (_, b) in zip(plain, fused):
        assert b.volume_m3 == a.volume_m3
        step = math.sqrt(max(b.volume_error_m3 ** 2 - a.volume_error_m3 ** 2, 0.0))
        if p.kind == "box":
            wall = p.params["H"] * 2 * (p.params["w"] + p.params["l"])
        elif p.kind == "cylinder":
            wall = p.params["H"] * 2 * math.pi * p.params["r"]
        else:
            assert step < 0.002 * p.volume_m3, (p.kind, step)
            continue
        assert step == pytest.approx(STEP_ERROR_SHARE * 0.04 * wall, rel=0.3), p.kind


def test_fusion_records_the_rays_and_a_point_cloud_has_none(small_scan):
    scan_dir, _ = small_scan
    scan = open_scan(scan_dir, need_poses=True)
    fused = fuse_frames(scan, FusionConfig(grid_m=0.1, icp=False))
    intr = scan.intrinsics
    # rays of a 87° × 58° camera looking down: tan² θ between 0 and that of its corner ray (plus tilt)
    corner = (intr.width / 2 / intr.fx) ** 2 + (intr.height / 2 / intr.fy) ** 2
    assert 0.01 < fused.grid.ray_tan2 < corner
    # weighting the steep rays more (ray_power) lowers the mean tan²
    flat = fuse_frames(scan, FusionConfig(grid_m=0.1, icp=False, ray_power=0.0))
    assert fused.grid.ray_tan2 < flat.grid.ray_tan2
    xyz = np.random.default_rng(0).uniform(0, 5, (1000, 3))
    assert grid_from_points(xyz, 0.1).ray_tan2 is None
