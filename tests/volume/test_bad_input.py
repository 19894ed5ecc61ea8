"""Bad input: one clear line naming the file and field, exit code 2, nothing half-written."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.io.depth import read_depth_png, write_depth_png
from testutil import cli_fails as _fails


def test_missing_intrinsics(scan, capsys):
    (scan / "intrinsics.json").unlink()
    _fails(capsys, ["volume", str(scan)], "intrinsics.json", "missing")


def test_intrinsics_missing_field(scan, capsys):
    d = json.loads((scan / "intrinsics.json").read_text())
    del d["fx"]
    (scan / "intrinsics.json").write_text(json.dumps(d))
    _fails(capsys, ["volume", str(scan)], "intrinsics.json", "'fx'")


@pytest.mark.parametrize("field, value", [("cx", -500.0), ("cy", 1e6), ("width", 1e300)])
def test_intrinsics_off_the_picture(scan, capsys, field, value):
    """A principal point off the picture, or a width of 1e300 pixels, was taken as given."""
    d = json.loads((scan / "intrinsics.json").read_text())
    d[field] = value
    (scan / "intrinsics.json").write_text(json.dumps(d))
    _fails(capsys, ["volume", str(scan)], "intrinsics.json", f"'{field}'")


def test_depth_in_wrong_units_is_named(scan, capsys):
    d = json.loads((scan / "intrinsics.json").read_text())
    d["depth_scale"] = 0.01  # depth written in mm, declared as cm
    (scan / "intrinsics.json").write_text(json.dumps(d))
    _fails(capsys, ["volume", str(scan)], "depth_scale", "implausible")


def test_frames_of_different_sizes(scan, capsys):
    f = sorted((scan / "depth").glob("*.png"))[7]
    write_depth_png(f, np.full((60, 106), 3000, np.uint16))
    _fails(capsys, ["volume", str(scan)], f.name, "106×60")


def test_all_zero_depth(scan, capsys):
    for f in (scan / "depth").glob("*.png"):
        write_depth_png(f, np.zeros((120, 212), np.uint16))
    _fails(capsys, ["volume", str(scan)], "all zero")


def test_empty_depth_file(scan, capsys):
    f = sorted((scan / "depth").glob("*.png"))[0]
    f.write_bytes(b"")
    _fails(capsys, ["volume", str(scan)], f.name, "not a readable image")


def test_no_depth_frames(scan, capsys):
    shutil.rmtree(scan / "depth")
    _fails(capsys, ["volume", str(scan)], "depth", "no depth frames")


def test_poses_with_nan(scan, capsys):
    lines = (scan / "poses.txt").read_text().splitlines()
    parts = lines[5].split()
    parts[2] = "nan"
    lines[5] = " ".join(parts)
    (scan / "poses.txt").write_text("\n".join(lines) + "\n")
    _fails(capsys, ["volume", str(scan)], "poses.txt:6", "NaN")


@pytest.mark.parametrize("name", ["poses.txt", "imu.csv"])
def test_a_binary_poses_or_sensor_file(scan, capsys, name):
    """A file that is not UTF-8 text was a UnicodeDecodeError traceback."""
    (scan / name).write_bytes(b"\xff\xfe0 0 0 0 0 0 0 1\n")
    _fails(capsys, ["volume", str(scan)] + (["--fuse"] if name != "poses.txt" else []), name, "not a text file")


def test_poses_out_of_order(scan, capsys):
    lines = (scan / "poses.txt").read_text().splitlines()
    lines[4], lines[5] = lines[5], lines[4]
    (scan / "poses.txt").write_text("\n".join(lines) + "\n")
    _fails(capsys, ["volume", str(scan)], "poses.txt", "out of order")


def test_missing_scan_folder(tmp_path, capsys):
    _fails(capsys, ["volume", str(tmp_path / "nope")], "nope", "does not exist")


def test_bad_grid(scan, capsys):
    _fails(capsys, ["volume", str(scan), "--grid", "0"], "--grid")


def test_not_a_bag(tmp_path, capsys):
    f = tmp_path / "flight.bag"
    f.write_bytes(b"this is not a rosbag" * 10)
    _fails(capsys, ["volume", str(f)], "flight.bag")


def test_outputs_not_half_written_on_error(scan, tmp_path, capsys):
    (scan / "intrinsics.json").unlink()
    _fails(capsys, ["volume", str(scan), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_fuse_with_nan_in_imu(scan, capsys):
    lines = (scan / "imu.csv").read_text().splitlines()
    parts = lines[40].split(",")
    parts[3] = "nan"
    lines[40] = ",".join(parts)
    (scan / "imu.csv").write_text("\n".join(lines) + "\n")
    _fails(capsys, ["volume", str(scan), "--fuse"], "imu.csv", "line 41", "NaN")


def test_fuse_with_imu_not_covering_frames(scan, capsys):
    lines = (scan / "imu.csv").read_text().splitlines()
    (scan / "imu.csv").write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    _fails(capsys, ["volume", str(scan), "--fuse"], "imu.csv", "does not cover")


def test_frames_without_timestamps_or_poses(scan, capsys):
    (scan / "poses.txt").unlink()
    for i, f in enumerate(sorted((scan / "depth").glob("*.png"))):
        f.rename(f.with_name(f"frame_{i:04d}.png"))
    _fails(capsys, ["volume", str(scan), "--fuse"], "timestamps")


def _far(f, depth_units=12000):
    """Every valid pixel of frame ``f`` at 12 m: plausible to open, beyond fusion's 10 m."""
    d = read_depth_png(f)
    d[d > 0] = depth_units
    write_depth_png(f, d)


