"""Review of the S17 volume fixes: PLY headers with "end_header" in a comment, blank lines in
an ASCII body, the cost of the ASCII check, pose gaps of keyframe trajectories, and frames of a
recording dropped from poses.txt but not from depth/."""
from __future__ import annotations

import logging
import re

import numpy as np
import pytest

from sitelens.errors import FormatError
from sitelens.io.pointcloud import read_ply_header, read_point_cloud

HEAD = "ply\nformat {fmt} 1.0\ncomment {comment}\nelement vertex {n}\nproperty double x\nproperty double y\n" \
       "property double z\nend_header\n"


def _xyz(n: int = 50) -> np.ndarray:
    return np.random.default_rng(0).uniform(-50, 50, (n, 3)).round(4)


# 3. the header ends at a line that is end_header, and a blank line in an ASCII body is nothing

@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_a_comment_that_holds_end_header_does_not_end_the_header(tmp_path, fmt):
    xyz = _xyz()
    f = tmp_path / "c.ply"
    head = HEAD.format(fmt=fmt, comment="exported by a scanner; end_header comes below", n=len(xyz)).encode()
    body = ("".join("%.4f %.4f %.4f\n" % tuple(p) for p in xyz)).encode() if fmt == "ascii" else xyz.astype("<f8").tobytes()
    f.write_bytes(head + body)
    hdr = read_ply_header(f)
    assert hdr.size == len(head) and hdr.vertices == len(xyz)
    np.testing.assert_allclose(read_point_cloud(f).xyz_m, xyz)


def test_blank_lines_in_an_ascii_body_are_passed_over_as_open3d_does(tmp_path):
    xyz = _xyz()
    rows = ["%.4f %.4f %.4f" % tuple(p) for p in xyz]
    f = tmp_path / "blank.ply"
    body = "\n" + "\n".join(rows[:10]) + "\n\n  \n" + "\r\n".join(rows[10:]) + "\n\n"
    f.write_text(HEAD.format(fmt="ascii", comment="x", n=len(xyz)) + body)
    np.testing.assert_allclose(read_point_cloud(f).xyz_m, xyz)
    # still refused: a short row, a value that is no number, and rows missing (blank lines are no rows)
    for broken, says in ((body.replace(rows[3], rows[3].rsplit(" ", 1)[0]), "vertex 3 has 2 values, the header gives 3"),
                         (body.replace(rows[12], rows[12] + "x"), "vertex 12: z = "),
                         (body.replace(rows[-1], ""), f"truncated: header says {len(xyz)} vertices, read {len(xyz) - 1}")):
        f.write_text(HEAD.format(fmt="ascii", comment="x", n=len(xyz)) + broken)
        with pytest.raises(FormatError, match=says):
            read_point_cloud(f)


# 4. the ASCII body is read by numpy's parser and checked against the header's types

COLOURED = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "property float nx\nproperty uchar red\nend_header\n")


@pytest.mark.parametrize("row, says", [("1 2 3 0 nan", "red = 'nan' is no uchar"),
                                       ("1 2 3 0 255.5", "red = '255.5' is no uchar"),
                                       ("1 2 3 0 300", "red = '300.0' is no uchar"),
                                       ("1 2 3 0 -1", "red = '-1.0' is no uchar"),
                                       ("1 2 3 1e39 7", "nx = '1e+39' is beyond a float's range"),
                                       ("1 2 1e39 0 7", "z = '1e+39' is beyond a float's range")])
def test_a_value_its_type_cannot_hold_is_refused(tmp_path, row, says):
    """Open3D's reader (rply) stops at a colour of 'nan' or 300 and returns memory it never
    wrote for the vertex: finite (6.9e-310), so no later check saw it. A value out of a float's
    range is the same; a double coordinate of 1e39 is fine, a float one is not."""
    f = tmp_path / "c.ply"
    f.write_text(COLOURED + f"0 0 0 0 1\n{row}\n4 5 6 0 2\n")
    with pytest.raises(FormatError, match=re.escape(says)):
        read_point_cloud(f)
    f.write_text(COLOURED + "0 0 0 0 1\n1 2 3 nan 255\n4 5 6 -0.5 2\n")      # a float normal may be NaN
    np.testing.assert_allclose(read_point_cloud(f).xyz_m, [[0, 0, 0], [1, 2, 3], [4, 5, 6]])


