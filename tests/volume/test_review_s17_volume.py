"""Review S17 (volume): pose and tracking gaps, truncated PLYs, LAS noise, SIGTERM, interpolated
and partial objects shown, the ground plane's tilt, inlier share, precision and source, a tiny
--grid, the height map's size."""
from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import FormatError, InputError
from sitelens.io.pointcloud import read_point_cloud, write_ply
from testutil import cli_fails as _fails


def _warnings(caplog, needle: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and needle in r.getMessage()]


def _cone(rng, R=3.0, H=2.0, c=(500010.0, 4000010.0), side=30.0, density=100, at=(0.0, 0.0)):
    """A cone (radius R, height H, metres) at ``c`` + ``at`` on a gently tilted plane, sampled
    uniformly over a ``side`` square around ``c``; its volume."""
    n = int(side * side * density)
    xy = rng.uniform(0, side, (n, 2)) + np.array(c) - side / 2
    r = np.hypot(xy[:, 0] - c[0] - at[0], xy[:, 1] - c[1] - at[1])
    z = 100 + 0.02 * (xy[:, 0] - c[0]) + H * np.clip(1 - r / R, 0, None) + rng.normal(0, 0.01, n)
    return np.column_stack([xy, z]), math.pi * R * R * H / 3


# 1. gaps in poses.txt / tracking.csv: the frames in them are left out, said once

def _drop_rows(path: Path, t0: float, t1: float, header: int) -> int:
    lines = path.read_text().splitlines()
    keep = lines[:header] + [ln for ln in lines[header:] if not t0 < float(ln.split(",")[0].split()[0]) < t1]
    path.write_text("\n".join(keep) + "\n")
    return len(lines) - len(keep)


def test_frames_in_a_gap_of_the_poses_are_left_out_with_one_warning(scan, caplog):
    from sitelens.volume.scan import open_scan

    assert _drop_rows(scan / "poses.txt", 6.0, 14.0, 1) == 11   # 11 of the 30 poses (0.77 s apart)
    with caplog.at_level(logging.WARNING):
        s = open_scan(scan)
    assert s.frames == 19 and len(s.world_from_cam) == 19
    assert not np.any((s.timestamps > 6.0) & (s.timestamps < 14.0))
    said = _warnings(caplog, "poses.txt")
    assert len(said) == 1 and "11 of 30 depth frames" in said[0] and "5.392–14.637 s" in said[0], said


def test_every_frame_in_a_gap_of_the_poses_is_refused(scan, capsys):
    """Poses only just before the first frame and just after the last (each within the 0.05 s
    the coverage check allows): no frame has a pose near it."""
    lines = (scan / "poses.txt").read_text().splitlines()
    first, last = lines[1].split(), lines[-1].split()
    t_end = float(last[0])
    rows = [" ".join([f"{t:.6f}"] + first[1:]) for t in (-0.045, -0.04, -0.035)]
    rows += [" ".join([f"{t_end + d:.6f}"] + last[1:]) for d in (0.035, 0.04, 0.045)]
    (scan / "poses.txt").write_text(lines[0] + "\n" + "\n".join(rows) + "\n")
    _fails(capsys, ["volume", str(scan)], "poses.txt", "every depth frame falls in a gap of the poses")


def test_max_pose_gap_option_is_checked(scan, capsys):
    _fails(capsys, ["volume", str(scan), "--max-pose-gap", "-1"], "--max-pose-gap")


def test_frames_in_a_gap_of_the_tracking_data_are_left_out(scan, caplog):
    """--fuse: over a gap of tracking.csv the EKF had the IMU alone (a 10 s loss drifts metres)."""
    from sitelens.volume.pipeline import measure_scan

    assert _drop_rows(scan / "tracking.csv", 6.0, 14.0, 1) > 200
    with caplog.at_level(logging.WARNING):
        r = measure_scan(scan, grid_m=0.10, fuse=True, icp=False)
    assert r.extra["ekf"]["frames_in_tracking_gaps"] == 11 and r.frames <= 19
    said = _warnings(caplog, "tracking.csv")
    assert len(said) == 1 and "11 of 30 depth frames" in said[0], said


def test_recording_pose_stream_gap_leaves_its_frames_without_a_pose():
    """bag_to_scan interpolated the pose stream over any gap before writing poses.txt."""
    from sitelens.io.realsense import frame_poses

    tp = np.arange(0, 10, 0.005)
    tp = tp[(tp < 3.0) | (tp > 5.0)]                  # a 2 s loss of the 200 Hz pose stream
    Tp = np.tile(np.eye(4), (len(tp), 1, 1))
    Tp[:, 0, 3] = tp
    stamps = np.arange(0, 9.9, 1 / 30)
    t, T = frame_poses(tp, Tp, stamps)
    lo, hi = tp[tp < 3].max() + 1e-3, tp[tp > 5].min() - 1e-3
    assert len(t) == len(T) == np.sum((stamps <= lo) | (stamps >= hi)) and not np.any((t > lo) & (t < hi))
    np.testing.assert_allclose(T[:, 0, 3], t, atol=1e-9)


