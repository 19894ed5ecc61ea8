"""The ``features`` registration method: RootSIFT of the frame against a reference database.

A frame is registered onto the drawing through a reference photo that was registered to the
drawing once (``H_drawing_from_ref``):

1. RootSIFT on the frame, detected on a downscaled copy (``FeatureConf.detect_scale``) and
   capped to the ``n_features`` strongest keypoints; keypoints come back in full-resolution
   frame pixels.
2. One FLANN k-nearest-neighbour query against every reference's descriptors at once
   (:class:`sitelens.register.refdb.ReferenceDB` stacks them, each tagged with its reference),
   then Lowe's ratio test *within each reference* (the two nearest neighbours of the same
   reference), so that overlapping references do not cancel each other's matches.
3. The ratio-test matches vote for their reference; GPS (a drawing position and a radius)
   narrows the references that may be voted for; the ``top_k`` references by votes are tried.
4. Per candidate, a USAC_MAGSAC homography ``H_ref_from_frame``; it is accepted with at least
   ``min_inliers`` inliers and a plausible shape (the frame quad maps to a convex,
   orientation-keeping quad of plausible area) and, given a GPS position, a frame centre near it.
   Accepted references are grouped by agreement; the group with the most inliers wins (a close second
   group at another place is "ambiguous", a repetitive facade). Its best reference gives
   ``H_drawing_from_frame = H_drawing_from_ref · H_ref_from_frame``; with ``fuse_references`` the
   inliers of every reference of the group (mapped to drawing metres through their own
   ``H_drawing_from_ref``) join in one least-squares fit, which averages the references' own
   registration errors.

Frames of reference: frame pixels (u right, v down, origin top-left, pixel centres at integer
coordinates, OpenCV's convention); reference pixels likewise; drawing metres (x right, y up).

Speed (``benchmarks/features_speed.py``): SIFT dominates; at 1280×720 and the defaults a frame costs
about 110–120 ms of CPU (detect ≈ 75 %, FLANN ≈ 20 %, MAGSAC ≈ 2 %). OpenCV parallelises SIFT
and FLANN over ``cv2.getNumThreads()`` threads; this module never changes that process-wide
setting. A server that registers several frames at once in worker threads should call
``cv2.setNumThreads(1)`` itself so that the workers do not oversubscribe the cores.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from sitelens.errors import InputError
from sitelens.geo.homography import (apply_homography, compose, drawing_quad_problem, frame_quad, image_centre_px,
                                     image_corners_px, polygon_is_convex, signed_area)
from sitelens.io.images import to_gray
from sitelens.register.result import Registration, error_estimate_cm, failed

if TYPE_CHECKING:
    from sitelens.register.refdb import ReferenceDB

logger = logging.getLogger(__name__)

METHOD = "features"


@dataclass(frozen=True)
class FeatureConf:
    """Settings of the features method. ``name`` encodes those that the reference cache depends on.

    Frame side (per frame, no cache): ``n_features`` strongest SIFT keypoints detected on the frame
    scaled by ``detect_scale``. Reference side (cached): ``ref_n_features`` keypoints on each
    reference scaled so that its long side is at most ``ref_max_px``. Lengths in pixels are full
    resolution frame or reference pixels; ``gps_radius_m`` is drawing metres.
    """

    n_features: int = 1000            # keypoints kept on the frame (strongest by response)
    detect_scale: float = 0.5         # the frame is detected at this scale (0 < s ≤ 1)
    ref_n_features: int = 4000        # keypoints kept per reference
    ref_max_px: int = 1600            # references are detected with their long side at most this
    contrast_threshold: float = 0.02  # SIFT contrastThreshold (OpenCV's default 0.04 finds few on smooth walls)
    ratio: float = 0.8                # Lowe's ratio test, within one reference
    knn: int = 4                      # neighbours fetched over the stacked database
    flann_trees: int = 4              # randomized KD-trees of the index
    flann_checks: int = 24            # leaves visited per query
    min_keypoints: int = 30           # fewer on the frame: "no_texture"
    min_inliers: int = 20             # RANSAC inliers needed to accept a homography
    top_k: int = 4                    # candidate references tried by RANSAC
    ransac_px: float = 4.0            # MAGSAC threshold, reference pixels
    ransac_iters: int = 2000
    ransac_confidence: float = 0.999
    gps_radius_m: float = 15.0        # default narrowing radius (drawing metres) when a position is given
    gps_max_offset_m: float = 5.0     # with a position: the registered frame centre must lie this close to it
    min_area_ratio: float = 1e-3      # frame quad area in the reference / reference area: plausible band
    max_area_ratio: float = 100.0
    max_w_ratio: float = 10.0         # largest/smallest homogeneous w over the frame corners ("wildly non-affine")
    eval_grid: int = 8                # eval_grid × eval_grid frame points for error_estimate_cm
    estimate_in_hull: bool = True     # estimate at the grid points inside the inliers' convex hull (the seen facade)
    reference_error: bool = True      # add the references' own registration error (their pairs), fused or not
    fuse_references: bool = True      # fit one H to the inliers of every accepted reference that agrees with the best
    fuse_max_m: float = 0.25          # agreement: median drawing residual (m) of one reference's inliers under another's H
    ambiguity_ratio: float = 0.8      # a disagreeing group with this share of the best group's inliers: ambiguous

    def __post_init__(self) -> None:
        checks = [
            ("n_features", self.n_features >= 10), ("detect_scale", 0.0 < self.detect_scale <= 1.0),
            ("ref_n_features", self.ref_n_features >= 10), ("ref_max_px", self.ref_max_px >= 64),
            ("contrast_threshold", self.contrast_threshold > 0), ("ratio", 0.0 < self.ratio < 1.0),
            ("knn", self.knn >= 2), ("flann_trees", self.flann_trees >= 1), ("flann_checks", self.flann_checks >= 1),
            ("min_keypoints", self.min_keypoints >= 4), ("min_inliers", self.min_inliers >= 4),
            ("top_k", self.top_k >= 1), ("ransac_px", self.ransac_px > 0), ("ransac_iters", self.ransac_iters >= 10),
            ("ransac_confidence", 0.0 < self.ransac_confidence < 1.0), ("gps_radius_m", self.gps_radius_m > 0),
            ("gps_max_offset_m", self.gps_max_offset_m > 0),
            ("min_area_ratio", 0 < self.min_area_ratio < self.max_area_ratio), ("max_w_ratio", self.max_w_ratio > 1),
            ("fuse_max_m", self.fuse_max_m > 0), ("ambiguity_ratio", self.ambiguity_ratio > 0),
            ("eval_grid", self.eval_grid >= 2),
        ]
        for key, ok in checks:
            if not ok:
                raise InputError(f"FeatureConf.{key}: invalid value {getattr(self, key)!r}")

    @property
    def name(self) -> str:
        """Name of the reference-side settings, used in cache file names (``rootsift-n4000-m1600-c0.02-t4-pu``;
        ``pu``: keypoints from SIFT's precise 2× upscale, at pixel centres; caches written before it,
        with keypoints a quarter pixel off, are not reused)."""
        return (f"rootsift-n{self.ref_n_features}-m{self.ref_max_px}-c{self.contrast_threshold:g}"
                f"-t{self.flann_trees}-pu")

    @property
    def frame_name(self) -> str:
        """Name of the frame-side settings, for reports (``rootsift-n1000-s0.5``)."""
        return f"rootsift-n{self.n_features}-s{self.detect_scale:g}"


@dataclass(frozen=True)
class Features:
    """Keypoints and RootSIFT descriptors of one image.

    ``keypoints_px``: (N, 2) float32, full-resolution pixels of the image (pixel centres at integers).
    ``descriptors``: (N, 128) float32, RootSIFT (unit L2 norm, non-negative).
    ``width``/``height``: the full-resolution image size in pixels.
    """

    keypoints_px: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return int(len(self.keypoints_px))


def rootsift(descriptors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """RootSIFT (Arandjelović & Zisserman 2012): L1-normalise each SIFT descriptor, then square-root.

    ``descriptors``: (N, D) non-negative. Returns (N, D) float32 with unit L2 norm per row, so
    that the Euclidean distance between RootSIFT vectors is the Hellinger distance between the SIFT
    histograms. An all-zero row stays zero.
    """
    d = np.asarray(descriptors, dtype=np.float32)
    if d.ndim != 2:
        raise InputError(f"descriptors: expected an (N, D) array, got shape {d.shape}")
    if d.size and d.min() < 0:
        raise InputError("descriptors: SIFT descriptors are non-negative; got negative values")
    l1 = d.sum(axis=1, keepdims=True)
    return np.sqrt(d / np.maximum(l1, eps)).astype(np.float32)


def _detect(gray: np.ndarray, scale: float, n_features: int, contrast: float) -> Features:
    h, w = gray.shape
    small = gray if scale == 1.0 else cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))),
                                                  interpolation=cv2.INTER_AREA)
    # enable_precise_upscale: SIFT's first octave (the image upsampled 2×) otherwise puts every
    # keypoint a quarter pixel right of and below where it is, at every scale (measured: an image
    # and its 180° rotation disagree by 0.49 px; 0.00 px with it)
    sift = cv2.SIFT_create(nfeatures=n_features, contrastThreshold=contrast, enable_precise_upscale=True)
    kps, desc = sift.detectAndCompute(small, None)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), w, h)
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    if scale != 1.0:  # pixel centres: full = (small + 0.5) / s - 0.5, per axis with the true ratio
        sx, sy = small.shape[1] / w, small.shape[0] / h
        pts = (pts + 0.5) / np.array([sx, sy]) - 0.5
    if len(kps) > n_features:  # SIFT keeps ties at the cut; keep exactly the strongest n
        keep = np.argsort([-k.response for k in kps], kind="stable")[:n_features]
        pts, desc = pts[keep], desc[keep]
    return Features(pts.astype(np.float32), rootsift(desc), w, h)


def extract(image: np.ndarray, conf: FeatureConf = FeatureConf()) -> Features:
    """RootSIFT of a *frame*: detected at ``conf.detect_scale``, ``conf.n_features`` strongest kept.

    ``image``: (H, W[, 3]) uint8 (BGR or grey). Keypoints are returned in full-resolution pixels.
    """
    gray = to_gray(image, "frame")
    return _detect(gray, conf.detect_scale, conf.n_features, conf.contrast_threshold)


def extract_reference(image: np.ndarray, conf: FeatureConf = FeatureConf()) -> Features:
    """RootSIFT of a *reference* photo: long side scaled to at most ``conf.ref_max_px``, ``conf.ref_n_features`` kept."""
    gray = to_gray(image, "reference")
    scale = min(1.0, conf.ref_max_px / max(gray.shape))
    return _detect(gray, scale, conf.ref_n_features, conf.contrast_threshold)


# -- localisation -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Matches:
    """Ratio-test matches of a frame against the database: ``frame_idx``/``db_idx`` (K,), ``ref`` (K,) reference index."""

    frame_idx: np.ndarray
    db_idx: np.ndarray
    ref: np.ndarray


def ratio_matches(idx: np.ndarray, dist2: np.ndarray, ref_of: np.ndarray, ratio: float) -> Matches:
    """Lowe's ratio test within each reference, from a k-NN result over the stacked database.

    ``idx``/``dist2``: (Q, k) neighbour indices into the database and squared L2 distances (FLANN's
    order: nearest first); ``ref_of``: (M,) the reference of each database descriptor. For every
    query and every reference among its k neighbours, the nearest neighbour of that reference is
    a match when it is closer than ``ratio`` × the second nearest of the *same* reference (or, if
    that one is not among the k, the k-th neighbour's distance, a lower bound of it).
    """
    q, k = idx.shape
    valid = idx >= 0
    refs = np.where(valid, ref_of[np.clip(idx, 0, None)], -1)
    r2 = ratio * ratio
    fi, di, rr = [], [], []
    last = dist2[:, k - 1]
    for j in range(k - 1):
        rj = refs[:, j]
        first = valid[:, j].copy()
        for jj in range(j):
            first &= refs[:, jj] != rj
        second = last.copy()
        found = np.zeros(q, dtype=bool)
        for jj in range(j + 1, k):
            hit = (refs[:, jj] == rj) & ~found
            second = np.where(hit, dist2[:, jj], second)
            found |= hit
        ok = first & (dist2[:, j] < r2 * second)
        sel = np.nonzero(ok)[0]
        fi.append(sel)
        di.append(idx[sel, j])
        rr.append(rj[sel])
    return Matches(np.concatenate(fi).astype(np.int64), np.concatenate(di).astype(np.int64),
                   np.concatenate(rr).astype(np.int64))


def frame_grid_px(width: int, height: int, n: int) -> np.ndarray:
    """An n × n grid of frame pixels spanning the frame (5% inside its borders), (n², 2)."""
    us = np.linspace(0.05 * width, 0.95 * width, n)
    vs = np.linspace(0.05 * height, 0.95 * height, n)
    return np.array([(u, v) for v in vs for u in us], dtype=np.float64)


def _shape_problem(H_ref_from_frame: np.ndarray, width: int, height: int, ref_size: tuple[int, int],
                   conf: FeatureConf) -> str | None:
    """Why ``H_ref_from_frame`` is implausible, or None. The frame quad must stay in front (w > 0),
    keep its orientation, be convex, of plausible area in the reference, and not wildly projective."""
    quad, w, problem = frame_quad(H_ref_from_frame, width, height)
    if problem is not None:
        return problem
    w = np.abs(w)
    if w.max() / w.min() > conf.max_w_ratio:
        return f"wildly non-affine (corner scale ratio {w.max() / w.min():.1f} > {conf.max_w_ratio:g})"
    signed = signed_area(quad)
    if signed <= 0:  # TL, TR, BR, BL is clockwise on screen = positive area with v down
        return "the homography mirrors the frame"
    ratio = signed / float(ref_size[0] * ref_size[1])
    if not conf.min_area_ratio <= ratio <= conf.max_area_ratio:
        return f"implausible area (frame covers {ratio:.3g}× the reference)"
    return None


def _inside_hull(grid_px: np.ndarray, points_px: np.ndarray, min_keep: int = 4) -> np.ndarray:
    """The grid points (M, 2) inside the convex hull of ``points_px`` (N, 2): the part of the frame where the
    matched facade is seen. Falls back to the hull's own vertices when fewer than ``min_keep`` grid points are in."""
    hull = cv2.convexHull(points_px.astype(np.float32))
    inside = np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), False) >= 0 for u, v in grid_px])
    if inside.sum() >= min_keep:
        return grid_px[inside]
    return hull.reshape(-1, 2).astype(np.float64)


