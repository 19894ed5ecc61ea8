"""Homographies between image pixels and drawing metres.

Every homography is named ``H_<to>_from_<from>`` and maps homogeneous points of the
``from`` frame to the ``to`` frame: ``x_to ~ H_to_from_from @ x_from``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sitelens.errors import InputError


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``points: (N, 2)`` through ``H: (3, 3)``; returns ``(N, 2)`` (NaN where w≈0)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    hom = np.hstack([pts, np.ones((len(pts), 1))]) @ np.asarray(H, dtype=np.float64).T
    w = hom[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w
    out[np.abs(w[:, 0]) < 1e-12] = np.nan
    return out


def image_corners_px(width: int, height: int) -> np.ndarray:
    """An image's outer corners TL, TR, BR, BL, (4, 2): pixel centres at integers (OpenCV's
    convention), so its edges lie half a pixel outside the first and last centres."""
    return np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])


def image_centre_px(width: int, height: int) -> np.ndarray:
    """An image's centre, (2,): ((w − 1) / 2, (h − 1) / 2) with pixel centres at integers."""
    return np.array([(width - 1) / 2.0, (height - 1) / 2.0])


def compose(*Hs: np.ndarray) -> np.ndarray:
    """``compose(H_a_from_b, H_b_from_c) -> H_a_from_c``, normalised so that H[2, 2] = 1."""
    out = np.eye(3)
    for H in Hs:
        out = out @ np.asarray(H, dtype=np.float64)
    return normalize(out)


def normalize(H: np.ndarray) -> np.ndarray:
    """Scale ``H`` so that ``H[2, 2] == 1`` (or unit Frobenius norm when H[2, 2] ≈ 0)."""
    H = np.asarray(H, dtype=np.float64)
    if abs(H[2, 2]) > 1e-12:
        return H / H[2, 2]
    return H / np.linalg.norm(H)


def pixel_to_drawing(px: np.ndarray, px_per_m: float, height_px: int) -> np.ndarray:
    """Drawing-image pixels ``(N, 2)`` (u right, v down) → drawing metres (x right, y up, origin bottom-left)."""
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([px[:, 0] / px_per_m, (height_px - px[:, 1]) / px_per_m])