def test_recording_depth_frames_outside_the_pose_stream_have_no_pose():
    """Depth frames before the pose stream started (or after it stopped) were clipped to its
    first (last) pose: placed where the camera was not, with poses.txt written at their times
    so that no later check could see it."""
    from sitelens.io.realsense import POSE_SPAN_TOLERANCE_S, outside_pose_span

    tp = np.arange(1.0, 8.0, 0.005)                   # the tracking camera started 1 s late, stopped at 8 s
    stamps = np.arange(0, 9.9, 1 / 30)
    out = outside_pose_span(tp, stamps)
    assert np.array_equal(out, (stamps < 1.0 - POSE_SPAN_TOLERANCE_S) | (stamps > tp[-1] + POSE_SPAN_TOLERANCE_S))
    assert 25 <= out[:40].sum() <= 30 and out[-10:].all() and not out[40:230].any()


# 2. a truncated or damaged PLY is refused, not measured in part

@pytest.mark.parametrize("how, needle", [("binary", "truncated: header says 2000 vertices, read 996"),
                                         ("ascii", "truncated: header says 2000 vertices, read 1000"),
                                         ("ascii-bad", "vertex 7: y = 'abc' is not a number"),
                                         ("ascii-nan", "vertex 7: y = 'nan' is not a finite number")])
def test_truncated_or_damaged_ply_is_refused(tmp_path, capsys, how, needle):
    import open3d as o3d

    xyz, _ = _cone(np.random.default_rng(0), side=10, density=20)
    xyz = xyz[:2000]
    f = tmp_path / "c.ply"
    if how == "binary":
        write_ply(f, xyz)
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])
    else:
        o3d.io.write_point_cloud(str(f), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)), write_ascii=True)
        head, body = f.read_text().split("end_header\n")
        rows = body.splitlines()
        if how == "ascii":
            rows = rows[:1000] + [rows[1000][:5]]       # cut off in the middle of a line
        else:
            rows[7] = "1.0 " + ("abc" if how == "ascii-bad" else "nan") + " 2.0"
        f.write_text(head + "end_header\n" + "\n".join(rows) + "\n")
    with pytest.raises(FormatError, match=needle):
        read_point_cloud(f)
    _fails(capsys, ["volume", str(f)], "c.ply", needle)