def _corners(width: int, height: int) -> np.ndarray:
    """The frame's corners TL, TR, BR, BL in pixels, (4, 2) (pixel centres at integers)."""
    return image_corners_px(width, height)


@dataclass(frozen=True)
class _Candidate:
    """A reference whose homography was accepted: its RANSAC inliers in frame pixels and drawing metres."""

    ref: int
    H_ref_from_frame: np.ndarray
    H_drawing_from_frame: np.ndarray
    src_px: np.ndarray   # (K, 2) frame pixels
    dst_m: np.ndarray    # (K, 2) drawing metres (reference pixels through H_drawing_from_ref)


def _agrees(seed: _Candidate, c: _Candidate, max_m: float) -> bool:
    """True when ``c``'s inliers lie where ``seed``'s homography puts them (median drawing residual < max_m)."""
    res = np.linalg.norm(apply_homography(seed.H_drawing_from_frame, c.src_px) - c.dst_m, axis=1)
    return bool(np.median(res) < max_m)


def _clusters(accepted: list[_Candidate], conf: FeatureConf) -> list[list[_Candidate]]:
    """Group the accepted references by agreement, strongest first; each group is seeded by its
    reference with the most inliers. Two groups mean the frame matched two different places (a
    repetitive facade); the group with the most inliers in all wins. Sorted by total inliers."""
    groups: list[list[_Candidate]] = []
    for c in sorted(accepted, key=lambda c: -len(c.src_px)):
        for g in groups:
            if _agrees(g[0], c, conf.fuse_max_m):
                g.append(c)
                break
        else:
            groups.append([c])
    return sorted(groups, key=lambda g: -sum(len(c.src_px) for c in g))


