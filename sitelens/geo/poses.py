"""Rigid poses: interpolation of a camera trajectory."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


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

#: Longest gap (seconds) between two consecutive poses that a depth frame's pose is interpolated
#: across: tracking at 30–200 Hz that stops for half a second has lost the camera, and a pose
#: bridged over the gap puts the frame metres off (a 10 s loss cut a cone by 71 %).
MAX_POSE_GAP_S = 0.5
#: ...or this many times the median interval of the poses, where they come slower than 1 in
#: ``MAX_POSE_GAP_S / POSE_GAP_INTERVALS`` s (a scan whose poses are at its depth frames' times).
POSE_GAP_INTERVALS = 3.0
#: A depth frame this close (seconds) to a pose has that pose, whatever the gaps beside it.
POSE_AT_FRAME_S = 1e-3


def pose_gap_limit_s(t_pose: np.ndarray, max_gap_s: float = MAX_POSE_GAP_S) -> float:
    """The longest gap (s) between consecutive pose times ``t_pose`` (seconds, sorted) that a
    frame's pose is interpolated across: ``max_gap_s``, or ``POSE_GAP_INTERVALS`` times the median
    interval of the poses where that is longer (poses that come slowly, at every depth frame)."""
    dt = np.diff(np.asarray(t_pose, float))
    dt = dt[dt > 0]
    return max(float(max_gap_s), POSE_GAP_INTERVALS * float(np.median(dt))) if dt.size else float(max_gap_s)


def frames_in_pose_gaps(t_pose: np.ndarray, t_frame: np.ndarray,
                        max_gap_s: float = MAX_POSE_GAP_S) -> tuple[np.ndarray, list[tuple[float, float]], float]:
    """Which frames (times ``t_frame``, seconds) fall in a gap of the pose (or tracking) times
    ``t_pose`` (seconds, sorted) longer than :func:`pose_gap_limit_s`: their pose would be bridged
    across the gap. A frame within ``POSE_AT_FRAME_S`` of a pose, or outside the poses' span (that
    is for the caller's coverage check), is not in a gap. Returns the (M,) bool mask, the gaps
    (start, end), seconds, that hold such frames, and the limit (s)."""
    tp = np.asarray(t_pose, float)
    tf = np.asarray(t_frame, float)
    limit = pose_gap_limit_s(tp, max_gap_s)
    if len(tp) < 2 or len(tf) == 0:
        return np.zeros(len(tf), bool), [], limit
    i = np.clip(np.searchsorted(tp, tf, side="right"), 1, len(tp) - 1)
    lo, hi = tp[i - 1], tp[i]
    gap = (hi - lo > limit) & (tf - lo > POSE_AT_FRAME_S) & (hi - tf > POSE_AT_FRAME_S)
    spans = sorted({(float(a), float(b)) for a, b in zip(lo[gap], hi[gap])})
    return gap, spans, limit


def describe_gaps(spans: list[tuple[float, float]], most: int = 3) -> str:
    """``12.300–22.300 s`` (gaps as start–end seconds), the first ``most`` and how many more."""
    text = ", ".join(f"{a:.3f}–{b:.3f} s" for a, b in spans[:most])
    return text + (f" and {len(spans) - most} more" if len(spans) > most else "")