def test_nan_normals_are_read_at_once(tmp_path):
    """A cloud with NaN normals (CloudCompare, PCL) took a re-parse of a whole chunk per NaN: 5,000
    rows took 103 s."""
    import time

    xyz = _xyz(20_000)
    f = tmp_path / "n.ply"
    head = ("ply\nformat ascii 1.0\nelement vertex 20000\nproperty double x\nproperty double y\n"
            "property double z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n")
    f.write_text(head + "".join("%.4f %.4f %.4f nan nan nan\n" % tuple(p) for p in xyz))
    t = time.perf_counter()
    np.testing.assert_allclose(read_point_cloud(f).xyz_m, xyz)
    assert time.perf_counter() - t < 30          # not a timing target: the quadratic run took minutes


# 5. a gap of a keyframe trajectory while the camera stood still is bridged; one where it moved is not

def _keyframes(t_end: float, still: tuple[float, float], lost: tuple[float, float]):
    """An ORB-SLAM-like KeyFrameTrajectory: keyframes 0.05–0.45 s apart while the camera moves
    (0.5 m/s along x, turning), none while it stands still over ``still`` or while tracking is
    lost over ``lost`` (it moves on meanwhile)."""
    from scipy.spatial.transform import Rotation

    steps = np.resize([0.1, 0.05, 0.3, 0.1, 0.45, 0.15, 0.05, 0.35], 400)
    t = np.concatenate([[0.0], np.cumsum(steps)])
    t = t[(t <= t_end) & ~((t > still[0]) & (t < still[1])) & ~((t > lost[0]) & (t < lost[1]))]
    t = np.union1d(t, [still[0], still[1], t_end])
    moving = np.minimum(t, still[0]) + np.maximum(t - still[1], 0)      # time spent moving
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3] = 0.5 * moving
    T[:, :3, :3] = Rotation.from_euler("z", 3.0 * moving[:, None], degrees=True).as_matrix()
    return t, T


def test_a_still_spell_of_a_keyframe_trajectory_keeps_its_frames():
    from sitelens.geo.poses import frames_in_pose_gaps

    t, T = _keyframes(20.0, (6.0, 9.0), (14.0, 16.5))
    frames = np.arange(0.0, 20.0, 1 / 30)
    gap, spans, limit = frames_in_pose_gaps(t, frames, 0.5, T)
    assert limit == 0.5 and len(spans) == 1 and spans[0][0] < 14.0 <= 16.5 <= spans[0][1]
    lost = (frames > spans[0][0] + 1e-3) & (frames < spans[0][1] - 1e-3)
    np.testing.assert_array_equal(gap, lost)
    # without the poses, times alone: the still spell is a gap too
    gap, spans, _ = frames_in_pose_gaps(t, frames, 0.5)
    assert len(spans) == 2 and gap[(frames > 6.01) & (frames < 8.99)].all()
    # a regular stream's gap over which the camera moved is lost tracking, as before
    tr = np.arange(0, 20, 0.005)
    Tr = np.tile(np.eye(4), (len(tr), 1, 1))
    Tr[:, 0, 3] = tr
    keep = (tr < 3.0) | (tr > 5.0)
    gap, spans, limit = frames_in_pose_gaps(tr[keep], frames, 0.5, Tr[keep])
    lo, hi = tr[keep][tr[keep] < 3].max() + 1e-3, tr[keep][tr[keep] > 5].min() - 1e-3
    assert limit == 0.5 and np.array_equal(gap, (frames > lo) & (frames < hi)) and gap.sum() > 50
    from sitelens.geo.poses import pose_stream_regular

    assert pose_stream_regular(tr[keep]) and not pose_stream_regular(t)


