"""Video-rate registration: KLT tracking between keyframes localised by features.

A :class:`Tracker` holds one keyframe: its corner points (keyframe pixels) and
``H_drawing_from_keyframe``. Each new frame's points are found with pyramidal Lucas–Kanade
(``cv2.calcOpticalFlowPyrLK``) from the previous frame, kept only when the backward flow
returns within ``fb_max_px`` (forward–backward check), and ``H_frame_from_keyframe`` is fitted
by RANSAC (MAGSAC) between the keyframe points and where they are now. Then::

    H_drawing_from_frame = H_drawing_from_keyframe · H_keyframe_from_frame

Fitting against the keyframe's own points (not chaining frame-to-frame homographies) keeps the
drift to that of the point tracks.

:class:`LiveRegistrar` decides when to localise: the first frame, when tracking degrades (too
few tracked points, too high a reprojection error) and every ``keyframe_interval`` frames.
The interval re-localisation runs in a background thread while tracking goes on, and corrects
the track's drift when it arrives (see :class:`LiveRegistrar`), so a tracked frame never waits
for feature matching; a lost track is re-localised synchronously on the frame at hand.
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, Protocol

import cv2
import numpy as np

from sitelens.geo.homography import apply_homography, image_centre_px, image_corners_px, normalize
from sitelens.io.images import to_gray
from sitelens.register.result import Registration, error_estimate_cm, failed

logger = logging.getLogger(__name__)


class FrameRegistrar(Protocol):
    """Anything that registers one frame (BGR ``(H, W, 3)`` uint8) onto the drawing."""

    def register(self, image: np.ndarray, *, name: str, telemetry: Any = None) -> Registration: ...


@dataclass(frozen=True)
class TrackConf:
    """Tracking settings. Pixel thresholds are full-resolution frame pixels; ``win_px`` is the LK
    window in the (scaled) tracking image.

    ``max_points``/``quality``/``min_distance_px``: Shi–Tomasi corners per keyframe;
    ``win_px``/``levels``: the LK window and pyramid depth; ``fb_max_px``: forward–backward
    tolerance; ``ransac_px``: RANSAC inlier threshold; ``min_points``: fewer inliers than this
    is a lost track; ``max_rms_px``: inlier RMS reprojection error above this is a lost track;
    ``min_fraction``: inliers below this share of the keyframe's points is a lost track;
    ``keyframe_interval``: re-localise every this many frames; ``background``: re-localise on
    the interval in a background thread (False: on the frame itself, synchronously);
    ``scale``: track on the frame resized by this factor (0.5: a 1280×720 frame is tracked at
    640×360; results are in full-resolution pixels); ``reanchor_fraction``: when fewer than this
    share of the keyframe's points are left, the current tracked frame becomes the keyframe
    (fresh corners, its tracked homography as anchor), so the track outlives its points;
    ``max_correction_m``: a background keyframe that would move the tracked frame's corners on
    the drawing by more than this is refused as an outlier (tracking drift is far smaller).
    """

    max_points: int = 400
    quality: float = 0.01
    min_distance_px: int = 12
    win_px: int = 15
    levels: int = 3
    fb_max_px: float = 1.0
    ransac_px: float = 2.0
    min_points: int = 40
    max_rms_px: float = 1.5
    min_fraction: float = 0.25
    keyframe_interval: int = 10
    background: bool = True
    scale: float = 0.5
    reanchor_fraction: float = 0.6
    max_correction_m: float = 0.5


@dataclass(frozen=True)
class TrackStep:
    """One frame tracked from the keyframe.

    ``H_frame_from_keyframe``: (3, 3) or None; ``tracked``: points that passed the FB check;
    ``inliers``: RANSAC inliers; ``rms_px``: their reprojection RMS in frame pixels;
    ``status``: ``ok`` or why the track is lost.
    """

    status: str
    H_frame_from_keyframe: np.ndarray | None = None
    tracked: int = 0
    inliers: int = 0
    rms_px: float = float("nan")
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class Tracker:
    """KLT tracking of one keyframe's points through the following frames."""

    def __init__(self, conf: TrackConf = TrackConf(), drawing_size_m: tuple[float, float] | None = None) -> None:
        self.conf = conf
        self.drawing_size_m = drawing_size_m
        self.keyframe: str | None = None
        self.H_drawing_from_keyframe: np.ndarray | None = None
        self.keyframe_error_cm: float | None = None   # None: the keyframe's own error is unknown
        self.keyframe_references: tuple[str, ...] = ()
        self._kf_pts: np.ndarray | None = None     # (N, 2) float32, keyframe pixels (tracking scale)
        self._cur_pts: np.ndarray | None = None    # (N, 2) float32, previous frame pixels (tracking scale)
        self._prev: np.ndarray | None = None       # previous gray frame, tracking scale
        self._full_shape: tuple[int, ...] = ()
        self.n_start = 0
        self.frames = 0
        self.last: TrackStep | None = None

    @property
    def active(self) -> bool:
        return self._kf_pts is not None and len(self._kf_pts) > 0

    @property
    def anchored(self) -> bool:
        return self.active and self.H_drawing_from_keyframe is not None

    def reset(self) -> None:
        self.__init__(self.conf, self.drawing_size_m)  # type: ignore[misc]

    # -- scaling between full-resolution frame pixels and the tracking image -------------------
    def _small(self, gray: np.ndarray) -> np.ndarray:
        s = self.conf.scale
        if s == 1.0:
            return gray
        h, w = gray.shape[:2]
        return cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)

    @property
    def _S(self) -> np.ndarray:
        """Full-resolution pixels → tracking-image pixels, (3, 3)."""
        return np.diag([self.conf.scale, self.conf.scale, 1.0])

    def start(self, gray: np.ndarray, name: str, H_drawing_from_keyframe: np.ndarray | None = None,
              *, error_cm: float | None = None, references: tuple[str, ...] = (),
              mask_H_drawing_from_frame: np.ndarray | None = None) -> int:
        """Make ``gray`` (H, W) the keyframe: detect corners (inside the drawing when H is known).

        ``H_drawing_from_keyframe`` anchors the keyframe; without it (a keyframe still being
        localised) ``mask_H_drawing_from_frame``, an approximate H, only keeps the corners on the
        drawing. Returns the number of points; 0 leaves the tracker inactive.
        """
        c = self.conf
        small = self._small(gray)
        mask = None
        H_mask = H_drawing_from_keyframe if H_drawing_from_keyframe is not None else mask_H_drawing_from_frame
        if H_mask is not None:
            mask = self._drawing_mask(small.shape, np.asarray(H_mask, float) @ np.linalg.inv(self._S))
        pts = cv2.goodFeaturesToTrack(small, maxCorners=c.max_points, qualityLevel=c.quality,
                                      minDistance=max(2.0, c.min_distance_px * c.scale), mask=mask, blockSize=7)
        self.keyframe = name
        self.frames = 0
        self.last = None
        self._prev = small
        self._full_shape = gray.shape[:2]
        if pts is None or len(pts) < c.min_points:
            self._kf_pts = self._cur_pts = None
            self.n_start = 0 if pts is None else len(pts)
            return 0
        self._kf_pts = pts.reshape(-1, 2).astype(np.float32)
        self._cur_pts = self._kf_pts.copy()
        self.n_start = len(self._kf_pts)
        if H_drawing_from_keyframe is not None:
            self.anchor(H_drawing_from_keyframe, error_cm=error_cm, references=references)
        return self.n_start

    def anchor(self, H_drawing_from_keyframe: np.ndarray, *, error_cm: float | None = None,
               references: tuple[str, ...] = ()) -> None:
        """Give the keyframe its registration (once it is known, e.g. from a background job)."""
        self.H_drawing_from_keyframe = normalize(np.asarray(H_drawing_from_keyframe, float))
        # An unknown or infinite keyframe error stays unknown: a tracked frame never claims to
        # be better anchored than its keyframe was.
        self.keyframe_error_cm = float(error_cm) if error_cm is not None and np.isfinite(error_cm) else None
        self.keyframe_references = tuple(references)

    def _drawing_mask(self, shape: tuple[int, ...], H_drawing_from_frame: np.ndarray) -> np.ndarray | None:
        """A uint8 mask of the frame pixels that fall on the drawing, or None when unknown."""
        if self.drawing_size_m is None:
            return None
        w_m, h_m = self.drawing_size_m
        try:
            H_frame_from_drawing = np.linalg.inv(H_drawing_from_frame)
        except np.linalg.LinAlgError:
            return None
        corners_m = np.array([[0, 0], [w_m, 0], [w_m, h_m], [0, h_m]], float)
        hom = np.column_stack([corners_m, np.ones(4)]) @ H_frame_from_drawing.T
        mask = np.zeros(shape[:2], np.uint8)
        if np.all(hom[:, 2] > 0):
            poly = (hom[:, :2] / hom[:, 2:3]).round().astype(np.int32)
            cv2.fillConvexPoly(mask, poly, 255)
        else:  # the drawing crosses the horizon of this frame: keep the whole frame
            mask[:] = 255
        return mask if mask.any() else None

    def track(self, gray: np.ndarray) -> TrackStep:
        """Track the keyframe's points into ``gray`` (full resolution) and fit ``H_frame_from_keyframe``."""
        c = self.conf
        sc = c.scale
        if not self.active or self._prev is None:
            return TrackStep(status="no_keyframe", reason="no keyframe to track from")
        if gray.shape[:2] != self._full_shape:
            self._kf_pts = None
            return TrackStep(status="degenerate", reason=f"frame size changed from {self._full_shape} to {gray.shape[:2]}")
        small = self._small(gray)
        lk = dict(winSize=(c.win_px, c.win_px), maxLevel=c.levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p0 = self._cur_pts.reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev, small, p0, None, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(small, self._prev, p1, None, **lk)
        fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < c.fb_max_px * sc)
        h, w = small.shape[:2]
        p1 = p1.reshape(-1, 2)
        good &= (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h)
        self._prev = small
        self.frames += 1
        n_good = int(good.sum())
        if n_good < max(c.min_points, 8):
            self._kf_pts = self._cur_pts = None
            self.last = TrackStep(status="too_few_inliers", tracked=n_good,
                                  reason=f"only {n_good} points tracked (need {c.min_points})")
            return self.last
        kf, cur = self._kf_pts[good], p1[good]
        H, inl = cv2.findHomography(kf, cur, cv2.USAC_MAGSAC, c.ransac_px * sc, maxIters=2000, confidence=0.999)
        if H is None or not np.isfinite(H).all():
            self._kf_pts = self._cur_pts = None
            self.last = TrackStep(status="degenerate", tracked=n_good, reason="no homography fits the tracked points")
            return self.last
        inl = inl.ravel().astype(bool)
        H = normalize(H)
        res = np.linalg.norm(apply_homography(H, kf[inl]) - cur[inl], axis=1) / sc
        rms = float(np.sqrt(np.mean(res ** 2))) if len(res) else float("inf")
        self._kf_pts, self._cur_pts = kf[inl], cur[inl]
        n_inl = int(inl.sum())
        status, reason = "ok", None
        if n_inl < c.min_points:
            status, reason = "too_few_inliers", f"only {n_inl} tracked points fit one homography (need {c.min_points})"
        elif n_inl < c.min_fraction * self.n_start:
            status, reason = "too_few_inliers", f"{n_inl} of the keyframe's {self.n_start} points left (< {c.min_fraction:.0%})"
        elif rms > c.max_rms_px:
            status, reason = "degenerate", f"tracked points fit with {rms:.2f} px RMS (limit {c.max_rms_px})"
        S = self._S
        H_full = normalize(np.linalg.inv(S) @ H @ S)
        self.last = TrackStep(status=status, H_frame_from_keyframe=H_full, tracked=n_good, inliers=n_inl,
                              rms_px=rms, reason=reason)
        if status != "ok":
            self._kf_pts = self._cur_pts = None
        return self.last

    def registration(self, step: TrackStep, name: str, width: int, height: int) -> Registration:
        """The tracked frame's :class:`Registration` (method ``track``), from an ok ``step``."""
        assert step.ok and self.H_drawing_from_keyframe is not None
        H_keyframe_from_frame = np.linalg.inv(step.H_frame_from_keyframe)
        H = normalize(self.H_drawing_from_keyframe @ H_keyframe_from_frame)
        sc = self.conf.scale
        dst_m = apply_homography(self.H_drawing_from_keyframe, self._kf_pts / sc)
        gx, gy = np.meshgrid(np.linspace(0, width, 5), np.linspace(0, height, 5))
        grid = np.column_stack([gx.ravel(), gy.ravel()])
        track_cm = error_estimate_cm(H, self._cur_pts / sc, dst_m, grid)
        err = float(np.hypot(track_cm, self.keyframe_error_cm)) if self.keyframe_error_cm is not None else float("nan")
        return Registration(frame=name, method="track", status="ok", width=width, height=height,
                            H_drawing_from_frame=H, inliers=step.inliers,
                            references=(f"keyframe:{self.keyframe}",) + self.keyframe_references,
                            error_estimate_cm=err if np.isfinite(err) else None)