def test_whole_ply_mesh_is_read(tmp_path):
    """A PLY with a face element after its vertices (a mesh) is read for its vertices."""
    xyz = np.random.default_rng(0).uniform(0, 1, (10, 3))
    body = "".join(f"{x} {y} {z}\n" for x, y, z in xyz) + "3 0 1 2\n"
    (tmp_path / "m.ply").write_text("ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                    "end_header\n" + body)
    assert len(read_point_cloud(tmp_path / "m.ply").xyz_m) == 10


# 3. LAS noise (classes 7 and 18) and withheld points are left out

def _las(path: Path, xyz: np.ndarray, cls: np.ndarray, withheld: np.ndarray) -> Path:
    import laspy

    h = laspy.LasHeader(point_format=6, version="1.4")
    h.offsets = np.floor(xyz.min(0))
    h.scales = [0.001, 0.001, 0.001]
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz.T
    las.classification = cls
    las.withheld = withheld
    las.write(str(path))
    return path


def test_las_noise_and_withheld_points_are_left_out(tmp_path, caplog):
    from sitelens.volume.pipeline import measure_point_cloud

    rng = np.random.default_rng(2)
    xyz, vol = _cone(rng, side=16, density=100)
    n = len(xyz)
    cls = np.full(n, 2, np.uint8)
    held = np.zeros(n, bool)
    bad = rng.choice(n, 300, replace=False)     # spikes 30 m up and 20 m down, in the cone's flat ground
    noisy = xyz.copy()
    noisy[bad[:100], 2] += 30.0
    cls[bad[:100]] = 18
    noisy[bad[100:200], 2] -= 20.0
    cls[bad[100:200]] = 7
    noisy[bad[200:], 2] += 10.0
    held[bad[200:]] = True
    ok = np.ones(n, bool)
    ok[bad] = False
    clean = measure_point_cloud(_las(tmp_path / "clean.las", xyz[ok], np.full(ok.sum(), 2, np.uint8),
                                     np.zeros(ok.sum(), bool)), grid_m=0.2)
    with caplog.at_level(logging.WARNING):
        r = measure_point_cloud(_las(tmp_path / "noisy.las", noisy, cls, held), grid_m=0.2)
    assert r.extra["points"] == n - 300
    assert [o.volume_m3 for o in r.objects] == pytest.approx([o.volume_m3 for o in clean.objects], rel=1e-9)
    assert r.objects[0].volume_m3 == pytest.approx(vol, rel=0.05)
    said = _warnings(caplog, "left out")
    assert len(said) == 1 and "200 noise points" in said[0] and "100 withheld points" in said[0], said


# 4. SIGTERM while the outputs are written leaves no temp folder

def test_sigterm_while_writing_the_outputs_leaves_no_temp_folder(small_scan, tmp_path):
    """``sitelens volume`` ran without ``sigterm_raises``: SIGTERM killed it and left .volume-XXXX."""
    out = tmp_path / "out"
    code = ("import os, signal, sys, time\n"
            "import sitelens.volume.report as rep\n"
            "def png(result, path, dpi=110):\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(30)\n"
            "rep.write_height_map_png = png\n"
            "from sitelens.cli import run\n"
            "sys.argv = ['sitelens', 'volume', sys.argv[1], '--no-icp', '--out', sys.argv[2]]\n"
            "run()\n")
    p = subprocess.run([sys.executable, "-c", code, str(small_scan[0]), str(out)], capture_output=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    err = p.stderr.decode(errors="replace")
    assert p.returncode == 143 and err.strip().splitlines()[-1] == "sitelens: terminated", (p.returncode, err[-800:])
    assert "Traceback" not in err
    assert not out.exists() or not list(out.iterdir()), list(out.iterdir())


# 5. and 8. interpolated and partial objects are said where the volume is shown

def _annotations(monkeypatch) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.axes import Axes

    said: list[str] = []
    real = Axes.annotate
    monkeypatch.setattr(Axes, "annotate", lambda self, text, *a, **k: said.append(text) or real(self, text, *a, **k))
    return said


def test_a_largely_interpolated_object_says_so(tmp_path, capsys, monkeypatch):
    xyz, _ = _cone(np.random.default_rng(3), side=16, density=100)
    c = np.array([500010.0, 4000010.0])
    hole = (np.hypot(*(xyz[:, :2] - c - [1.2, 0]).T) < 1.0) | (np.hypot(*(xyz[:, :2] - c + [1.2, 0]).T) < 1.0)
    write_ply(tmp_path / "holes.ply", xyz[~hole])
    said = _annotations(monkeypatch)
    assert main(["volume", str(tmp_path / "holes.ply"), "--grid", "0.2", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "o" / "volume.json").read_text())
    f = doc["objects"][0]["filled_fraction"]
    assert f > 0.10
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("#"))
    assert f"({100 * f:.0f} % of its area interpolated: the ± covers measured cells only)" in line, out
    assert any(f"{100 * f:.0f} % interpolated" in t for t in said), said


def test_partial_objects_are_marked_or_counted(tmp_path, capsys, monkeypatch):
    """An object cut by the scan's edge: with --keep-partial marked partial on stdout and in the
    picture; without it, the line says one was left out and that --keep-partial keeps it."""
    rng = np.random.default_rng(4)
    xyz, _ = _cone(rng, side=16, density=100, at=(-7.0, 0.0))        # its centre 1 m inside the edge
    write_ply(tmp_path / "edge.ply", xyz)
    assert main(["volume", str(tmp_path / "edge.ply"), "--grid", "0.2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("0 objects") and "1 object cut by the scan's edge left out" in out
    assert "--keep-partial keeps" in out, out
    said = _annotations(monkeypatch)
    assert main(["volume", str(tmp_path / "edge.ply"), "--grid", "0.2", "--keep-partial",
                 "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("#"))
    assert "(partial: cut by the scan's edge)" in line and "left out" not in out, out
    assert any("partial" in t for t in said), said


# 6. and 10. the ground plane: its tilt after the refit, a low inlier share, the source named

@pytest.mark.parametrize("method", ["mlesac", "ransac"])
def test_a_strip_refit_to_a_wall_is_no_ground(method):
    """A strip 0.1 m wide (one grid cell) with heights over 0.3 m: the near-horizontal hypothesis'
    inliers refit to a vertical plane (normal [-0.999999, -0.0002, 0.0014]), taken for ground."""
    from sitelens.volume.ground import fit_ground_plane

    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 0.1, 5000), rng.uniform(0, 10, 5000), rng.uniform(0, 0.3, 5000)])
    with pytest.raises(InputError, match="ground plane: no near-horizontal plane"):
        fit_ground_plane(pts, method=method)


def test_a_cloud_that_is_all_heap_is_warned_of(tmp_path, caplog):
    from sitelens.volume.pipeline import measure_point_cloud

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 30, (30 * 30 * 30, 2))
    z = 100 + 4 * np.clip(1 - np.hypot(xy[:, 0] - 15, xy[:, 1] - 15) / 22, 0, None)   # one cone filling it
    write_ply(tmp_path / "heap.ply", np.column_stack([xy, z + rng.normal(0, 0.01, len(z))]))
    with caplog.at_level(logging.WARNING):
        r = measure_point_cloud(tmp_path / "heap.ply", grid_m=0.25)
    assert r.ground.inliers < 0.25
    said = _warnings(caplog, "heap.ply: ground plane")
    assert len(said) == 1 and "little flat ground" in said[0], said


def test_a_cone_on_flat_ground_is_not_warned_of(tmp_path, caplog):
    from sitelens.volume.pipeline import measure_point_cloud

    write_ply(tmp_path / "c.ply", _cone(np.random.default_rng(0), side=16)[0])
    with caplog.at_level(logging.WARNING):
        measure_point_cloud(tmp_path / "c.ply", grid_m=0.2)
    assert not _warnings(caplog, "ground plane")


def test_ground_plane_errors_name_the_source(tmp_path, capsys):
    """All 1000 points in one cell: "ground plane: need at least 3 points, got 1" named no file."""
    xyz = np.random.default_rng(0).uniform(0, 0.05, (1000, 3))
    write_ply(tmp_path / "dot.ply", xyz)
    _fails(capsys, ["volume", str(tmp_path / "dot.ply"), "--grid", "0.1"], "dot.ply: ground plane: need at least 3")
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(0, 0.1, 5000), rng.uniform(0, 10, 5000), rng.uniform(0, 10, 5000)])
    with pytest.raises(InputError, match="wall.ply: ground plane: no near-horizontal plane"):
        from sitelens.volume.ground import fit_ground_plane
        fit_ground_plane(wall, label="wall.ply")