@pytest.mark.parametrize("icp", [True, False])
def test_frame_beyond_the_fusion_range_is_skipped(scan, capsys, caplog, icp):
    _far(sorted((scan / "depth").glob("*.png"))[12])
    argv = ["volume", str(scan), "--json"] + ([] if icp else ["--no-icp"])
    assert main(argv) == 0  # was Open3D's "No normals in the PointCloud" from an empty ICP target
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == 29 and doc["frames_out_of_range"] == 1 and len(doc["objects"]) == 3
    assert "1 of 30 depth frames have no depth in the fused range 0.2–10 m" in caplog.text


def test_most_frames_beyond_the_fusion_range_is_warned_not_refused(scan, capsys, caplog):
    """Between refusing (a wrong depth_scale puts nearly all depth out of range) and silence: an
    oblique flight can see past the range too, so 60 % out of range is said, and measured."""
    for f in sorted((scan / "depth").glob("*.png"))[:18]:
        _far(f)
    assert main(["volume", str(scan), "--json", "--no-icp"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames_out_of_range"] == 18
    assert "field 'depth_scale'" in caplog.text and "60 % of the valid depth pixels" in caplog.text


@pytest.mark.parametrize("icp", [True, False])
def test_every_frame_beyond_the_fusion_range(scan, capsys, icp):
    for f in (scan / "depth").glob("*.png"):
        _far(f)
    _fails(capsys, ["volume", str(scan)] + ([] if icp else ["--no-icp"]),
           str(scan / "intrinsics.json"), "depth_scale", "0.2–10 m", "100 %")


def test_numbered_frames_pair_with_poses_in_number_order(scan):
    from sitelens.volume.scan import open_scan

    before = open_scan(scan)
    for i, f in enumerate(before.depth_paths):
        f.rename(f.with_name(f"frame{i}.png"))  # frame1, frame10, frame11, … frame2 as text
    after = open_scan(scan)
    assert [p.name for p in after.depth_paths] == [f"frame{i}.png" for i in range(30)]
    assert np.allclose(after.world_from_cam, before.world_from_cam, atol=1e-6)  # poses.txt rows, in order


@pytest.mark.parametrize("names,needle", [(("a.png", "b.png"), "without a frame number"),
                                          (("left1.png", "right2.png"), "differ in more than their numbers"),
                                          (("f1.png", "f01.png"), "the same frame number")])
def test_frame_names_without_an_order_are_refused(scan, capsys, names, needle):
    frames = sorted((scan / "depth").glob("*.png"))
    for f in frames[2:]:
        f.unlink()
    for f, n in zip(frames, names):
        f.rename(f.with_name(n))
    (scan / "poses.txt").write_text("\n".join((scan / "poses.txt").read_text().splitlines()[:3]) + "\n")
    _fails(capsys, ["volume", str(scan)], needle)


@pytest.mark.parametrize("grid", ["nan", "inf", "-0.1", "6"])
def test_grid_not_a_finite_size(scan, capsys, grid):
    _fails(capsys, ["volume", str(scan), "--grid", grid], "--grid", grid)


def test_grid_nan_on_a_point_cloud(tmp_path, capsys):
    from sitelens.io.pointcloud import write_ply

    write_ply(tmp_path / "c.ply", np.random.default_rng(0).uniform(0, 10, (2000, 3)))
    _fails(capsys, ["volume", str(tmp_path / "c.ply"), "--grid", "nan"], "--grid", "nan")


def test_grid_with_too_many_cells_is_refused_before_allocating(tmp_path, capsys):
    from sitelens.io.pointcloud import write_ply

    xy = np.random.default_rng(0).uniform(0, 20_000, (2000, 2))  # 20 km square at 0.1 m: 40 000 M cells
    write_ply(tmp_path / "wide.ply", np.column_stack([xy, np.zeros(2000)]))
    _fails(capsys, ["volume", str(tmp_path / "wide.ply"), "--grid", "0.1"], "wide.ply", "grid cells",
           "use --grid 4 or larger")


def test_growing_fusion_grid_is_refused_past_the_limit():
    from sitelens.errors import InputError
    from sitelens.volume.grid import GridAccumulator

    acc = GridAccumulator(0.1, pad_cells=0, label="scanX", max_cells=10_000)
    acc.add(np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 0.0]]))  # 51 × 51 cells
    with pytest.raises(InputError, match=r"scanX: .* needs .* grid cells"):
        acc.add(np.array([[50.0, 50.0, 0.0]]))  # a frame placed far away: 501 × 501
    assert acc.sw.shape == (51, 51)


