"""Rigid poses: interpolation of a camera trajectory."""
from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sitelens.errors import InputError


def interpolate_poses(t_src: np.ndarray, T_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera-to-world poses at times ``t`` (M,) from a trajectory ``t_src`` (N,), ``T_src`` (N, 4, 4).

    Positions are interpolated linearly, rotations by slerp; times are seconds, ``t`` must lie
    within ``[t_src[0], t_src[-1]]`` (clip it first). Returns (M, 4, 4).
    """
    slerp = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = slerp(t).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(t, t_src, T_src[:, k, 3])
    return out


# -- gaps in a pose stream ------------------------------------------------------------------
#
# A depth frame between two poses is placed by interpolating them. Where the poses stop for a
# while, that is right if the camera stood still (a keyframe trajectory, ORB-SLAM's
# KeyFrameTrajectory.txt say, is dense while the camera moves and sparse while it stands) and
# wrong if tracking was lost (a 10 s loss bridged cut a cone by 71 %). So a gap of the poses is
# taken for lost tracking, and its frames left out, where it is longer than
# :func:`pose_gap_limit_s` and the two poses either side of it differ by more than
# ``STILL_M`` or ``STILL_DEG`` (or no poses are given to tell: times alone). A camera whose
# tracking was lost and found again where it stood is taken to have stood still: the poses
# either side are all there is to tell it by.

#: Longest gap (seconds) between two consecutive poses that a depth frame's pose is interpolated
#: across whatever the camera did: tracking at 30–200 Hz that stops for half a second has lost the
#: camera, and a pose bridged over the gap puts the frame metres off.
MAX_POSE_GAP_S = 0.5
#: ...or this many times the median interval of the poses, where that is longer and the poses
#: come regularly (a scan whose poses are at its depth frames' times, 0.77 s apart say).
POSE_GAP_INTERVALS = 3.0
#: A stream is regular where its 90th-percentile interval is under this many times its median
#: (PX4's vehicle_local_position, a T265, poses at each depth frame: about 1.0–1.5); a keyframe
#: trajectory is not, and its median interval says nothing of how long a gap may be.
REGULAR_P90_OVER_MEDIAN = 2.0
#: Two poses this close (metres of position, degrees of rotation) bracket a camera that stood
#: still: interpolating them is right to within that, however long the gap between them.
STILL_M = 0.05
STILL_DEG = 2.0
#: A depth frame this close (seconds) to a pose has that pose, whatever the gaps beside it.
POSE_AT_FRAME_S = 1e-3


def pose_stream_regular(t_pose: np.ndarray) -> bool:
    """Whether the pose times ``t_pose`` (seconds, sorted) come regularly: their 90th-percentile
    interval is under ``REGULAR_P90_OVER_MEDIAN`` times their median (fewer than 3 intervals:
    regular)."""
    dt = np.diff(np.asarray(t_pose, float))
    dt = dt[dt > 0]
    if dt.size < 3:
        return True
    return float(np.percentile(dt, 90)) < REGULAR_P90_OVER_MEDIAN * float(np.median(dt))


def pose_gap_limit_s(t_pose: np.ndarray, max_gap_s: float = MAX_POSE_GAP_S) -> float:
    """The longest gap (s) between consecutive pose times ``t_pose`` (seconds, sorted) that a
    frame's pose is interpolated across, whatever the poses either side: ``max_gap_s``, or
    ``POSE_GAP_INTERVALS`` times the median interval where that is longer (poses that come
    slowly: at every depth frame, or keyframes)."""
    dt = np.diff(np.asarray(t_pose, float))
    dt = dt[dt > 0]
    return max(float(max_gap_s), POSE_GAP_INTERVALS * float(np.median(dt))) if dt.size else float(max_gap_s)


def pose_motion(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(metres, degrees): how far apart the camera-to-world poses ``T_a`` and ``T_b`` (K, 4, 4)
    are, in position and in rotation angle."""
    dist = np.linalg.norm(T_b[:, :3, 3] - T_a[:, :3, 3], axis=1)
    tr = np.einsum("kij,kij->k", T_a[:, :3, :3], T_b[:, :3, :3])      # trace(Ra^T Rb)
    return dist, np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))