def _fuse(used: list[_Candidate], width: int, height: int) -> np.ndarray | None:
    """One ``H_drawing_from_frame`` fitted (least squares) to the inliers of agreeing references, each mapped
    to drawing metres through its own ``H_drawing_from_ref``: averages the references' registration errors
    and spreads the points over more of the frame. None when the fit is implausible."""
    src = np.concatenate([c.src_px for c in used])
    dst = np.concatenate([c.dst_m for c in used])
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None or not np.isfinite(H).all() or abs(H[2, 2]) < 1e-12:
        return None
    H = H / H[2, 2]
    quad = apply_homography(H, _corners(width, height))
    if not (np.isfinite(quad).all() and polygon_is_convex(quad)):
        return None
    return H


def _with_reference_error(est_cm: float, db: "ReferenceDB", used: list[_Candidate], grid_px: np.ndarray) -> float:
    """Add, in quadrature, the error of the references' own registrations at the frame's grid.

    The frame's inliers only measure how well the frame fits the references; each reference's
    ``H_drawing_from_ref`` (fitted once to a surveyor's clicked pairs) carries its own error into every
    frame registered through it. It is estimated with the same covariance propagation from the
    reference's pairs, at the frame grid mapped into the reference; with several references the
    independent errors are averaged with the share of inliers each contributes. References with < 5
    pairs add nothing (unknown)."""
    n_total = sum(len(c.src_px) for c in used)
    var = 0.0
    for c in used:
        ppx, pm = db.reference_pairs(c.ref)
        if len(ppx) < 5:
            continue
        e = error_estimate_cm(db.H_drawing_from_ref[c.ref], ppx, pm, apply_homography(c.H_ref_from_frame, grid_px))
        if np.isfinite(e):
            var += (len(c.src_px) / n_total * e) ** 2
    return float(np.sqrt(est_cm ** 2 + var))


