"""Audit S16 (volume): numbered depth files, damaged and geographic LAS/LAZ, recordings' paths,
all-or-nothing --out, tracking.csv coverage, the synth scan help."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import FormatError, InputError
from sitelens.io.depth import frame_timestamp, read_tum_poses
from testutil import cli_fails as _fails


# 1. depth files named by plain integers are frame numbers, not seconds

def _number_frames(scan: Path) -> None:
    for i, f in enumerate(sorted((scan / "depth").glob("*.png"))):
        f.rename(f.with_name(f"{i:06d}.png"))


def test_integer_names_are_frame_numbers_not_seconds():
    assert frame_timestamp(Path("000012.png")) is None
    assert frame_timestamp(Path("000012.345678.png")) == pytest.approx(12.345678)
    assert frame_timestamp(Path("1305031102.175304.png")) == pytest.approx(1305031102.175304)


def test_integer_named_frames_pair_with_poses_in_number_order(scan):
    from sitelens.volume.scan import open_scan

    before = open_scan(scan)
    _number_frames(scan)
    after = open_scan(scan)
    assert [p.name for p in after.depth_paths] == [f"{i:06d}.png" for i in range(30)]
    tp, Tp = read_tum_poses(scan / "poses.txt")
    # frame n gets poses.txt row n (it got the pose at n seconds)
    assert np.allclose(after.world_from_cam, Tp, atol=1e-9)
    assert np.allclose(after.world_from_cam, before.world_from_cam, atol=1e-6)
    assert np.allclose(after.timestamps, tp)


def test_integer_named_frames_with_other_pose_count_are_refused(scan, capsys):
    _number_frames(scan)
    lines = (scan / "poses.txt").read_text().splitlines()
    (scan / "poses.txt").write_text("\n".join(lines[:-3]) + "\n")
    _fails(capsys, ["volume", str(scan)], "poses.txt", "27 poses for 30 depth frames", "000000.png",
           "frame numbers, not timestamps", "decimal point")


def test_integer_named_frames_without_poses_are_refused(scan, capsys):
    _number_frames(scan)
    (scan / "poses.txt").unlink()
    _fails(capsys, ["volume", str(scan), "--fuse"], "timestamps", "decimal point", "frame number")


# 2. a truncated .laz

def _las(path: Path, xyz: np.ndarray, epsg: int | None, scales=(0.001, 0.001, 0.001)) -> Path:
    import laspy
    import pyproj

    h = laspy.LasHeader(point_format=3, version="1.4")
    h.offsets = np.floor(xyz.min(0))
    h.scales = list(scales)
    if epsg:
        h.add_crs(pyproj.CRS.from_epsg(epsg))
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz.T
    las.write(str(path))
    return path


def test_truncated_laz_is_one_line(tmp_path, capsys, caplog):
    import logging

    from sitelens.io.pointcloud import read_point_cloud

    pytest.importorskip("lazrs")
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 30, (200_000, 2)) + 500000, rng.uniform(100, 101, 200_000)])
    full = _las(tmp_path / "full.laz", xyz, 32633)
    data = full.read_bytes()
    (tmp_path / "trunc.laz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="trunc.laz: not a readable LAS/LAZ file"):
        read_point_cloud(tmp_path / "trunc.laz")
    _fails(capsys, ["volume", str(tmp_path / "trunc.laz")], "trunc.laz", "not a readable LAS/LAZ file")
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]  # laspy's own line, before ours


def test_truncated_las_is_refused_not_measured_in_part(tmp_path, capsys):
    """laspy reads a short uncompressed LAS to its end and only logs the shortfall (an ERROR record
    the .laz filter above hides): the cloud would be measured in part, exit 0."""
    from sitelens.io.pointcloud import read_point_cloud

    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 30, (1000, 2)) + 500000, rng.uniform(100, 101, 1000)])
    full = _las(tmp_path / "full.las", xyz, 32633)
    data = full.read_bytes()
    (tmp_path / "short.las").write_bytes(data[: len(data) - 100 * 34])   # the last 100 records (format 3: 34 B)
    with pytest.raises(FormatError, match=r"short.las: truncated: holds 900 of the 1000 points its header gives"):
        read_point_cloud(tmp_path / "short.las")
    _fails(capsys, ["volume", str(tmp_path / "short.las")], "short.las: truncated")
    assert len(read_point_cloud(full).xyz_m) == 1000


# 3. a LAS in a geographic CRS (degrees)

def test_geographic_las_is_refused(tmp_path, capsys):
    rng = np.random.default_rng(0)
    n = 20000
    x, y = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    z = 100 + np.clip(2 * (1 - np.hypot(x - 20, y - 20) / 5), 0, None)
    lonlat = np.column_stack([7.0 + x / (111320.0 * np.cos(np.radians(45.0))), 45.0 + y / 111132.0, z])
    f = _las(tmp_path / "geo.las", lonlat, 4326, scales=(1e-8, 1e-8, 0.001))
    _fails(capsys, ["volume", str(f)],
           f"{f}: CRS WGS 84 is geographic (degrees); reproject it to a projected CRS in metres or feet")


# 4. a recording's source and errors name the recording, not the deleted temp folder

def _fake_recording(monkeypatch, tmp_path: Path, scan: Path, drop: tuple[str, ...] = ()) -> Path:
    """``rec.db3`` whose conversion (``bag_to_scan``) gives a copy of ``scan`` less ``drop``: what
    a recording with depth and pose streams converts to (pyrealsense2 cannot record poses here)."""
    import sitelens.io.realsense as rsmod

    def bag_to_scan(bag, out, **kw):
        shutil.copytree(scan, out)
        for name in drop:
            (Path(out) / name).unlink()
        return Path(out)

    monkeypatch.setattr(rsmod, "bag_to_scan", bag_to_scan)
    rec = tmp_path / "rec.db3"
    rec.write_bytes(b"recording")
    return rec


def test_recording_source_is_the_recording(scan, tmp_path, monkeypatch, capsys):
    rec = _fake_recording(monkeypatch, tmp_path, scan, drop=("imu.csv", "tracking.csv", "gnss.csv"))
    out = tmp_path / "out"
    assert main(["volume", str(rec), "--json", "--no-icp", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["source"] == str(rec)
    assert json.loads((out / "volume.json").read_text())["source"] == str(rec)


def test_fuse_on_a_recording_names_the_recording(scan, tmp_path, monkeypatch, capsys):
    rec = _fake_recording(monkeypatch, tmp_path, scan, drop=("imu.csv", "tracking.csv", "gnss.csv"))
    err = _fails(capsys, ["volume", str(rec), "--fuse"], f"{rec}:", "carries no imu.csv or tracking.csv")
    assert "sitelens-bag-" not in err


def test_error_inside_a_recording_names_the_recording(scan, tmp_path, monkeypatch, capsys):
    d = json.loads((scan / "intrinsics.json").read_text())
    d["depth_scale"] = 0.01  # a median depth of tens of metres: refused, naming intrinsics.json
    (scan / "intrinsics.json").write_text(json.dumps(d))
    rec = _fake_recording(monkeypatch, tmp_path, scan)
    err = _fails(capsys, ["volume", str(rec), "--no-icp"], f"{rec} (converted: intrinsics.json)", "depth_scale")
    assert "sitelens-bag-" not in err


def test_conversion_failing_to_write_names_the_recording(tmp_path, monkeypatch, capsys):
    """A disk filling while the recording's depth frames are written: the error names the
    recording and the converted file, not the temp folder deleted by then."""
    import sitelens.io.realsense as rsmod

    def bag_to_scan(bag, out, **kw):
        (Path(out) / "depth").mkdir(parents=True)
        raise OSError(28, "No space left on device", str(Path(out) / "depth" / "000000.033000.png"))

    monkeypatch.setattr(rsmod, "bag_to_scan", bag_to_scan)
    rec = tmp_path / "rec.bag"
    rec.write_bytes(b"recording")
    err = _fails(capsys, ["volume", str(rec)],
                 f"{rec} (converted: depth/000000.033000.png): No space left on device")
    assert "sitelens-bag-" not in err


# 5. --out is all or nothing

def _old_outputs(out: Path) -> dict[str, bytes]:
    out.mkdir()
    old = {"volume.json": b'{"old": 1}', "height_map.png": b"old png", "segmented.ply": b"old ply"}
    for n, b in old.items():
        (out / n).write_bytes(b)
    (out / "notes.txt").write_text("the user's")
    return old


def test_out_with_a_folder_in_the_way_is_refused_untouched(scan, tmp_path, capsys):
    out = tmp_path / "out"
    old = _old_outputs(out)
    (out / "segmented.ply").unlink()
    (out / "segmented.ply" / "x").mkdir(parents=True)
    del old["segmented.ply"]
    assert main(["volume", str(scan), "--no-icp", "--out", str(out)]) == 2
    assert {n: (out / n).read_bytes() for n in old} == old  # (volume.json and height_map.png were replaced before)
    assert sorted(p.name for p in out.iterdir()) == ["height_map.png", "notes.txt", "segmented.ply", "volume.json"]
    err = capsys.readouterr().err.strip()
    assert err == f"sitelens: error: --out: {out / 'segmented.ply'} exists and is not a file: not replacing it; " \
                  "move it or choose another output folder"


def test_out_failing_on_the_last_move_puts_the_old_files_back(scan, tmp_path, monkeypatch, capsys):
    import sitelens.volume.report as report

    out = tmp_path / "out"
    old = _old_outputs(out)
    real = os.replace

    def replace(src, dst):
        if Path(dst) == out / "segmented.ply" and ".volume-" in str(src):
            raise PermissionError(13, "Permission denied", str(src))
        return real(src, dst)

    monkeypatch.setattr(report.os, "replace", replace)
    assert main(["volume", str(scan), "--no-icp", "--out", str(out)]) == 2
    assert {n: (out / n).read_bytes() for n in old} == old  # (volume.json and height_map.png were replaced before)
    assert sorted(p.name for p in out.iterdir()) == ["height_map.png", "notes.txt", "segmented.ply", "volume.json"]
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"--out: cannot write {out / 'segmented.ply'}: Permission denied" in err, err
    assert ".volume-" not in err


def test_out_replaces_the_old_files_and_keeps_the_others(scan, tmp_path, capsys):
    out = tmp_path / "out"
    old = _old_outputs(out)
    assert main(["volume", str(scan), "--no-icp", "--json", "--out", str(out)]) == 0
    assert all((out / n).read_bytes() != b for n, b in old.items())
    assert sorted(p.name for p in out.iterdir()) == ["height_map.png", "notes.txt", "segmented.ply", "volume.json"]


# 6. tracking.csv must cover the depth frames, and calibration errors name both files

def test_tracking_covering_part_of_the_scan_is_refused(scan, capsys):
    lines = (scan / "tracking.csv").read_text().splitlines()
    (scan / "tracking.csv").write_text("\n".join(lines[: len(lines) // 5]) + "\n")
    _fails(capsys, ["volume", str(scan), "--fuse", "--no-icp"], str(scan / "tracking.csv"), "does not cover",
           "depth frames")


def test_short_calibration_overlap_names_both_files(scan, capsys):
    frames = sorted((scan / "depth").glob("*.png"))
    for f in frames[1:]:     # one frame at t = 0, which a 0.5 s tracking.csv covers
        f.unlink()
    lines = (scan / "tracking.csv").read_text().splitlines()
    (scan / "tracking.csv").write_text("\n".join(lines[:16]) + "\n")
    _fails(capsys, ["volume", str(scan), "--fuse", "--no-icp"], str(scan / "tracking.csv"), str(scan / "imu.csv"),
           "overlap")


def test_calibration_overlap_error_names_the_sequences():
    from sitelens.volume.calibrate import calibrate_imus

    t = np.arange(0, 0.5, 1 / 30)
    tb = np.arange(0, 60, 1 / 200)
    with pytest.raises(InputError, match=r"tracking.csv against .*imu.csv: the sequences overlap in only 15"):
        calibrate_imus(t, np.ones((len(t), 3)), tb, np.ones((len(tb), 3)), names=("s/tracking.csv", "s/imu.csv"))


# 7. synth scan's help says what OUT may be

def test_synth_scan_help_says_new_or_empty(capsys):
    with pytest.raises(SystemExit):
        main(["synth", "scan", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "a new or empty one" in out and "one this command wrote" not in out
