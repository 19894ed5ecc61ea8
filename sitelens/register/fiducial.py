"""Fiducial registration: ArUco markers with known drawing positions → ``H_drawing_from_frame``.

Detection runs OpenCV 5's :class:`cv2.aruco.ArucoDetector` without corner refinement (fast);
the corners are then refined only in small windows around each detected marker:

- ``"edges"`` (default, the most accurate): each of the marker's four outer edges is located to
  sub-pixel precision on profiles across it (the centroid of the dark→light gradient over a
  window centred on the previous estimate), a Huber-weighted total-least-squares line (what
  ``cv2.fitLine(DIST_HUBER)`` fits, vectorised over all edges) goes through those points, and
  adjacent lines are intersected; three passes.
- ``"apriltag"``: the detector with ``CORNER_REFINE_APRILTAG`` run on a crop around each marker
  (not on the whole frame), mapped back and shifted by ``-apriltag_offset_px``: OpenCV's AprilTag
  path reports corners +0.5 px right and down of OpenCV's own convention (measured against exact
  synthetic truth: +0.45…+0.50 px on both axes).
- ``"subpix"``: ``cv2.cornerSubPix`` on the coarse corners (the fastest refinement).
- ``"contour"``: the detector's own ``CORNER_REFINE_CONTOUR``.
- ``"none"``: the coarse polygon corners.

Measured corner errors against exact truth (``benchmarks/fiducial_speed.py``), median px:
rendered boards edges 0.012, apriltag 0.21, subpix 0.23, none 0.72; the synthetic facade scene
edges 0.13–0.15, apriltag 0.22, subpix 0.33, none 0.68.

Frames of reference: frame pixels (u right, v down, origin top-left, pixel centres at integer
coordinates — OpenCV's convention); drawing metres (x right, y up, origin bottom-left).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from sitelens.errors import InputError
from sitelens.geo.homography import apply_homography, drawing_quad_problem, is_degenerate, normalize
from sitelens.io.images import to_gray
from sitelens.io.markers import MarkerMap, dictionary_size, get_dictionary
from sitelens.register.result import Registration, error_estimate_cm, failed

logger = logging.getLogger(__name__)

Refinement = Literal["edges", "apriltag", "subpix", "contour", "none"]
REFINEMENTS: tuple[str, ...] = ("edges", "apriltag", "subpix", "contour", "none")


@dataclass(frozen=True)
class FiducialConf:
    """Settings of fiducial registration.

    ``refinement``: how detected corners are refined (see the module docstring).
    ``min_markers``: fewer map markers seen than this → status ``no_markers``.
    ``min_ransac_markers``: from this many markers on, outlier corners are rejected with USAC
    (MAGSAC++) at ``ransac_px`` pixels; below it, a plain least-squares fit of all corners.
    ``detect_scale``: detect on the frame resized by this factor (≤ 1), refine at full resolution.
    ``adaptive_thresh_win_step`` / ``min_marker_perimeter_rate`` / ``pixels_per_cell`` /
    ``use_aruco3``: passed to ``cv2.aruco.DetectorParameters`` (``adaptiveThreshWinSizeStep``,
    ``minMarkerPerimeterRate``, ``perspectiveRemovePixelPerCell``, ``useAruco3Detection``);
    8 pixels per cell (OpenCV's default is 4) reads the bits of 12–20 px markers more often; a
    window step of 20 (threshold windows 3 and 23 px, OpenCV's default 10 adds 13) costs a third
    less CPU and lost 2 of 310 visible markers on the synthetic facade.
    ``edge_passes``: passes of the edge fit; ``edge_min_good_fraction``: see :func:`refine_edges`
    (markers failing it are dropped as partly hidden); markers whose shortest side spans fewer than
    ``edge_min_px_per_cell`` pixels per cell (9 px for a 4×4 marker) are dropped: at that size
    their corners are off by up to 1.3 px, several cm at the distance where they look that small
    (with ``cornerSubPix`` instead, worse still).
    ``apriltag_offset_px``: subtracted from AprilTag corners.
    ``grid``: (columns, rows) of the frame grid on which ``error_estimate_cm`` is evaluated.
    ``max_rms_px``: two or more markers whose corners fit one homography only this badly (RMS
    pixels, the map's corners projected into the frame) are refused: misread ids, as a mirrored
    frame gives (185 px on the synthetic board), or a marker surveyed 15 cm off (8 px); a real
    lens's uncorrected distortion leaves about 1 px.
    """

    refinement: Refinement = "edges"
    min_markers: int = 1
    min_ransac_markers: int = 3
    ransac_px: float = 3.0
    detect_scale: float = 1.0
    adaptive_thresh_win_step: int = 20
    min_marker_perimeter_rate: float = 0.02
    pixels_per_cell: int = 8
    use_aruco3: bool = False
    edge_passes: int = 3
    edge_min_good_fraction: float = 0.7
    edge_min_px_per_cell: float = 1.5
    apriltag_offset_px: float = 0.5
    grid: tuple[int, int] = (9, 5)
    max_rms_px: float = 6.0

    def __post_init__(self) -> None:
        if self.refinement not in REFINEMENTS:
            raise InputError(f"fiducial refinement {self.refinement!r} is not one of {', '.join(REFINEMENTS)}")
        if self.min_markers < 1:
            raise InputError(f"fiducial min_markers must be ≥ 1, got {self.min_markers}")
        if not 0.1 <= self.detect_scale <= 1.0:
            raise InputError(f"fiducial detect_scale must lie in [0.1, 1], got {self.detect_scale}")
        if self.ransac_px <= 0:
            raise InputError(f"fiducial ransac_px must be > 0, got {self.ransac_px}")
        if not self.max_rms_px > 0:
            raise InputError(f"fiducial max_rms_px must be > 0, got {self.max_rms_px}")
        if self.edge_passes < 1:
            raise InputError(f"fiducial edge_passes must be ≥ 1, got {self.edge_passes}")


def _detector(dictionary: cv2.aruco.Dictionary, conf: FiducialConf, method: int) -> cv2.aruco.ArucoDetector:
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = method
    p.adaptiveThreshWinSizeStep = int(conf.adaptive_thresh_win_step)
    p.minMarkerPerimeterRate = float(conf.min_marker_perimeter_rate)
    p.perspectiveRemovePixelPerCell = int(conf.pixels_per_cell)
    p.useAruco3Detection = bool(conf.use_aruco3)
    return cv2.aruco.ArucoDetector(dictionary, p)


def _as_dictionary(dictionary: str | cv2.aruco.Dictionary) -> cv2.aruco.Dictionary:
    return get_dictionary(dictionary) if isinstance(dictionary, str) else dictionary


def _coarse(gray: np.ndarray, dictionary: cv2.aruco.Dictionary, conf: FiducialConf, method: int) -> dict[int, np.ndarray]:
    """Detected markers (id → (4, 2) px, TL TR BR BL); ids seen twice are dropped as ambiguous."""
    det = _detector(dictionary, conf, method)
    s = conf.detect_scale
    img = gray if s >= 1.0 else cv2.resize(gray, (max(1, round(gray.shape[1] * s)), max(1, round(gray.shape[0] * s))),
                                           interpolation=cv2.INTER_AREA)   # at least 1 px: a tiny frame at a small scale
    corners, ids, _ = det.detectMarkers(img)
    out: dict[int, np.ndarray] = {}
    seen: set[int] = set()
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel()):
        i = int(i)
        q = c.reshape(4, 2).astype(np.float64)
        if s < 1.0:  # pixel centres: x_full = (x_small + 0.5) / s − 0.5
            q = (q + 0.5) / s - 0.5
        if i in seen:
            out.pop(i, None)
            logger.debug("marker %d detected twice; dropped as ambiguous", i)
            continue
        seen.add(i)
        out[i] = q
    return out


def _min_side_px(q: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1).min())


def _cell_px(q: np.ndarray, marker_bits: int) -> float:
    side = float(np.mean(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)))
    return side / (marker_bits + 2)


def _fit_lines(pts: np.ndarray, w: np.ndarray, iters: int = 3, huber_px: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Weighted total-least-squares lines through ``pts: (E, S, 2)`` with weights ``w: (E, S)``.

    Huber-reweighted (``iters`` rounds, threshold ``huber_px``) like ``cv2.fitLine(DIST_HUBER)``,
    vectorised over the E lines. Returns (centroids (E, 2), unit normals (E, 2)).
    """
    wr = w.astype(np.float64).copy()
    for _ in range(iters):
        sw = np.maximum(wr.sum(1, keepdims=True), 1e-12)
        c = (wr[..., None] * pts).sum(1) / sw
        dx = pts - c[:, None, :]
        cxx = (wr * dx[..., 0] ** 2).sum(1)
        cyy = (wr * dx[..., 1] ** 2).sum(1)
        cxy = (wr * dx[..., 0] * dx[..., 1]).sum(1)
        theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # direction of largest spread
        n = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
        r = np.abs(np.einsum("esj,ej->es", dx, n))
        wr = w * np.where(r <= huber_px, 1.0, huber_px / np.maximum(r, 1e-12))
    return c, n


def _intersect_all(c: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Corners of M quads from their edge lines: ``c, n: (M, 4, 2)`` (edge k runs corner k → k+1).

    Corner k is where edge k−1 meets edge k. Returns (M, 4, 2); non-finite where two lines are parallel.
    """
    L = np.concatenate([n, -np.einsum("mkj,mkj->mk", n, c)[..., None]], axis=-1)  # (M, 4, 3)
    X = np.cross(np.roll(L, 1, axis=1), L)
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[..., :2] / X[..., 2:3]


def refine_edges(gray: np.ndarray, corners: dict[int, np.ndarray], marker_bits: int, *,
                 passes: int = 3, samples: int = 32, trim: float = 0.05, step_px: float = 0.5,
                 min_good_fraction: float = 0.7, step_ratio: float = 0.35) -> dict[int, np.ndarray]:
    """Sub-pixel corners from line fits to each marker's four outer (dark→light) edges.

    ``corners``: id → (4, 2) coarse corners in frame pixels. Along each edge (its middle
    ``1 − 2·trim``), ``samples`` profiles are read across the edge (bilinear, ``step_px`` apart;
    0.25 px gives the same accuracy);
    the edge point on each is the centroid of the positive outward gradient along it. The
    profile half-length is 0.8 cell (≤ 6 px) on the first pass and 0.6 cell (1.5–3 px) after,
    so it never reaches the marker's inner bits. A Huber-weighted line is fitted to each edge's
    points, weighted by the rise, and adjacent lines are intersected. A marker is left out when an
    edge has under ``min_good_fraction`` of its profiles rising by more than ``step_ratio`` of the
    marker's 90th-percentile rise: an occluder or a dark background along part of the edge, which
    makes the detector's own corners wrong too (a cast shadow, at about half the light, passes);
    or when a corner would move more than 4 px from the coarse one.
    Returns id → (4, 2) refined corners, float64.
    """
    if not corners:
        return {}
    ids = list(corners)
    Q = np.stack([np.asarray(corners[i], np.float64) for i in ids])  # (M, 4, 2)
    # Work on a float copy of just the region around the markers; coordinates stay frame pixels.
    h, w = gray.shape
    x0, y0 = (int(max(np.floor(Q[..., k].min()) - 12, 0)) for k in (0, 1))
    x1, y1 = int(min(np.ceil(Q[..., 0].max()) + 13, w)), int(min(np.ceil(Q[..., 1].max()) + 13, h))
    g = gray[y0:y1, x0:x1].astype(np.float32)
    shift = np.array([x0, y0], np.float64)
    Q0 = Q.copy()
    M = len(ids)
    # Cell size across each edge (M, 4): the marker's extent along that edge's normal is the
    # length of its two neighbouring edges, which foreshortening can make far from the mean side.
    lengths = np.linalg.norm(np.roll(Q, -1, axis=1) - Q, axis=2)
    cells = (np.roll(lengths, 1, axis=1) + np.roll(lengths, -1, axis=1)) / 2 / (marker_bits + 2)
    alive = np.ones(M, bool)
    s = np.linspace(trim, 1 - trim, samples)
    for it in range(passes):
        R = np.clip(0.8 * cells, 2.0, 6.0) if it == 0 else np.clip(0.6 * cells, 1.5, 3.0)
        Rmax = float(R.max())
        t = np.arange(-Rmax, Rmax + 1e-9, step_px)  # (T,)
        a = Q
        b = np.roll(Q, -1, axis=1)
        d = b - a
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        nrm = np.stack([d[..., 1], -d[..., 0]], axis=-1)  # (M, 4, 2)
        outward = np.einsum("mkj,mkj->mk", (a + b) / 2 - Q.mean(axis=1, keepdims=True), nrm) > 0
        nrm = np.where(outward[..., None], nrm, -nrm)
        base = a[:, :, None, :] + s[None, None, :, None] * (b - a)[:, :, None, :]  # (M, 4, S, 2)
        P = base[..., None, :] + t[None, None, None, :, None] * nrm[:, :, None, None, :]  # (M, 4, S, T, 2)
        flat = (P - shift).reshape(-1, len(t), 2).astype(np.float32)
        prof = cv2.remap(g, np.ascontiguousarray(flat[..., 0]), np.ascontiguousarray(flat[..., 1]),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        prof = prof.reshape(M, 4, samples, len(t))
        grad = np.clip(np.diff(prof, axis=-1), 0.0, None)  # dark (inside) → light (outside)
        tm = (t[:-1] + t[1:]) / 2
        inside = np.abs(tm)[None, None, :] <= R[:, :, None]  # (M, 4, T-1)
        grad = grad * inside[:, :, None, :]
        # Centroid of the gradient over the whole window, which is centred on the previous fit:
        # exact for a box-filtered step, and free of the truncation bias that a window around the
        # (noisy) gradient peak has (measured: median corner error 0.12 px → 0.02 px).
        off = (grad * tm).sum(-1) / np.maximum(grad.sum(-1), 1e-9)  # (M, 4, S)
        step = grad.sum(-1)  # (M, 4, S): the dark→light rise across each profile, grey levels
        ref = np.percentile(step.reshape(M, -1), 90, axis=1)[:, None, None]
        good = step > np.maximum(4.0, step_ratio * ref)
        alive &= (good.mean(-1) >= min_good_fraction).all(-1)
        pts = base + off[..., None] * nrm[:, :, None, :]
        c, n = _fit_lines(pts.reshape(M * 4, samples, 2), (good * step).reshape(M * 4, samples))
        newQ = _intersect_all(c.reshape(M, 4, 2), n.reshape(M, 4, 2))
        ok = np.isfinite(newQ).all(axis=(1, 2)) & (np.abs(np.nan_to_num(newQ - Q0, nan=1e9)).max(axis=(1, 2)) <= 4.0)
        alive &= ok
        Q = np.where(alive[:, None, None], newQ, Q)
    out = {i: Q[m] for m, i in enumerate(ids) if alive[m]}
    if len(out) < len(ids):
        logger.debug("edge fit failed for markers %s", sorted(set(ids) - set(out)))
    return out


def refine_subpix(gray: np.ndarray, corners: dict[int, np.ndarray], marker_bits: int) -> dict[int, np.ndarray]:
    """``cv2.cornerSubPix`` on each marker's corners, window ≈ 0.4 cell (2–5 px)."""
    out: dict[int, np.ndarray] = {}
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    for i, q in corners.items():
        win = int(np.clip(round(0.4 * _cell_px(q, marker_bits)), 2, 5))
        pts = np.ascontiguousarray(q.astype(np.float32).reshape(-1, 1, 2))
        cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), crit)
        out[i] = pts.reshape(4, 2).astype(np.float64)
    return out


def refine_apriltag(gray: np.ndarray, corners: dict[int, np.ndarray], dictionary: cv2.aruco.Dictionary,
                    conf: FiducialConf, *, margin: float = 0.35) -> dict[int, np.ndarray]:
    """OpenCV's AprilTag corner refinement run on a crop around each marker (not the whole frame).

    Corners come back shifted by ``-conf.apriltag_offset_px``; markers not re-detected in
    their crop are left out.
    """
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    p.minMarkerPerimeterRate = 0.3
    det = cv2.aruco.ArucoDetector(dictionary, p)
    h, w = gray.shape
    out: dict[int, np.ndarray] = {}
    for i, q in corners.items():
        side = float(np.mean(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)))
        m = margin * side + 4
        x0, y0 = int(max(np.floor(q[:, 0].min() - m), 0)), int(max(np.floor(q[:, 1].min() - m), 0))
        x1, y1 = int(min(np.ceil(q[:, 0].max() + m) + 1, w)), int(min(np.ceil(q[:, 1].max() + m) + 1, h))
        c, ids, _ = det.detectMarkers(np.ascontiguousarray(gray[y0:y1, x0:x1]))
        if ids is None:
            continue
        for cc, j in zip(c, ids.ravel()):
            if int(j) == i:
                out[i] = cc.reshape(4, 2).astype(np.float64) + (x0, y0) - conf.apriltag_offset_px
                break
    if len(out) < len(corners):
        logger.debug("AprilTag refinement lost markers %s", sorted(set(corners) - set(out)))
    return out


def detect_markers(gray: np.ndarray, dictionary: str | cv2.aruco.Dictionary, conf: FiducialConf = FiducialConf(),
                   *, timings_ms: dict[str, float] | None = None,
                   rejected: list[int] | None = None) -> dict[int, np.ndarray]:
    """Detect ArUco markers and refine their corners as ``conf.refinement`` says.

    ``gray``: (H, W) uint8. ``dictionary``: a ``cv2.aruco.DICT_*`` name or a Dictionary.
    Returns id → (4, 2) float64 corners in frame pixels, OpenCV order (TL, TR, BR, BL of the
    marker), pixel centres at integer coordinates. Ids detected twice are dropped. With
    ``"edges"``, markers too small for edge fits and markers whose edges are partly hidden are
    dropped; with ``"apriltag"``, a marker not re-detected in its crop is dropped. The ids of
    detected but dropped markers are appended to ``rejected`` when given; ``detect`` and
    ``refine`` milliseconds are written into ``timings_ms`` when given.
    """
    gray = to_gray(gray)
    d = _as_dictionary(dictionary)
    bits = int(d.markerSize)
    t0 = time.perf_counter()
    method = cv2.aruco.CORNER_REFINE_CONTOUR if conf.refinement == "contour" else cv2.aruco.CORNER_REFINE_NONE
    coarse = _coarse(gray, d, conf, method)
    t1 = time.perf_counter()
    if conf.refinement == "edges":
        small = {i: q for i, q in coarse.items() if _min_side_px(q) < conf.edge_min_px_per_cell * (bits + 2)}
        out = refine_edges(gray, {i: q for i, q in coarse.items() if i not in small}, bits,
                           passes=conf.edge_passes, min_good_fraction=conf.edge_min_good_fraction)
        dropped = sorted(set(coarse) - set(out) - set(small))
        if dropped:
            logger.debug("markers %s dropped: their edges are partly hidden or unfit", dropped)
        if small:
            logger.debug("markers %s dropped: under %.3g px per cell", sorted(small), conf.edge_min_px_per_cell)
    elif conf.refinement == "apriltag":
        out = refine_apriltag(gray, coarse, d, conf)
    elif conf.refinement == "subpix":
        out = refine_subpix(gray, coarse, bits)
    else:
        out = coarse
    t2 = time.perf_counter()
    if rejected is not None:
        rejected.extend(sorted(set(coarse) - set(out)))
    if timings_ms is not None:
        timings_ms["detect"] = (t1 - t0) * 1000
        timings_ms["refine"] = (t2 - t1) * 1000
    return out


def frame_grid(width: int, height: int, grid: tuple[int, int] = (9, 5)) -> np.ndarray:
    """(grid[0]·grid[1], 2) pixel points spread evenly over a frame (cell centres)."""
    us = (np.arange(grid[0]) + 0.5) * width / grid[0]
    vs = (np.arange(grid[1]) + 0.5) * height / grid[1]
    return np.array([(u, v) for v in vs for u in us], dtype=np.float64)


def fit_marker_homography(detected: dict[int, np.ndarray], marker_map: MarkerMap, conf: FiducialConf
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]] | None:
    """``H_drawing_from_frame`` from the corners of detected map markers.

    Returns (H (3, 3), src_px (N, 2) inlier corners, dst_m (N, 2) their drawing positions,
    marker ids with at least one inlier corner), or None when the corners are degenerate.
    With ≥ ``conf.min_ransac_markers`` markers, USAC/MAGSAC++ on ``H_frame_from_drawing`` at
    ``conf.ransac_px`` pixels rejects outlier corners first (when it finds no model, all corners
    are kept: ``localize_fiducial`` refuses a fit past ``conf.max_rms_px``, and below it the
    residuals show in ``error_estimate_cm``); the final fit is OpenCV's least squares
    (DLT + Levenberg–Marquardt, error measured in drawing metres) over the inliers.
    """
    ids = sorted(detected)
    src = np.concatenate([detected[i] for i in ids]).astype(np.float64)
    dst = np.concatenate([marker_map.corners_drawing_m[i] for i in ids]).astype(np.float64)
    owner = np.repeat(ids, 4)
    if is_degenerate(src) or is_degenerate(dst):
        return None
    keep = np.ones(len(src), bool)
    if len(ids) >= conf.min_ransac_markers:
        # USAC refuses orientation-reversing models (it returns None), and drawing metres (y up) →
        # frame pixels (y down) is one: fit from the drawing mirrored to y down; the mask is all we use.
        mirrored = dst * np.array([1.0, -1.0])
        H_f_d, mask = cv2.findHomography(mirrored, src, cv2.USAC_MAGSAC, conf.ransac_px, maxIters=2000,
                                         confidence=0.999)
        if H_f_d is not None and mask is not None and int(mask.sum()) >= 4:
            keep = mask.ravel().astype(bool)
        else:
            logger.debug("USAC found no homography for markers %s; fitting all corners", ids)
    if keep.sum() < 4 or is_degenerate(src[keep]):
        return None
    H, _ = cv2.findHomography(src[keep], dst[keep], 0)
    if H is None or not np.isfinite(H).all() or abs(H[2, 2]) < 1e-12:
        return None
    H = normalize(H)
    if not np.isfinite(apply_homography(H, src[keep])).all():
        return None
    used = sorted({int(i) for i in owner[keep]})
    return H, src[keep], dst[keep], used