def localize_features(image: np.ndarray, db: "ReferenceDB", *, name: str, conf: FeatureConf = FeatureConf(),
                      near_drawing_m: tuple[float, float] | None = None,
                      near_radius_m: float | None = None) -> Registration:
    """Register one frame onto the drawing through the reference database.

    ``image``: (H, W[, 3]) uint8 frame. ``near_drawing_m``: an approximate drawing position (metres)
    of the frame centre, e.g. from the gps method; then only references whose drawing footprint lies
    within ``near_radius_m`` (default ``conf.gps_radius_m``) are candidates, or all of them if none is
    (logged); when some are, a homography that puts the frame centre more than ``conf.gps_max_offset_m``
    from that position is rejected (a repetitive facade matched at the wrong place). Returns a :class:`Registration` with method ``"features"``; statuses ``ok``,
    ``no_texture``, ``no_candidates``, ``too_few_inliers``, ``degenerate``, each with a reason.
    ``timings_ms`` holds ``detect``, ``match``, ``ransac`` (and ``error_estimate``); ``references`` the
    references used (the best first, then those fused with it), then the other candidates tried;
    ``inliers`` counts the RANSAC inliers of the references used. An ambiguous match (two groups of
    references put the frame at different places with similar support) is ``degenerate`` with a
    reason starting "ambiguous". Never raises for image content; raises :class:`InputError` for a
    malformed image array.
    """
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    gray = to_gray(image, name)
    height, width = gray.shape

    def fail(status: Any, reason: str) -> Registration:
        return failed(name, METHOD, status, reason, width=width, height=height,
                      latency_ms=(time.perf_counter() - t0) * 1e3, timings_ms=dict(timings))

    feats = _detect(gray, conf.detect_scale, conf.n_features, conf.contrast_threshold)
    t1 = time.perf_counter()
    timings["detect"] = (t1 - t0) * 1e3
    if len(feats) < conf.min_keypoints:
        return fail("no_texture", f"only {len(feats)} keypoints on the frame (need {conf.min_keypoints})")
    if db.n_references == 0 or db.n_descriptors == 0:
        return fail("no_candidates", "the reference database is empty")

    allowed = np.ones(db.n_references, dtype=bool)
    check_centre = False
    if near_drawing_m is not None:
        radius = conf.gps_radius_m if near_radius_m is None else float(near_radius_m)
        near = db.references_near(near_drawing_m, radius)
        if len(near):
            allowed[:] = False
            allowed[near] = True
            check_centre = True
        else:
            logger.info("%s: no reference footprint within %.1f m of drawing (%.2f, %.2f); trying all %d",
                        name, radius, near_drawing_m[0], near_drawing_m[1], db.n_references)

    idx, dist2 = db.knn(feats.descriptors, conf.knn, conf.flann_checks)
    m = ratio_matches(idx, dist2, db.ref_of, conf.ratio)
    keep = allowed[m.ref]
    m = Matches(m.frame_idx[keep], m.db_idx[keep], m.ref[keep])
    votes = np.bincount(m.ref, minlength=db.n_references)
    order = [int(r) for r in np.argsort(-votes, kind="stable")[:conf.top_k] if votes[r] > 0]
    t2 = time.perf_counter()
    timings["match"] = (t2 - t1) * 1e3
    if not order:
        timings["ransac"] = 0.0
        return fail("no_candidates", f"no ratio-test match with any of {int(allowed.sum())} candidate references")

    accepted: list[_Candidate] = []
    best_count, best_count_ref, tried = 0, order[0], 0
    problems: list[str] = []
    conflicts: list[str] = []   # matched a similar-looking place that GPS rules out (repetitive facades)
    for r in order:
        if votes[r] < conf.min_inliers:  # cannot reach min_inliers; sorted, so neither can the rest
            break
        tried += 1
        sel = np.nonzero(m.ref == r)[0]
        src = feats.keypoints_px[m.frame_idx[sel]].astype(np.float64)
        dst = db.keypoints_px[m.db_idx[sel]].astype(np.float64)
        H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, conf.ransac_px,
                                     maxIters=conf.ransac_iters, confidence=conf.ransac_confidence)
        if H is None or mask is None:
            continue
        mask = mask.ravel().astype(bool)
        n_in = int(mask.sum())
        logger.debug("%s: candidate %s: %d votes, %d inliers", name, db.ids[r], int(votes[r]), n_in)
        if n_in > best_count:
            best_count, best_count_ref = n_in, r
        if n_in < conf.min_inliers:
            continue
        problem = _shape_problem(H, width, height, db.ref_size(r), conf)
        if problem is not None:
            problems.append(f"{db.ids[r]}: {problem}")
            continue
        H_drawing_from_frame = compose(db.H_drawing_from_ref[r], H)
        problem = drawing_quad_problem(H_drawing_from_frame, width, height)   # a mirrored reference, say
        if problem is not None:
            problems.append(f"{db.ids[r]}: {problem}")
            continue
        if check_centre:
            centre = apply_homography(H_drawing_from_frame, image_centre_px(width, height)[None])[0]
            off = float(np.hypot(centre[0] - near_drawing_m[0], centre[1] - near_drawing_m[1]))
            if off > conf.gps_max_offset_m:
                conflicts.append(f"{db.ids[r]}: frame centre {off:.1f} m from the GPS position "
                                 f"(limit {conf.gps_max_offset_m:g} m)")
                continue
        accepted.append(_Candidate(r, H, H_drawing_from_frame, src[mask],
                                   apply_homography(db.H_drawing_from_ref[r], dst[mask])))
    t3 = time.perf_counter()
    timings["ransac"] = (t3 - t2) * 1e3

    if not accepted:
        if problems:
            return fail("degenerate", "; ".join(problems + conflicts))
        if conflicts:
            return fail("no_candidates", "no candidate agrees with the GPS position: " + "; ".join(conflicts))
        if not tried:
            return fail("too_few_inliers",
                        f"best reference {db.ids[order[0]]} had only {int(votes[order[0]])} ratio-test matches "
                        f"(need {conf.min_inliers} inliers)")
        return fail("too_few_inliers",
                    f"best reference {db.ids[best_count_ref]} had {best_count} inliers "
                    f"({int(votes[best_count_ref])} matches; need {conf.min_inliers})")

    groups = _clusters(accepted, conf)
    support = [sum(len(c.src_px) for c in g) for g in groups]
    if len(groups) > 1 and support[1] >= conf.ambiguity_ratio * support[0]:
        where = [apply_homography(g[0].H_drawing_from_frame, image_centre_px(width, height)[None])[0] for g in groups[:2]]
        return fail("degenerate",
                    f"ambiguous: {db.ids[groups[0][0].ref]} ({support[0]} inliers) and {db.ids[groups[1][0].ref]} "
                    f"({support[1]} inliers) put the frame centre {np.linalg.norm(where[0] - where[1]):.1f} m apart "
                    "(a repetitive facade; GPS would tell them apart)")
    used = groups[0] if conf.fuse_references else groups[0][:1]
    H_drawing_from_frame = used[0].H_drawing_from_frame
    if len(used) > 1:
        H_fused = _fuse(used, width, height)
        if H_fused is None:
            used = used[:1]
        else:
            H_drawing_from_frame = H_fused
    src_px = np.concatenate([c.src_px for c in used])
    dst_m = np.concatenate([c.dst_m for c in used])
    grid = frame_grid_px(width, height, conf.eval_grid)
    if conf.estimate_in_hull:
        grid = _inside_hull(grid, src_px)
    est = error_estimate_cm(H_drawing_from_frame, src_px, dst_m, grid)
    if conf.reference_error:
        est = _with_reference_error(est, db, used, grid)
    refs = tuple(db.ids[c.ref] for c in used)
    refs += tuple(db.ids[o] for o in order if db.ids[o] not in refs)
    timings["error_estimate"] = (time.perf_counter() - t3) * 1e3
    return Registration(frame=name, method=METHOD, status="ok", width=width, height=height,
                        H_drawing_from_frame=H_drawing_from_frame, inliers=int(len(src_px)), references=refs,
                        latency_ms=(time.perf_counter() - t0) * 1e3,
                        error_estimate_cm=est if np.isfinite(est) else None, timings_ms=timings)


def __getattr__(attr: str) -> Any:  # re-export the database without an import cycle (PEP 562)
    if attr in ("ReferenceDB", "extract_reference_features"):
        from sitelens.register import refdb

        return getattr(refdb, attr)
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")
