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


#: a depth frame this far (seconds) before the pose stream's first pose or after its last is
#: still placed by it (as :func:`sitelens.volume.scan.open_scan` allows); farther, it is left out
POSE_SPAN_TOLERANCE_S = 0.05


def outside_pose_span(t_pose: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """(M,) bool: the depth frames (times ``stamps``, s) farther than ``POSE_SPAN_TOLERANCE_S``
    before the first pose time in ``t_pose`` (s, sorted) or after its last: they have no pose."""
    st = np.asarray(stamps, float)
    return (st < t_pose[0] - POSE_SPAN_TOLERANCE_S) | (st > t_pose[-1] + POSE_SPAN_TOLERANCE_S)


def pose_stream_gaps(tp: np.ndarray, Tp: np.ndarray, stamps: np.ndarray,
                     max_gap_s: float | None = None) -> tuple[np.ndarray, list[tuple[float, float]], float]:
    """Which depth frames (times ``stamps``, s) fall in a gap of the pose stream (times ``tp``,
    seconds, sorted; camera-to-world ``Tp`` (N, 4, 4)) where tracking was lost:
    :func:`sitelens.geo.poses.frames_in_pose_gaps` (longer than ``max_gap_s``, default
    :data:`~sitelens.geo.poses.MAX_POSE_GAP_S`, and the camera moved over it) of the stream, one
    pose a timestamp. Returns the (M,) bool mask, the gaps (start, end), s, and the limit (s)."""
    from sitelens.geo.poses import MAX_POSE_GAP_S, frames_in_pose_gaps

    keep = np.concatenate([[True], np.diff(tp) > 0])
    return frames_in_pose_gaps(tp[keep], stamps, MAX_POSE_GAP_S if max_gap_s is None else max_gap_s, Tp[keep])


def place_depth_frames(bag: Path, depth_dir: Path, tp: np.ndarray, Tp: np.ndarray, stamps: np.ndarray,
                       max_gap_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The depth frames written to ``depth_dir`` (``{t:013.6f}.png``, times ``stamps``, seconds)
    that the pose stream (``tp``, s, sorted; ``Tp`` (N, 4, 4)) places, and their poses: (times,
    (M, 4, 4)) for ``poses.txt``. A frame outside the stream's span (:func:`outside_pose_span`)
    or in a gap of it where tracking was lost (:func:`pose_stream_gaps`) is left out, its PNG
    removed: were it kept without a pose, the scan would interpolate its pose from poses.txt,
    whose poses are at the depth frames' rate, across the gap after all. One warning each, naming
    the recording ``bag``; InputError naming it when no frame is left."""
    from sitelens.geo.poses import check_gap_frames

    st = np.asarray(stamps, float)
    outside = outside_pose_span(tp, st)
    if outside.all():
        raise InputError(f"{bag}: no depth frame lies within the pose stream's span "
                         f"({tp[0]:.3f}–{tp[-1]:.3f} s after the first depth frame)")
    if outside.any():
        # clipped to the first or last pose, they were placed where the camera was not
        logger.warning("%s: %d of %d depth frames lie outside the pose stream (%.3f–%.3f s): left out",
                       bag, int(outside.sum()), len(st), tp[0], tp[-1])
        for t in st[outside]:
            (depth_dir / f"{t:013.6f}.png").unlink(missing_ok=True)
        st = st[~outside]
    gap, spans, limit = pose_stream_gaps(tp, Tp, st, max_gap_s)
    check_gap_frames(bag, "the pose stream", gap, spans, limit, logger)
    if gap.any():
        for t in st[gap]:
            (depth_dir / f"{t:013.6f}.png").unlink(missing_ok=True)
        st = st[~gap]
    return frame_poses(tp, Tp, st, max_gap_s)


def frame_poses(tp: np.ndarray, Tp: np.ndarray, stamps: np.ndarray,
                max_gap_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The pose stream (times ``tp``, seconds, sorted; camera-to-world ``Tp`` (N, 4, 4)) at the
    depth frames' times ``stamps`` (seconds): (times, (M, 4, 4) poses) for ``poses.txt``. A frame
    in a gap of the pose stream where tracking was lost (:func:`pose_stream_gaps`) gets no pose, so that
    ``poses.txt`` keeps the gap and the scan leaves the frame out (tracking was lost there)
    instead of a pose bridged across it (:func:`sitelens.volume.scan.open_scan` warns of it)."""
    from sitelens.geo.poses import interpolate_poses

    gap, _, _ = pose_stream_gaps(tp, Tp, stamps, max_gap_s)
    keep = np.concatenate([[True], np.diff(tp) > 0])       # one pose a timestamp
    tp, Tp = tp[keep], Tp[keep]
    stamps = np.asarray(stamps, float)[~gap]
    poses = interpolate_poses(tp, Tp, np.clip(stamps, tp[0], tp[-1])) if len(tp) > 1 \
        else np.repeat(Tp[:1], len(stamps), 0)
    return stamps, poses


def bag_to_scan(bag: Path, out: Path, max_frames: int | None = None, timeout_ms: int = 2000,
                max_pose_gap_s: float | None = None) -> Path:
    """Convert a RealSense recording to a scan folder at ``out`` (built in a temp folder, renamed).
    Depth frames outside the pose stream or in a gap of it longer than ``max_pose_gap_s`` over
    which the camera moved are left out of the scan, PNG and pose (:func:`place_depth_frames`).

    FormatError if librealsense cannot open the file; InputError if it has no depth stream.
    """
    try:
        import pyrealsense2 as rs
    except ImportError:  # pragma: no cover - the realsense extra is part of the set-up
        raise InputError(f"{bag}: reading RealSense recordings needs pyrealsense2 (pip extra 'realsense')") from None
    bag = Path(bag)
    if not bag.exists():
        raise InputError(f"{bag}: recording does not exist")
    try:
        dev = rs.context().load_device(str(bag))
    except RuntimeError as e:
        raise FormatError(f"{bag}: librealsense cannot play this file as a RealSense recording "
                          f"(ROS1 .bag or ROS2 .db3): {e}") from None
    pb = dev.as_playback()
    pb.set_real_time(False)  # before any sensor starts, so that no frame is dropped
    out = Path(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent if out.parent.exists() else None))
    started = []
    try:
        profiles = {}
        for sensor in dev.query_sensors():
            for prof in sensor.get_stream_profiles():
                if prof.stream_type() in (rs.stream.depth, rs.stream.pose):
                    profiles.setdefault(sensor, []).append(prof)
        streams = {p.stream_type() for ps in profiles.values() for p in ps}
        if rs.stream.depth not in streams:
            names = sorted({str(p.stream_type()).split(".")[-1] for s_ in dev.query_sensors()
                            for p in s_.get_stream_profiles()}) or ["none"]
            raise InputError(f"{bag}: the recording has no depth stream (streams: {', '.join(names)})")
        depth_sensor = next(s_ for s_, ps in profiles.items() if any(p.stream_type() == rs.stream.depth for p in ps))
        vsp = next(p for p in profiles[depth_sensor] if p.stream_type() == rs.stream.depth).as_video_stream_profile()
        ki = vsp.get_intrinsics()
        scale = float(depth_sensor.as_depth_sensor().get_depth_scale())
        intr = Intrinsics(ki.width, ki.height, ki.fx, ki.fy, ki.ppx, ki.ppy, scale)
        has_pose = rs.stream.pose in streams
        queue = rs.frame_queue(1024, keep_frames=True)
        for sensor, ps in profiles.items():
            sensor.open(ps)
            sensor.start(queue)
            started.append(sensor)
        (tmp / "depth").mkdir()
        # a frame delivered twice is one frame: keyed by number and time (devices that number every
        # frame 0, a software device say, still give each of their frames)
        got: dict[tuple[int, float], tuple[float, np.ndarray]] = {}
        pose_t, pose_T = [], []
        idle = 0
        while max_frames is None or len(got) < max_frames:
            ok, f = queue.try_wait_for_frame(timeout_ms // 10)
            if not ok:
                idle += 1
                if pb.current_status() == rs.playback_status.stopped or idle > 50:
                    break
                continue
            idle = 0
            st = f.get_profile().stream_type()
            if st == rs.stream.pose:
                pd = f.as_pose_frame().get_pose_data()
                pose_t.append(f.get_timestamp() / 1000.0)
                pose_T.append(_pose_matrix(pd.translation, pd.rotation))
            elif st == rs.stream.depth and (f.get_frame_number(), f.get_timestamp()) not in got:
                got[(f.get_frame_number(), f.get_timestamp())] = (
                    f.get_timestamp() / 1000.0, np.asanyarray(f.as_depth_frame().get_data()).astype(np.uint16))
        if not got:
            raise InputError(f"{bag}: the depth stream holds no frames")
        items = sorted(got.values(), key=lambda x: x[0])
        t0 = items[0][0]
        stamps = []
        for ts, img in items:
            if stamps and ts - t0 <= stamps[-1]:
                continue  # two frames with one timestamp
            write_depth_png(tmp / "depth" / f"{ts - t0:013.6f}.png", img)
            stamps.append(ts - t0)
        poses = None
        if has_pose and pose_t:
            order = np.argsort(pose_t)
            tp = np.array(pose_t)[order] - t0
            pose_stamps, poses = place_depth_frames(bag, tmp / "depth", tp, np.array(pose_T)[order], np.array(stamps),
                                                    max_pose_gap_s)
            stamps = [float(t) for t in pose_stamps]
        write_json_atomic(tmp / "intrinsics.json", intr.to_json())
        if poses is not None:
            write_tum_poses(tmp / "poses.txt", pose_stamps, poses)
        if out.exists():
            if any(out.iterdir()):
                raise InputError(f"{out}: output folder exists and is not empty")
            out.rmdir()
        shutil.move(str(tmp), str(out))
        logger.info("%s: %d depth frames%s → %s", bag, len(stamps), " with poses" if poses is not None else "", out)
        return out
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        for sensor in started:
            try:
                sensor.stop()
                sensor.close()
            except RuntimeError:
                pass