def test_fuse_with_zero_quaternion_in_tracking(scan, capsys):
    lines = (scan / "tracking.csv").read_text().splitlines()
    parts = lines[5].split(",")
    parts[4:8] = ["0", "0", "0", "0"]
    lines[5] = ",".join(parts)
    (scan / "tracking.csv").write_text("\n".join(lines) + "\n")
    _fails(capsys, ["volume", str(scan), "--fuse"], "tracking.csv", "row 6", "not unit length")


def test_no_point_on_a_flat_enough_surface(small_scan):
    from sitelens.errors import InputError
    from sitelens.volume.fusion import FusionConfig, fuse_frames
    from sitelens.volume.scan import open_scan

    # every point fails the wall filter: was ValueError "no points were accumulated" (grid.py)
    with pytest.raises(InputError, match=r"no depth point of 30 frames in the fused range 0.2–10 m"):
        fuse_frames(open_scan(small_scan[0]), FusionConfig(icp=False, min_normal_z=1.1))


def test_out_in_the_scans_depth_frames_is_refused(scan, capsys):
    """--out SCAN/depth wrote height_map.png among the depth frames, and every later run of the
    scan failed on it ("a depth file name without a frame number")."""
    before = sorted(p.name for p in (scan / "depth").iterdir())
    _fails(capsys, ["volume", str(scan), "--out", str(scan / "depth")], "--out:", "depth frames")
    _fails(capsys, ["volume", str(scan), "--out", str(scan / "depth" / "x")], "--out:", "depth frames")
    assert sorted(p.name for p in (scan / "depth").iterdir()) == before


def test_out_over_the_input_cloud_and_scan_options_on_a_cloud(tmp_path, capsys):
    """volume pc/segmented.ply --out pc replaced the input cloud with its result; --fuse and
    --no-icp on a cloud were accepted and did nothing."""
    from sitelens.io.pointcloud import write_ply

    rng = np.random.default_rng(0)
    pc = tmp_path / "pc"
    pc.mkdir()
    cloud = pc / "segmented.ply"
    write_ply(cloud, np.column_stack([rng.uniform(0, 5, (2000, 2)), rng.normal(0, 0.01, 2000)]))
    kept = cloud.read_bytes()
    _fails(capsys, ["volume", str(cloud), "--out", str(pc)], "--out:", "over the input")
    assert cloud.read_bytes() == kept and sorted(p.name for p in pc.iterdir()) == ["segmented.ply"]
    for opt in ("--fuse", "--no-icp"):
        _fails(capsys, ["volume", str(cloud), opt], f"{opt}: only for a depth scan or a recording")


def test_a_file_of_the_scan_given_for_the_scan(scan, capsys):
    """'scan folder does not exist' was said of scan/poses.txt, which exists."""
    _fails(capsys, ["volume", str(scan / "poses.txt")], "poses.txt: a file, not a scan folder")


@pytest.mark.parametrize("digits", [401, 5000])
def test_intrinsics_with_an_integer_too_large_for_a_float(scan, capsys, digits):
    """math.isfinite(10**400) raised OverflowError, and json.loads a ValueError past 4300 digits:
    tracebacks."""
    text = (scan / "intrinsics.json").read_text()
    d = json.loads(text)
    (scan / "intrinsics.json").write_text(text.replace(json.dumps(d["fx"]), "1" + "0" * (digits - 1), 1))
    msg = _fails(capsys, ["volume", str(scan)], "intrinsics.json")
    assert ("'fx' must be a finite number" in msg if digits < 4300 else "JSON sitelens does not read" in msg), msg
    assert len(msg) < 400