def test_open_scan_bridges_a_still_spell_and_names_max_pose_gap(scan, caplog):
    from sitelens.io.depth import write_tum_poses
    from sitelens.volume.scan import open_scan

    t, T = _keyframes(22.4, (6.0, 9.0), (14.0, 16.5))
    write_tum_poses(scan / "poses.txt", t, T)
    with caplog.at_level(logging.WARNING):
        s = open_scan(scan)
    said = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "poses.txt" in r.getMessage()]
    assert s.frames == 27 and not np.any((s.timestamps > 14.0) & (s.timestamps < 16.5)), s.timestamps
    assert len(said) == 1 and "3 of 30 depth frames" in said[0] and "--max-pose-gap" in said[0], said


# 6. a recording's depth frame in a gap of its pose stream is left out of the scan, PNG and pose

def test_a_recordings_frames_in_a_pose_gap_lose_their_png_too(tmp_path, caplog):
    """2 fps depth, 0.8 s loss of the 200 Hz pose stream: the frame in the loss had no pose in
    poses.txt but kept its PNG, and open_scan, whose poses.txt came at 2 Hz, bridged it."""
    from sitelens.io.realsense import place_depth_frames

    depth = tmp_path / "depth"
    depth.mkdir()
    stamps = np.arange(0.0, 10.0, 0.5)
    for s in stamps:
        (depth / f"{s:013.6f}.png").write_bytes(b"")
    tp = np.arange(0.7, 10.0, 0.005)
    tp = tp[(tp < 3.1) | (tp > 3.9)]
    Tp = np.tile(np.eye(4), (len(tp), 1, 1))
    Tp[:, 0, 3] = tp
    with caplog.at_level(logging.WARNING, logger="sitelens.io.realsense"):
        t, T = place_depth_frames(tmp_path / "rec.bag", depth, tp, Tp, stamps)
    left = sorted(float(p.stem) for p in depth.iterdir())
    want = [s for s in stamps if s >= 0.65 and s != 3.5]
    np.testing.assert_allclose(t, want)
    np.testing.assert_allclose(left, want)
    np.testing.assert_allclose(T[:, 0, 3], want, atol=1e-9)
    said = [r.getMessage() for r in caplog.records if r.name == "sitelens.io.realsense"]
    assert len(said) == 2 and "rec.bag: 2 of 20 depth frames lie outside" in said[0], said
    assert "rec.bag: 1 of 18 depth frames fall in gaps of the pose stream" in said[1] and "--max-pose-gap" in said[1]
    # a 200 Hz stream never thins out while the camera stands: its gap is lost tracking even
    # where the camera was found again at the same spot (the 10 s loss of the cone, bridged)
    (depth / f"{3.5:013.6f}.png").write_bytes(b"")
    Tp[:, 0, 3] = 1.0
    t, _ = place_depth_frames(tmp_path / "rec.bag", depth, tp, Tp, np.array(want + [3.5]))
    assert 3.5 not in t and not (depth / f"{3.5:013.6f}.png").exists()


def test_a_moving_keyframe_trajectory_with_long_steps_keeps_its_frames():
    """Keyframes up to 1.2 s apart while the camera walks: the limit for an irregular stream had
    become 0.5 s, and 62 % of the frames were dropped as in gaps (before: none)."""
    from sitelens.geo.poses import frames_in_pose_gaps

    steps = np.resize([0.2, 0.4, 0.9, 0.3, 1.2, 0.5, 0.25, 0.7], 60)
    tp = np.concatenate([[0.0], np.cumsum(steps)])
    T = np.tile(np.eye(4), (len(tp), 1, 1))
    T[:, 0, 3] = 0.3 * tp                              # walking at 0.3 m/s
    frames = np.arange(0.0, tp[-1], 1 / 15)
    gap, _, limit = frames_in_pose_gaps(tp, frames, 0.5, T)
    assert limit >= 1.2 and not gap.any()
