"""Bad input: one clear line naming the file and field, exit code 2, nothing half-written."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.io.depth import write_depth_png


@pytest.fixture()
def scan(small_scan, tmp_path):
    dst = tmp_path / "scan"
    shutil.copytree(small_scan[0], dst)
    return dst


def _fails(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("sitelens: error:")
    for n in needles:
        assert n in err, err
    return err


def test_missing_intrinsics(scan, capsys):
    (scan / "intrinsics.json").unlink()
    _fails(capsys, ["volume", str(scan)], "intrinsics.json", "missing")


def test_intrinsics_missing_field(scan, capsys):
    d = json.loads((scan / "intrinsics.json").read_text())
    del d["fx"]
    (scan / "intrinsics.json").write_text(json.dumps(d))
    _fails(capsys, ["volume", str(scan)], "intrinsics.json", "'fx'")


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
    _fails(capsys, ["volume", str(scan), "--fuse"], "imu.csv", "row 41", "NaN")


def test_fuse_with_imu_not_covering_frames(scan, capsys):
    lines = (scan / "imu.csv").read_text().splitlines()
    (scan / "imu.csv").write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    _fails(capsys, ["volume", str(scan), "--fuse"], "imu.csv", "does not cover")


def test_frames_without_timestamps_or_poses(scan, capsys):
    (scan / "poses.txt").unlink()
    for i, f in enumerate(sorted((scan / "depth").glob("*.png"))):
        f.rename(f.with_name(f"frame_{i:04d}.png"))
    _fails(capsys, ["volume", str(scan), "--fuse"], "timestamps")
