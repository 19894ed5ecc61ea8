"""A depth scan folder opened and checked (see :mod:`sitelens.io.depth` for the layout)."""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitelens.errors import InputError
from sitelens.geo.poses import (MAX_POSE_GAP_S, POSE_AT_FRAME_S, POSE_GAP_INTERVALS,  # noqa: F401 (re-exported)
                                check_gap_frames, describe_gaps, frames_in_pose_gaps, interpolate_poses,
                                pose_gap_limit_s)
from sitelens.io.depth import Intrinsics, frame_timestamp, read_depth_png, read_intrinsics, read_tum_poses

logger = logging.getLogger(__name__)

PLAUSIBLE_DEPTH_M = (0.15, 20.0)  # median valid depth of a depth camera frame, metres


@dataclass(frozen=True)
class Scan:
    """An opened scan. ``world_from_cam``: (N, 4, 4) camera-to-world per frame, or None without poses.

    ``timestamps``: (N,) seconds per depth frame (from the file names, else from ``poses.txt``).
    """

    root: Path
    intrinsics: Intrinsics
    depth_paths: tuple[Path, ...]
    timestamps: np.ndarray
    world_from_cam: np.ndarray | None

    @property
    def frames(self) -> int:
        return len(self.depth_paths)

    def with_poses(self, world_from_cam: np.ndarray) -> "Scan":
        return Scan(self.root, self.intrinsics, self.depth_paths, self.timestamps, world_from_cam)

    def subset(self, keep: np.ndarray) -> "Scan":
        """The frames where the (N,) bool ``keep`` is True, with their times and poses."""
        keep = np.asarray(keep, bool)
        return Scan(self.root, self.intrinsics, tuple(p for p, k in zip(self.depth_paths, keep) if k),
                    self.timestamps[keep], None if self.world_from_cam is None else self.world_from_cam[keep])


def frame_order(paths: list[Path]) -> list[Path]:
    """Depth files whose names are not timestamps, in the order of the numbers in their names
    (``frame2.png`` before ``frame10.png``). InputError when the names give no order: a name
    without digits, names differing in more than their numbers, or two names with the same numbers.
    A single frame needs no order."""
    if len(paths) < 2:
        return list(paths)
    keys: dict[Path, tuple[tuple[str, ...], tuple[int, ...]]] = {}
    for p in paths:
        parts = re.split(r"(\d+)", p.stem)
        text, nums = tuple(parts[0::2]), tuple(int(n) for n in parts[1::2])
        if not nums:
            raise InputError(f"{p}: a depth file name without a frame number (the names must be timestamps, "
                             "e.g. 000012.345678.png, or number the frames, e.g. frame0001.png)")
        keys[p] = (text, nums)
    first = paths[0]
    for p in paths[1:]:
        if keys[p][0] != keys[first][0]:
            raise InputError(f"{p.parent}: depth file names {first.name} and {p.name} differ in more than their "
                             "numbers, so they give no frame order")
    seen: dict[tuple[int, ...], Path] = {}
    for p in paths:
        if keys[p][1] in seen:
            raise InputError(f"{p.parent}: depth files {seen[keys[p][1]].name} and {p.name} have the same frame number")
        seen[keys[p][1]] = p
    return sorted(paths, key=lambda p: keys[p][1])


