"""RealSense recordings: written here with pyrealsense2's software device + recorder (ROS2 .db3,
the format 2.59 records), then read back by playback. No real camera recording is available."""
from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.depth import read_depth_png, read_intrinsics

rs = pytest.importorskip("pyrealsense2")


def _record(path: Path, depth: bool, frames: int = 5, numbered: bool = True) -> Path:
    dev = rs.software_device()
    s = dev.add_sensor("Depth" if depth else "Color")
    if depth:
        s.add_read_only_option(rs.option.depth_units, 0.001)
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 64, 48, 50.0, 51.0, 31.5, 23.5
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type = rs.stream.depth if depth else rs.stream.color
    vs.index, vs.uid, vs.width, vs.height, vs.fps = 0, 1, 64, 48, 30
    vs.bpp, vs.fmt = (2, rs.format.z16) if depth else (3, rs.format.rgb8)
    vs.intrinsics = intr
    prof = s.add_video_stream(vs)
    rec = rs.recorder(str(path), dev)
    q = rs.frame_queue(16)
    s.open(prof)
    s.start(q)
    for i in range(frames):
        buf = np.full((48, 64), 2000 + 10 * i, np.uint16) if depth else np.zeros((48, 64, 3), np.uint8)
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride = buf, vs.bpp, 64 * vs.bpp
        f.timestamp, f.domain = 1000.0 + 33.0 * i, rs.timestamp_domain.system_time
        f.frame_number = i if numbered else 0
        f.profile = prof.as_video_stream_profile()
        s.on_video_frame(f)
    s.stop()
    s.close()
    del rec
    gc.collect()
    # librealsense's ROS2 writer finishes the file on its own thread: wait until it stops changing
    import time

    last, stable = -1, 0
    for _ in range(100):
        size = sum(f.stat().st_size for f in path.parent.glob(path.name + "*"))
        stable = stable + 1 if size == last else 0
        if stable >= 5:
            break
        last = size
        time.sleep(0.05)
    return path


def test_db3_depth_recording_becomes_a_scan(tmp_path):
    from sitelens.io.realsense import bag_to_scan

    rec = _record(tmp_path / "rec.db3", depth=True)
    scan = bag_to_scan(rec, tmp_path / "scan")
    intr = read_intrinsics(scan / "intrinsics.json")
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (64, 48, 50.0, 51.0, 31.5, 23.5)
    assert intr.depth_scale == pytest.approx(0.001)
    files = sorted((scan / "depth").glob("*.png"))
    assert len(files) == 5
    vals = [int(read_depth_png(f)[0, 0]) for f in files]
    assert vals == [2000, 2010, 2020, 2030, 2040]  # in time order, values kept exactly
    assert float(files[1].stem) == pytest.approx(0.033, abs=1e-6)
    assert not (scan / "poses.txt").exists()  # no pose stream in this recording


def test_frames_that_share_a_frame_number_are_all_kept(tmp_path):
    """Frames were told apart by frame number alone: a device numbering every frame 0 (a software
    device, a recorder that does not number) gave a scan of one frame, without a word."""
    from sitelens.io.realsense import bag_to_scan

    scan = bag_to_scan(_record(tmp_path / "rec.db3", depth=True, numbered=False), tmp_path / "scan")
    vals = [int(read_depth_png(f)[0, 0]) for f in sorted((scan / "depth").glob("*.png"))]
    assert vals == [2000, 2010, 2020, 2030, 2040]


def test_recording_without_depth_stream(tmp_path):
    from sitelens.io.realsense import bag_to_scan

    rec = _record(tmp_path / "color.db3", depth=False)
    with pytest.raises(InputError, match="no depth stream"):
        bag_to_scan(rec, tmp_path / "scan")
    assert not (tmp_path / "scan").exists()


def test_not_a_recording(tmp_path):
    from sitelens.io.realsense import bag_to_scan

    f = tmp_path / "x.bag"
    f.write_bytes(b"\x00garbage" * 50)
    with pytest.raises(FormatError, match="x.bag"):
        bag_to_scan(f, tmp_path / "scan")


def test_cli_on_recordings(tmp_path, capsys):
    from sitelens.cli import main

    rec = _record(tmp_path / "rec.db3", depth=True)
    assert main(["volume", str(rec)]) == 2
    assert "no pose stream" in capsys.readouterr().err
    rec2 = _record(tmp_path / "color.db3", depth=False)
    assert main(["volume", str(rec2)]) == 2
    assert "no depth stream" in capsys.readouterr().err