class LiveRegistrar:
    """Registers a continuous flight at video rate: features on keyframes, KLT in between.

    ``base``: the keyframe registrar (e.g. :class:`sitelens.register.pipeline.Registrar`),
    used by one thread at a time; ``drawing_size_m``: (width, height) of the drawing, so that
    only corners on the drawing are tracked. Not thread-safe: one per stream.

    Every ``keyframe_interval`` frames the current frame k goes to the base registrar in a
    background thread while tracking goes on. When its result ``H_drawing_from_k`` arrives
    (frame j), the drift of the track is corrected on the drawing side:
    ``C = H_drawing_from_k · (H_drawing_from_k as tracked)⁻¹`` and the tracker's anchor becomes
    ``C · H_drawing_from_keyframe``, so frame j and the following ones are registered as if
    tracked from a fresh keyframe at k. A lost track is re-localised synchronously on the frame
    at hand. When the keyframe's points thin out, the current tracked frame becomes the keyframe
    (re-anchoring), so a track outlives the points it started with.
    """

    def __init__(self, base: FrameRegistrar, conf: TrackConf = TrackConf(),
                 drawing_size_m: tuple[float, float] | None = None) -> None:
        self.base = base
        self.conf = conf
        self.drawing_size_m = drawing_size_m
        self.tracker = Tracker(conf, drawing_size_m)
        self._pending: Future[Registration] | None = None
        self._pending_tracked_H: np.ndarray | None = None   # H_drawing_from_k as tracked, frame k sent aside
        self._pool: ThreadPoolExecutor | None = None
        self._since_keyframe = 0
        self._root = ""          # the last localised keyframe (for Registration.references)
        self.stats = {"keyframes": 0, "background_keyframes": 0, "relocalisations": 0, "tracked": 0,
                      "keyframe_failures": 0, "reanchors": 0}

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        close = getattr(self.base, "close", None)
        if callable(close):
            close()

    # -- keyframes --------------------------------------------------------------------------
    def _localise(self, image: np.ndarray, name: str, telemetry: Any) -> Registration:
        return self.base.register(image, name=name, telemetry=telemetry)

    def _start_keyframe(self, gray: np.ndarray, reg: Registration) -> None:
        self.tracker = Tracker(self.conf, self.drawing_size_m)
        self.tracker.start(gray, reg.frame, reg.H_drawing_from_frame, error_cm=reg.error_estimate_cm,
                           references=reg.references)
        self._root = reg.frame
        self._since_keyframe = 0
        self._pending = None   # a background result from before this keyframe is stale
        self.stats["keyframes"] += 1

    def _reanchor(self, gray: np.ndarray, reg: Registration) -> None:
        """Make this tracked frame the keyframe (fresh corners; its tracked H as the anchor)."""
        t = Tracker(self.conf, self.drawing_size_m)
        if t.start(gray, reg.frame, reg.H_drawing_from_frame, error_cm=reg.error_estimate_cm,
                   references=self.tracker.keyframe_references) > 0:
            self.tracker = t
            self.stats["reanchors"] += 1

    def _submit_background(self, image: np.ndarray, name: str, telemetry: Any, H_tracked: np.ndarray) -> None:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="keyframe")
        self._pending_tracked_H = np.asarray(H_tracked, float)
        self._pending = self._pool.submit(self._localise, image, name, telemetry)

    def _drop_pending(self) -> None:
        """Forget the background keyframe (stale: this frame is localised afresh), after it has
        finished where it already runs: the base registrar serves one thread at a time."""
        fut, self._pending = self._pending, None
        if fut is not None and not fut.cancel():
            try:
                fut.result()
            except Exception:       # its failure no longer matters
                pass

    def _adopt(self, wait: bool) -> bool:
        """Correct the track with the background keyframe once it is done (or ``wait``); True when done."""
        fut = self._pending
        if fut is None or (not wait and not fut.done()):
            return False
        self._pending = None
        try:
            reg = fut.result()
        except Exception as e:  # a failing base registrar is a failed keyframe, not a dead stream
            logger.warning("background keyframe failed: %s", e)
            reg = None
        if reg is None or not reg.ok or not self.tracker.anchored:
            self.stats["keyframe_failures"] += 1
            self._since_keyframe = max(0, self.conf.keyframe_interval - 5)  # try again soon
            return False
        # A keyframe that disagrees with the track by more than drift can explain is the outlier.
        w, h = reg.width, reg.height
        grid = np.vstack([image_corners_px(w, h), image_centre_px(w, h)])
        moved = np.linalg.norm(apply_homography(reg.H_drawing_from_frame, grid)
                               - apply_homography(self._pending_tracked_H, grid), axis=1)
        if not np.all(np.isfinite(moved)) or moved.max() > self.conf.max_correction_m:
            logger.info("background keyframe %s refused: it moves the track by %.2f m (limit %.2f m)",
                        reg.frame, float(np.nanmax(moved)) if np.isfinite(moved).any() else float("inf"),
                        self.conf.max_correction_m)
            self.stats["keyframe_failures"] += 1
            return False
        C = np.asarray(reg.H_drawing_from_frame, float) @ np.linalg.inv(self._pending_tracked_H)
        t = self.tracker
        t.anchor(C @ t.H_drawing_from_keyframe, error_cm=reg.error_estimate_cm, references=reg.references)
        self._root = reg.frame
        self.stats["keyframes"] += 1
        self.stats["background_keyframes"] += 1
        return True

    # -- one frame ------------------------------------------------------------------------------
    def register(self, image: np.ndarray, *, name: str, telemetry: Any = None) -> Registration:
        """Register one frame (BGR ``(H, W, 3)`` uint8) of the flight, in order."""
        t0 = time.perf_counter()
        gray = to_gray(image)
        h, w = gray.shape[:2]
        timings: dict[str, float] = {}
        self._adopt(wait=False)
        step = None
        if self.tracker.anchored:
            t = time.perf_counter()
            step = self.tracker.track(gray)
            timings["track_ms"] = (time.perf_counter() - t) * 1e3
        if step is not None and step.ok:
            reg = self.tracker.registration(step, name, w, h)
            reg = replace(reg, references=(f"keyframe:{self._root}",) + self.tracker.keyframe_references)
            self._since_keyframe += 1
            self.stats["tracked"] += 1
            if step.inliers < self.conf.reanchor_fraction * self.tracker.n_start:
                self._reanchor(gray, reg)
            if self._since_keyframe >= self.conf.keyframe_interval and self._pending is None:
                if self.conf.background:
                    self._submit_background(image, name, telemetry, reg.H_drawing_from_frame)
                    self._since_keyframe = 0
                else:
                    t = time.perf_counter()
                    kf = self._localise(image, name, telemetry)
                    timings["keyframe_ms"] = (time.perf_counter() - t) * 1e3
                    if kf.ok:
                        self._start_keyframe(gray, kf)
                        reg = kf
                    else:
                        self.stats["keyframe_failures"] += 1
                        self._since_keyframe = max(0, self.conf.keyframe_interval - 5)
            timings["total_ms"] = (time.perf_counter() - t0) * 1e3
            return replace(reg, latency_ms=timings["total_ms"], timings_ms={**reg.timings_ms, **timings})
        # No track (first frame, or lost): localise this frame now.
        lost_reason = None if step is None else step.reason
        if step is not None:
            self.stats["relocalisations"] += 1
        t = time.perf_counter()
        self._drop_pending()
        reg = self._localise(image, name, telemetry)
        timings["keyframe_ms"] = (time.perf_counter() - t) * 1e3
        if reg.ok:
            self._start_keyframe(gray, reg)
        else:
            self.tracker = Tracker(self.conf, self.drawing_size_m)
            self._pending = None
            if lost_reason:
                reg = replace(reg, reason=f"tracking lost ({lost_reason}); {reg.reason or reg.status}")
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return replace(reg, latency_ms=timings["total_ms"], timings_ms={**reg.timings_ms, **timings})


class EveryFrameRegistrar:
    """The paper's way, for comparison: the base method on every frame (no tracking)."""

    def __init__(self, base: FrameRegistrar) -> None:
        self.base = base

    def register(self, image: np.ndarray, *, name: str, telemetry: Any = None) -> Registration:
        t0 = time.perf_counter()
        try:
            reg = self.base.register(image, name=name, telemetry=telemetry)
        except Exception as e:
            reg = failed(name, "features", "error", f"{type(e).__name__}: {e}")
        return replace(reg, latency_ms=(time.perf_counter() - t0) * 1e3)

    def close(self) -> None:
        close = getattr(self.base, "close", None)
        if callable(close):
            close()