# 7. ground_plane in volume.json keeps its precision far from the origin

def test_ground_plane_json_is_right_to_a_millimetre_kilometres_out():
    from sitelens.volume.ground import GroundPlane
    from sitelens.volume.pipeline import VolumeResult

    n = np.array([0.0123456789, -0.0234567891, 1.0])
    n /= np.linalg.norm(n)
    plane = np.array([*n, -n @ np.array([0.0, 0.0, 123.4567891])])
    r = VolumeResult((), GroundPlane(plane, 0.9, 0.01, 0.15, "mlesac"), 0, {}, SimpleNamespace(cell=1.0), None, "x")
    got = np.array(json.loads(json.dumps(r.to_json()))["ground_plane"])
    for x, y in [(3000.0, 2500.0), (-4000.0, 1000.0)]:
        z = -(plane[0] * x + plane[1] * y + plane[3]) / plane[2]
        z_json = -(got[0] * x + got[1] * y + got[3]) / got[2]
        assert abs(z_json - z) < 1e-3, (x, y, z_json - z)


# 9. a tiny --grid

@pytest.mark.parametrize("grid", ["1e-300", "0.0001"])
def test_a_tiny_grid_is_refused_naming_it(tmp_path, scan, capsys, grid):
    write_ply(tmp_path / "c.ply", np.random.default_rng(0).uniform(0, 10, (2000, 3)))
    _fails(capsys, ["volume", str(tmp_path / "c.ply"), "--grid", grid], "--grid", grid)
    _fails(capsys, ["volume", str(scan), "--grid", grid], "--grid", grid)


def test_grid_from_points_too_fine_is_an_input_error():
    from sitelens.volume.grid import grid_from_points

    with pytest.raises(InputError, match="strip.ply: --grid 1e-300 m is too fine"):
        grid_from_points(np.array([[0.0, 0, 0], [10.0, 10, 1]]), 1e-300, label="strip.ply")


# 11. the height map picture stays a bounded size

def test_height_map_of_a_long_strip_is_bounded(tmp_path):
    from PIL import Image

    from sitelens.volume.pipeline import measure_point_cloud
    from sitelens.volume.report import write_height_map_png

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 1, (20000, 2)) * [4.0, 150.0]
    z = 10 + 1.5 * np.clip(1 - np.hypot(xy[:, 0] - 2, xy[:, 1] - 75) / 1.5, 0, None)
    write_ply(tmp_path / "strip.ply", np.column_stack([xy, z]))
    r = measure_point_cloud(tmp_path / "strip.ply", grid_m=0.25)
    assert r.grid.shape[0] > 30 * r.grid.shape[1]
    with Image.open(write_height_map_png(r, tmp_path / "h.png")) as im:
        w, h = im.size
    assert max(w, h) <= 4000 and h > 2 * w, (w, h)
