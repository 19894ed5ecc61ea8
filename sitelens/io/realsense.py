"""RealSense recordings (``.bag`` ROS1, ``.db3`` ROS2) → a scan folder, by pyrealsense2 playback.

Reads the depth stream (intrinsics, depth scale, every frame as a 16-bit PNG named by its
timestamp in seconds) and, when the recording has one, the 6-DoF pose stream (T265-style)
written as ``poses.txt``. Which container formats work is decided by librealsense itself:
pyrealsense2 2.59 plays back ROS1 ``.bag`` and records/plays ROS2 ``.db3`` (see the report of
issue 5 for what could be tested here: no sample recording was available).

Pose convention: librealsense poses are of the tracking body in its own world (x right, y up,
z backward, y against gravity). They are converted to this project's frames assuming the
depth camera shares the tracking camera's axes (the common rigid D400+T265 mount with the
camera axes aligned): world (x, y, z up) = (x, −z, y) of the tracking world, camera axes =
tracking body axes with y and z flipped (OpenCV: x right, y down, z forward).
"""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from sitelens.errors import FormatError, InputError
from sitelens.io.depth import Intrinsics, write_depth_png, write_json_atomic, write_tum_poses

logger = logging.getLogger(__name__)

# tracking world (x right, y up, z back) → project world (x, y, z up)
W_FROM_TW = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
# camera (OpenCV) axes → tracking body axes
TB_FROM_CAM = np.diag([1.0, -1.0, -1.0])


def _pose_matrix(translation, rotation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R_tw_from_tb = Rotation.from_quat([rotation.x, rotation.y, rotation.z, rotation.w]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = W_FROM_TW @ R_tw_from_tb @ TB_FROM_CAM
    T[:3, 3] = W_FROM_TW @ np.array([translation.x, translation.y, translation.z])
    return T


def bag_to_scan(bag: Path, out: Path, max_frames: int | None = None, timeout_ms: int = 2000) -> Path:
    """Convert a RealSense recording to a scan folder at ``out`` (built in a temp folder, renamed).

    FormatError if librealsense cannot open the file; InputError if it has no depth stream.
    """
    try:
        import pyrealsense2 as rs
    except ImportError:  # pragma: no cover - the realsense extra is part of the set-up
        raise InputError(f"{bag}: reading RealSense recordings needs pyrealsense2 (pip extra 'realsense')") from None
    bag = Path(bag)
    if not bag.exists():
        raise InputError(f"{bag}: recording does not exist")
    pipe = rs.pipeline()
    cfg = rs.config()
    try:
        cfg.enable_device_from_file(str(bag), repeat_playback=False)
        profile = pipe.start(cfg)
    except RuntimeError as e:
        raise FormatError(f"{bag}: librealsense cannot play this file as a RealSense recording "
                          f"(ROS1 .bag or ROS2 .db3): {e}") from None
    out = Path(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent if out.parent.exists() else None))
    try:
        streams = {s.stream_type() for s in profile.get_streams()}
        if rs.stream.depth not in streams:
            names = ", ".join(sorted(str(s).split(".")[-1] for s in streams)) or "none"
            raise InputError(f"{bag}: the recording has no depth stream (streams: {names})")
        dev = profile.get_device()
        pb = dev.as_playback()
        pb.set_real_time(False)
        vsp = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        ki = vsp.get_intrinsics()
        scale = float(dev.first_depth_sensor().get_depth_scale())
        intr = Intrinsics(ki.width, ki.height, ki.fx, ki.fy, ki.ppx, ki.ppy, scale)
        has_pose = rs.stream.pose in streams
        (tmp / "depth").mkdir()
        t0 = None
        stamps, poses = [], []
        last_pose = None
        n = 0
        while max_frames is None or n < max_frames:
            ok, frames = pipe.try_wait_for_frames(timeout_ms)
            if not ok:
                break
            pf = frames.get_pose_frame() if has_pose else None
            if pf:
                pd = pf.get_pose_data()
                last_pose = _pose_matrix(pd.translation, pd.rotation)
            d = frames.get_depth_frame()
            if not d:
                continue
            ts = d.get_timestamp() / 1000.0
            t0 = ts if t0 is None else t0
            if stamps and ts - t0 <= stamps[-1]:
                continue  # playback repeats a frame
            img = np.asanyarray(d.get_data()).astype(np.uint16)
            write_depth_png(tmp / "depth" / f"{ts - t0:013.6f}.png", img)
            stamps.append(ts - t0)
            if has_pose:
                poses.append(last_pose if last_pose is not None else np.eye(4))
            n += 1
        if not stamps:
            raise InputError(f"{bag}: the depth stream holds no frames")
        write_json_atomic(tmp / "intrinsics.json", intr.to_json())
        if has_pose:
            write_tum_poses(tmp / "poses.txt", np.array(stamps), np.array(poses))
        if out.exists():
            if any(out.iterdir()):
                raise InputError(f"{out}: output folder exists and is not empty")
            out.rmdir()
        shutil.move(str(tmp), str(out))
        logger.info("%s: %d depth frames%s → %s", bag, len(stamps), " with poses" if has_pose else "", out)
        return out
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        try:
            pipe.stop()
        except RuntimeError:
            pass