def open_scan(path: Path, *, need_poses: bool = True, check_frames: int = 3,
              max_pose_gap_s: float = MAX_POSE_GAP_S) -> Scan:
    """Open a scan folder: intrinsics, depth frames, poses matched to frames; plausibility checks.

    Checks (each an InputError naming the file and field): the folder and ``intrinsics.json``
    exist; ``depth/`` holds PNGs (named by timestamp, seconds with a decimal point, else numbered,
    digits alone included: see :func:`frame_order`, and paired with the poses in that order);
    poses are finite and in time order and cover every frame; the first ``check_frames`` frames
    match the intrinsics' size and give a plausible depth (an implausible ``depth_scale`` is
    named); not every checked frame is all zero.

    With ``need_poses``, a timestamped depth frame that falls in a gap of ``poses.txt`` longer than
    ``max_pose_gap_s`` seconds (or, poses that come regularly, 3 pose intervals: see
    :func:`pose_gap_limit_s`) over which the camera moved (the poses either side more than 5 cm
    or 2° apart: :func:`sitelens.geo.poses.frames_in_pose_gaps`) — tracking was lost there — is
    left out, with one warning giving how many frames and the gaps; InputError naming
    ``poses.txt`` when that leaves no frame. A keyframe trajectory's gaps while the camera stood
    still are bridged.
    """
    root = Path(path)
    if root.is_file():
        raise InputError(f"{root}: a file, not a scan folder (the folder holding depth/ and intrinsics.json), "
                         "a point cloud (.las, .laz, .ply) or a recording (.bag, .db3)")
    if not root.is_dir():
        raise InputError(f"{root}: scan folder does not exist")
    intr = read_intrinsics(root / "intrinsics.json")
    ddir = root / "depth"
    paths = sorted(ddir.glob("*.png")) if ddir.is_dir() else []
    if not paths:
        raise InputError(f"{ddir}: no depth frames (expected depth/*.png, 16-bit)")
    stamps = [frame_timestamp(p) for p in paths]
    named = all(s is not None for s in stamps)
    if named:
        order = np.argsort(stamps, kind="stable")
        paths = [paths[i] for i in order]
        stamps = [stamps[i] for i in order]
    poses = None
    ts = np.array(stamps, float) if named else np.arange(len(paths), dtype=float)
    pfile = root / "poses.txt"
    if pfile.exists() or need_poses:
        tp, Tp = read_tum_poses(pfile)
        if named:
            lo, hi = tp[0] - 0.05, tp[-1] + 0.05
            out = [(p, s) for p, s in zip(paths, stamps) if not lo <= s <= hi]
            if out:
                raise InputError(f"{pfile}: no pose covers depth frame {out[0][0].name} "
                                 f"(poses span {tp[0]:.3f}–{tp[-1]:.3f} s)")
            if need_poses:
                gap, spans, limit = frames_in_pose_gaps(tp, ts, max_pose_gap_s, Tp)
                check_gap_frames(pfile, "the poses", gap, spans, limit, logger)
                if gap.any():
                    paths = [p for p, g in zip(paths, gap) if not g]
                    stamps = [s for s, g in zip(stamps, gap) if not g]
                    ts = ts[~gap]
            poses = interpolate_poses(tp, Tp, np.clip(ts, tp[0], tp[-1])) if len(tp) > 1 else np.repeat(Tp, len(ts), 0)
        else:
            paths = frame_order(paths)
            if len(tp) != len(paths):
                raise InputError(f"{pfile}: {len(tp)} poses for {len(paths)} depth frames (depth file names "
                                 f"such as {paths[0].name} are frame numbers, not timestamps: they pair with the "
                                 "poses in number order, so the counts must match; a timestamp name is seconds "
                                 "with a decimal point, e.g. 000012.345678.png)")
            poses, ts = Tp, tp
    if poses is None and not named:
        raise InputError(f"{ddir}: without poses.txt the depth file names must be their timestamps "
                         f"(seconds with a decimal point, e.g. 000012.345678.png), got {paths[0].name} "
                         "(a frame number, not a timestamp)")
    n_zero = 0
    for p in paths[:max(1, check_frames)]:
        d = read_depth_png(p)
        if d.shape != (intr.height, intr.width):
            raise InputError(f"{p}: frame is {d.shape[1]}×{d.shape[0]} but intrinsics.json says "
                             f"{intr.width}×{intr.height}")
        v = d[d > 0]
        if v.size == 0:
            n_zero += 1
            continue
        med = float(np.median(v)) * intr.depth_scale
        if not PLAUSIBLE_DEPTH_M[0] <= med <= PLAUSIBLE_DEPTH_M[1]:
            raise InputError(f"{root / 'intrinsics.json'}: field 'depth_scale' = {intr.depth_scale} gives a median "
                             f"depth of {med:.4g} m in {p.name}: implausible (expected "
                             f"{PLAUSIBLE_DEPTH_M[0]}–{PLAUSIBLE_DEPTH_M[1]} m); is the depth in other units?")
    if n_zero == min(len(paths), max(1, check_frames)):
        raise InputError(f"{ddir}: depth frames are all zero (no valid depth in {paths[0].name}"
                         f"{' and the next ' + str(n_zero - 1) if n_zero > 1 else ''})")
    return Scan(root, intr, tuple(paths), ts, poses)
