"""A real RGB-D frame (TUM, via Open3D's test data; depth scale 5000) read as a one-frame scan."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.io.depth import read_depth_png, write_tum_poses
from sitelens.volume.fusion import FusionConfig, backproject, fuse_frames
from sitelens.volume.scan import open_scan

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "rgbd_tum"
TUM_INTRINSICS = {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5,
                  "depth_scale": 1 / 5000}


def _scan(tmp_path: Path, **override) -> Path:
    root = tmp_path / "tum"
    (root / "depth").mkdir(parents=True)
    shutil.copy(FIXTURE / "TUM_depth.png", root / "depth" / "000000.000000.png")
    (root / "intrinsics.json").write_text(json.dumps({**TUM_INTRINSICS, **override}))
    T = np.eye(4)[None]
    write_tum_poses(root / "poses.txt", np.array([0.0]), T)
    return root


def test_real_frame_reads_with_the_5000_scale(tmp_path):
    scan = open_scan(_scan(tmp_path))
    d = read_depth_png(scan.depth_paths[0])
    assert d.shape == (480, 640) and d.dtype == np.uint16
    z = d[d > 0] * scan.intrinsics.depth_scale
    assert 0.5 < np.median(z) < 4.0 and 0.1 < np.mean(d == 0) < 0.3  # an office at 1–3 m, ~19 % holes


def test_backprojection_matches_open3d_integer_pixel_centres(tmp_path):
    import open3d as o3d

    scan = open_scan(_scan(tmp_path))
    d = read_depth_png(scan.depth_paths[0])
    ours = backproject(d, scan.intrinsics)
    intr = o3d.camera.PinholeCameraIntrinsic(640, 480, 525.0, 525.0, 319.5, 239.5)
    ref = np.asarray(o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(d), intr, depth_scale=5000.0, depth_trunc=1000.0, stride=1).points)
    assert len(ours) == len(ref) == int((d > 0).sum())
    key = lambda p: p[np.lexsort((p[:, 1], p[:, 0], p[:, 2]))]
    assert np.abs(key(ours) - key(ref)).max() < 1e-5


def test_real_frame_fuses_to_a_grid(tmp_path):
    scan = open_scan(_scan(tmp_path))
    f = fuse_frames(scan, FusionConfig(grid_m=0.05, icp=False, min_normal_z=0.0))
    assert f.frames_used == 1 and np.isfinite(f.grid.z).sum() > 500


def test_wrong_scale_on_the_real_frame_is_named(tmp_path):
    with pytest.raises(InputError, match="depth_scale"):
        open_scan(_scan(tmp_path, depth_scale=0.01))  # ×50: a median depth of ~100 m


def test_millimetre_scale_on_the_tum_frame_is_refused_by_fusion(tmp_path):
    """×5 (1/1000 for 1/5000): a median of 12 m opens, but 90 % of the pixels lie past fusion's
    10 m; fusing the rest gave a tilted ground and no objects, silently."""
    scan = open_scan(_scan(tmp_path, depth_scale=0.001))
    with pytest.raises(InputError, match=r"depth_scale' = 0.001 .* 90 % of the valid depth pixels outside .* 0.2–10 m"):
        fuse_frames(scan, FusionConfig(grid_m=0.05, icp=False))
