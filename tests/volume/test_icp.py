"""ICP between neighbouring frames: a known misalignment of one frame is found and removed."""
from __future__ import annotations


import numpy as np
from scipy.spatial.transform import Rotation

from sitelens.io.depth import Intrinsics
from sitelens.synth.scan import build_raycasting_scene, camera_rays, make_scene, render_depth
from sitelens.volume.fusion import FusionConfig, _cloud, backproject, icp_correction


def _frame(rs, intr, rays, T):
    z, _ = render_depth(rs, rays, T)
    units = np.where(np.isfinite(z) & (z < 7), np.round(z / intr.depth_scale), 0).astype(np.uint16)
    return backproject(units, intr, T)


def test_icp_recovers_a_known_frame_offset():
    scene = make_scene(3, site_m=(10.0, 8.0), kinds=("cone", "box", "frustum"), scale=0.8)
    rs = build_raycasting_scene(scene, pile_res_m=0.05)
    intr = Intrinsics(160, 120, 80.0, 80.0, 79.5, 59.5, 0.001)
    rays = camera_rays(intr)
    c = np.mean([p.center_m for p in scene.piles], axis=0)
    T0 = np.eye(4)
    T0[:3, :3] = np.diag([1.0, -1.0, -1.0])  # nadir
    T0[:3, 3] = (c[0], c[1], 6.0)
    T1 = T0.copy()
    T1[:3, 3] += (0.4, 0.2, 0.0)
    target = _cloud(_frame(rs, intr, rays, T0), 0.1, normals=True)
    src = _frame(rs, intr, rays, T1)
    # the second frame placed with a wrong pose: 9 cm off and rotated 0.8° about a tilted axis
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec(np.radians(0.8) * np.array([0.6, 0.0, 0.8])).as_matrix()
    E[:3, 3] = (0.06, -0.05, 0.04)
    src_wrong = src @ E[:3, :3].T + E[:3, 3]
    cfg = FusionConfig(icp_voxel_m=0.1)
    dT = icp_correction(src_wrong, target, cfg)
    assert dT is not None
    fixed = src_wrong @ dT[:3, :3].T + dT[:3, 3]
    before = np.sqrt(np.mean(np.sum((src_wrong - src) ** 2, 1)))
    after = np.sqrt(np.mean(np.sum((fixed - src) ** 2, 1)))
    assert before > 0.08 and after < 0.02, (before, after)
    # an already aligned frame is left alone (no improvement → no correction)
    assert icp_correction(src, target, cfg) is None or np.linalg.norm(icp_correction(src, target, cfg)[:3, 3]) < 0.01