def frames_in_pose_gaps(t_pose: np.ndarray, t_frame: np.ndarray, max_gap_s: float = MAX_POSE_GAP_S,
                        T_pose: np.ndarray | None = None) -> tuple[np.ndarray, list[tuple[float, float]], float]:
    """Which frames (times ``t_frame``, seconds) fall in a gap of the pose (or tracking) times
    ``t_pose`` (seconds, sorted) where tracking was lost, so that their pose would be bridged
    across it: a gap longer than :func:`pose_gap_limit_s`, except, in an irregular stream (a
    keyframe trajectory, :func:`pose_stream_regular`), one whose two poses (``T_pose`` (N, 4, 4),
    camera-to-world, at ``t_pose``) differ by no more than ``STILL_M`` and ``STILL_DEG`` (the
    camera stood still); without ``T_pose``, every gap longer than the limit. A frame within ``POSE_AT_FRAME_S`` of a pose, or
    outside the poses' span (that is for the caller's coverage check), is not in a gap. Returns
    the (M,) bool mask, the gaps (start, end), seconds, that hold such frames, and the limit (s)."""
    tp = np.asarray(t_pose, float)
    tf = np.asarray(t_frame, float)
    limit = pose_gap_limit_s(tp, max_gap_s)
    if len(tp) < 2 or len(tf) == 0:
        return np.zeros(len(tf), bool), [], limit
    i = np.clip(np.searchsorted(tp, tf, side="right"), 1, len(tp) - 1)
    lo, hi = tp[i - 1], tp[i]
    gap = (hi - lo > limit) & (tf - lo > POSE_AT_FRAME_S) & (hi - tf > POSE_AT_FRAME_S)
    if T_pose is not None and gap.any() and not pose_stream_regular(tp):
        # a keyframe trajectory thins out while the camera stands: a gap between two poses at one
        # spot is a still spell. A regular stream (30–200 Hz) never thins out: a gap in it is lost
        # tracking even where the camera was found again at the same spot.
        T = np.asarray(T_pose, float)
        k = i[gap]
        dist, angle = pose_motion(T[k - 1], T[k])
        gap[np.flatnonzero(gap)] = (dist > STILL_M) | (angle > STILL_DEG)
    spans = sorted({(float(a), float(b)) for a, b in zip(lo[gap], hi[gap])})
    return gap, spans, limit


def describe_gaps(spans: list[tuple[float, float]], most: int = 3) -> str:
    """``12.300–22.300 s`` (gaps as start–end seconds), the first ``most`` and how many more."""
    text = ", ".join(f"{a:.3f}–{b:.3f} s" for a, b in spans[:most])
    return text + (f" and {len(spans) - most} more" if len(spans) > most else "")


def check_gap_frames(where: object, what: str, gap: np.ndarray, spans: list[tuple[float, float]],
                     limit: float, log: logging.Logger) -> None:
    """Say what :func:`frames_in_pose_gaps` found, for the caller that leaves those frames out:
    InputError naming ``where`` (the file) when every frame is in a gap of ``what`` ("the poses",
    "the tracking data"), one warning on the caller's ``log`` when some are."""
    how = "(--max-pose-gap S bridges gaps up to S seconds)"
    if gap.all():
        raise InputError(f"{where}: every depth frame falls in a gap of {what} longer than {limit:.3g} s "
                         f"({describe_gaps(spans)}): tracking was lost, no frame can be placed {how}")
    if gap.any():
        log.warning("%s: %d of %d depth frames fall in gaps of %s longer than %.3g s (%s): tracking was lost "
                       "there, so they are left out %s", where, int(gap.sum()), len(gap), what, limit,
                       describe_gaps(spans), how)