def corner_rms_px(H_drawing_from_frame: np.ndarray, src_px: np.ndarray, dst_m: np.ndarray) -> float:
    """RMS distance (frame pixels) between detected corners ``src_px`` and their drawing positions
    ``dst_m`` mapped into the frame by the inverse of ``H_drawing_from_frame``."""
    back = apply_homography(np.linalg.inv(H_drawing_from_frame), dst_m)
    return float(np.sqrt(np.mean(np.sum((back - src_px) ** 2, axis=1))))


def localize_fiducial(image_bgr_or_gray: np.ndarray, marker_map: MarkerMap, *, name: str,
                      conf: FiducialConf = FiducialConf(), use_ids: set[int] | None = None,
                      dictionary: cv2.aruco.Dictionary | None = None) -> Registration:
    """Register one frame onto the drawing from the ArUco markers of ``marker_map`` it shows.

    ``image_bgr_or_gray``: (H, W) or (H, W, 3) uint8. Detected ids that are not in the map (or
    not in ``use_ids`` when given) are ignored. ``dictionary`` overrides the map's predefined
    dictionary (for a custom one, e.g. read from YAML). Returns a :class:`Registration` with
    method ``"fiducial"``: ``ok`` with ``H_drawing_from_frame`` (frame pixels → drawing metres),
    ``inliers`` = corners used, ``references`` = ``("marker:<id>", …)``, ``error_estimate_cm``
    over a grid of the frame and ``timings_ms`` {detect, refine, homography}; ``no_markers``
    (with a reason) when fewer than ``conf.min_markers`` map markers are seen; ``degenerate``
    when their corners admit no homography, one that is no view of the drawing, or one they fit
    worse than ``conf.max_rms_px``.
    """
    t0 = time.perf_counter()
    gray = to_gray(image_bgr_or_gray, name)
    h, w = gray.shape
    d = dictionary if dictionary is not None else get_dictionary(marker_map.dictionary)
    timings: dict[str, float] = {}
    allowed = set(marker_map.corners_drawing_m)
    if use_ids is not None:
        allowed &= {int(i) for i in use_ids}
    n_ids = dictionary_size(d)
    if any(i >= n_ids for i in allowed):
        raise InputError(f"marker map: ids {sorted(i for i in allowed if i >= n_ids)} are out of range "
                         f"for the dictionary ({n_ids} ids)")
    rejected: list[int] = []
    found = detect_markers(gray, d, conf, timings_ms=timings, rejected=rejected)
    seen = {i: q for i, q in found.items() if i in allowed}

    def total() -> float:
        return (time.perf_counter() - t0) * 1000

    if len(seen) < conf.min_markers:
        timings["homography"] = 0.0
        other = sorted(set(found) - allowed)
        unusable = sorted(set(rejected) & allowed)
        reason = (f"saw {len(seen)} of the map's markers, need {conf.min_markers}"
                  + (f"; dropped {unusable[:10]} as too small or partly hidden" if unusable else "")
                  + (f"; ignored ids not in use: {other[:10]}" if other else ""))
        return failed(name, "fiducial", "no_markers", reason, width=w, height=h,
                      latency_ms=total(), timings_ms=timings)
    t1 = time.perf_counter()
    fit = fit_marker_homography(seen, marker_map, conf)
    if fit is None:
        timings["homography"] = (time.perf_counter() - t1) * 1000
        return failed(name, "fiducial", "degenerate", f"the corners of markers {sorted(seen)} admit no homography",
                      width=w, height=h, latency_ms=total(), timings_ms=timings)
    H, src, dst, used = fit
    problem = drawing_quad_problem(H, w, h)
    if problem is not None:      # one small marker fits any H exactly: its frame may not be a view at all
        timings["homography"] = (time.perf_counter() - t1) * 1000
        return failed(name, "fiducial", "degenerate", f"markers {used}: {problem}",
                      width=w, height=h, latency_ms=total(), timings_ms=timings)
    rms = corner_rms_px(H, src, dst)
    if len(used) >= 2 and not rms <= conf.max_rms_px:
        timings["homography"] = (time.perf_counter() - t1) * 1000
        return failed(name, "fiducial", "degenerate",
                      f"the corners of markers {used} fit one view of the drawing only to {rms:.1f} px RMS "
                      f"(limit {conf.max_rms_px:g}): ids misread (a mirrored frame?) or markers placed wrongly in the map",
                      width=w, height=h, latency_ms=total(), timings_ms=timings)
    err = error_estimate_cm(H, src, dst, frame_grid(w, h, conf.grid))
    timings["homography"] = (time.perf_counter() - t1) * 1000
    return Registration(frame=name, method="fiducial", status="ok", width=w, height=h,
                        H_drawing_from_frame=H, inliers=int(len(src)),
                        references=tuple(f"marker:{i}" for i in used), latency_ms=total(),
                        error_estimate_cm=err, timings_ms=timings)