def drawing_to_pixel(m: np.ndarray, px_per_m: float, height_px: int) -> np.ndarray:
    """Drawing metres ``(N, 2)`` → drawing-image pixels ``(N, 2)``; inverse of :func:`pixel_to_drawing`."""
    m = np.asarray(m, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([m[:, 0] * px_per_m, height_px - m[:, 1] * px_per_m])


def H_drawingpx_from_drawing(px_per_m: float, height_px: int) -> np.ndarray:
    """The homography (an affine flip-and-scale) from drawing metres to drawing-image pixels."""
    return np.array([[px_per_m, 0, 0], [0, -px_per_m, height_px], [0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class HomographyFit:
    """A homography fitted to point pairs with its per-pair residuals.

    ``residuals`` are in the units of the ``to`` frame (metres for drawing targets).
    """

    H: np.ndarray
    residuals: np.ndarray
    inliers: np.ndarray  # (N,) bool


def _check_pairs(src: np.ndarray, dst: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 2 or dst.shape != src.shape:
        raise InputError(f"{what}: point pairs must be two (N, 2) arrays of the same N, got {src.shape} and {dst.shape}")
    if len(src) < 4:
        raise InputError(f"{what}: a homography needs at least 4 point pairs, got {len(src)}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputError(f"{what}: point pairs contain NaN or infinite coordinates")
    for pts, name in ((src, "source"), (dst, "target")):
        if is_degenerate(pts):
            raise InputError(f"{what}: the {name} points are collinear or coincident, or all but one on a line; a "
                             "homography needs 4 points with no 3 on a line")
    return src, dst


def _collinear(pts: np.ndarray, rel_tol: float) -> bool:
    """Whether (N, 2) points are (nearly) on one line: their smaller principal spread is tiny."""
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return bool(s[0] <= 1e-12 or s[1] / s[0] < rel_tol)


def is_degenerate(points: np.ndarray, rel_tol: float = 1e-3) -> bool:
    """True when ``points: (N, 2)`` do not fix a homography: (nearly) collinear, or all but one
    of them on a line, or fewer than 4 distinct points among more given (repeated points). Points on a line give a homography 5 constraints however many they are
    (the line, and a 1-D projective map along it), one more point 2: 7 for its 8 unknowns. Five
    clicks along a ground line and one on a roof fitted with no residual and put the drawing's
    points metres off."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if _collinear(pts, rel_tol):
        return True
    # a point given twice adds no constraint: 3 clicks each entered twice fitted "exactly" and
    # put the drawing metres off. Coincident points (to 1e-9 of the spread) count once.
    span = float(np.ptp(pts, axis=0).max())
    _, first = np.unique(np.round(pts / span * 1e9), axis=0, return_index=True)
    if len(first) < len(pts):
        pts = pts[np.sort(first)]
        if len(pts) < 4:          # fewer than 4 distinct points fix no homography
            return True
    if len(pts) < 4:
        return False
    # each point left out in turn, at once (O(N): per-frame marker corners run through this): the
    # others' scatter matrix from the sums less that point, its eigenvalues in closed form, and
    # the same test as ``_collinear`` (singular values ∝ √eigenvalues)
    p = pts - pts.mean(axis=0)
    n = len(p) - 1
    m = (p.sum(axis=0) - p) / n                                   # (N, 2) the others' mean
    c = ((p.T @ p)[None] - p[:, :, None] * p[:, None, :]) / n - m[:, :, None] * m[:, None, :]
    half_tr = (c[:, 0, 0] + c[:, 1, 1]) / 2
    disc = np.sqrt(np.maximum(half_tr ** 2 - (c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] ** 2), 0.0))
    big, small = half_tr + disc, np.maximum(half_tr - disc, 0.0)
    return bool(np.any((n * big <= 1e-24) | (small < rel_tol ** 2 * big)))


def fit_homography(src: np.ndarray, dst: np.ndarray, *, what: str = "pairs",
                   max_residual: float | None = None) -> HomographyFit:
    """Least-squares homography ``H_dst_from_src`` from ≥ 4 non-collinear pairs.

    Uses OpenCV's normalised DLT with Levenberg–Marquardt refinement over all pairs. When
    ``max_residual`` is given (units of ``dst``), a pair whose residual exceeds it makes the
    pairs inconsistent and raises :class:`InputError` naming the worst pair.
    """
    src, dst = _check_pairs(src, dst, what)
    # fitted about the points' means and the shifts folded back: coordinates far from zero (a
    # national grid's metres) lost precision in the fit (0.15 m off at 5e6 m for exact pairs)
    ms, md = src.mean(0), dst.mean(0)
    Hc, _ = cv2.findHomography(src - ms, dst - md, 0)
    if Hc is None or not np.isfinite(Hc).all():
        raise InputError(f"{what}: no homography fits these point pairs")
    H = normalize(np.array([[1.0, 0.0, md[0]], [0.0, 1.0, md[1]], [0.0, 0.0, 1.0]]) @ Hc
                  @ np.array([[1.0, 0.0, -ms[0]], [0.0, 1.0, -ms[1]], [0.0, 0.0, 1.0]]))
    res = np.linalg.norm(apply_homography(H, src) - dst, axis=1)
    if not np.isfinite(res).all():
        raise InputError(f"{what}: the fitted homography sends a point to infinity; check the pairs")
    if max_residual is not None and res.max() > max_residual:
        worst = int(np.argmax(res))
        raise InputError(
            f"{what}: pairs are inconsistent: pair {worst} is off by {res[worst]:.3g} "
            f"(limit {max_residual:.3g}); check its pixel and drawing coordinates")
    return HomographyFit(H=H, residuals=res, inliers=np.ones(len(src), dtype=bool))


def signed_area(poly: np.ndarray) -> float:
    """Shoelace area of the closed polygon ``(N, 2)``: positive when it turns counter-clockwise
    in its own axes (in pixels, v down, that is clockwise on screen)."""
    x, y = np.asarray(poly, dtype=np.float64).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def frame_quad(H: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, str | None]:
    """The frame's corners TL, TR, BR, BL mapped by ``H`` (4, 2), their homogeneous w (4,), and
    why H cannot be a view of a plane (None when it can so far): not finite, the frame's horizon
    line crossing the frame (w changes sign), or a non-convex image of the frame."""
    H = np.asarray(H, dtype=np.float64)
    if not np.isfinite(H).all():
        return np.full((4, 2), np.nan), np.full(4, np.nan), "the homography is not finite"
    corners = image_corners_px(width, height)
    w = np.column_stack([corners, np.ones(4)]) @ H[2]
    quad = apply_homography(H, corners)
    if not (np.all(w > 0) or np.all(w < 0)):
        return quad, w, "the frame's horizon line crosses the frame (points map to infinity)"
    if not (np.isfinite(quad).all() and polygon_is_convex(quad)):
        return quad, w, "the frame maps to a non-convex quadrilateral"
    return quad, w, None


def drawing_quad_problem(H_drawing_from_frame: np.ndarray, width: int, height: int) -> str | None:
    """Why a frame → drawing homography cannot be a camera's view of the drawing plane, or None:
    ``frame_quad``'s reasons, or a mirrored view (frame v runs down and drawing y up, so the
    corners TL, TR, BR, BL must turn clockwise on the drawing)."""
    quad, _, problem = frame_quad(H_drawing_from_frame, width, height)
    if problem is not None:
        return problem
    if signed_area(quad) >= 0:
        return "the frame maps to the drawing mirrored (drawing y must point up)"
    return None


def polygon_is_convex(poly: np.ndarray) -> bool:
    """True when the closed polygon ``(N, 2)`` is convex and non-degenerate (no sign change in turns)."""
    p = np.asarray(poly, dtype=np.float64)
    d1 = np.roll(p, -1, axis=0) - p
    d2 = np.roll(p, -2, axis=0) - np.roll(p, -1, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))
