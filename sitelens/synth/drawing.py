"""The elevation drawing of the synthetic facade: line art at S px per drawing metre.

Drawing-image pixels relate to drawing metres by :func:`sitelens.geo.homography.drawing_to_pixel`
(u = x·S, v = H_px − y·S; origin bottom-left in metres, top-left in pixels).
"""
from __future__ import annotations

import cv2
import numpy as np

from sitelens.geo.homography import drawing_to_pixel
from sitelens.synth.facade_geometry import MARKER_BORDER_M, FacadeLayout, Rect

SHIFT = 4  # fixed-point bits for sub-pixel line positions


def _pt(xy: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(xy) * (1 << SHIFT)).astype(np.int32)


def render_drawing(layout: FacadeLayout, px_per_m: float = 50.0) -> np.ndarray:
    """(H_px, W_px, 3) uint8 white raster covering the facade 0..width × 0..height metres."""
    W = int(round(layout.width_m * px_per_m))
    H = int(round(layout.height_m * px_per_m))
    img = np.full((H, W, 3), 255, np.uint8)

    def to_px(pts_m) -> np.ndarray:
        return drawing_to_pixel(np.asarray(pts_m, float), px_per_m, H)

    def rect(r: Rect, color=(0, 0, 0), th: int = 1) -> None:
        poly = to_px(r.corners())
        cv2.polylines(img, [_pt(poly)], True, color, th, cv2.LINE_AA, SHIFT)

    def line(a, b, color=(0, 0, 0), th: int = 1) -> None:
        p = to_px([a, b])
        cv2.line(img, tuple(_pt(p[0])), tuple(_pt(p[1])), color, th, cv2.LINE_AA, SHIFT)

    Wm, Hm = layout.width_m, layout.height_m
    eps = 0.5 / px_per_m
    rect(Rect(eps, eps, Wm - eps, Hm - eps), th=2)
    line((0, layout.plinth_top), (Wm, layout.plinth_top))
    for (y0, y1) in layout.bands:
        line((0, y0), (Wm, y0))
        line((0, y1), (Wm, y1))
    cy0, cy1, _ = layout.cornice
    line((0, cy0 - 0.18), (Wm, cy0 - 0.18))
    line((0, cy0), (Wm, cy0), th=2)
    line((0, cy1), (Wm, cy1), th=2)
    for p in layout.pilasters:
        rect(p, th=2)
    for w in layout.windows:
        rect(w, th=2)
        rect(w.grow(-0.07))
        xm = 0.5 * (w.x0 + w.x1)
        ym = w.y0 + 0.68 * (w.y1 - w.y0)
        line((xm, w.y0 + 0.07), (xm, w.y1 - 0.07))
        line((w.x0 + 0.07, ym), (w.x1 - 0.07, ym))
        rect(Rect(w.x0 - 0.06, w.y0 - 0.09, w.x1 + 0.06, w.y0))
    for d in layout.doors:
        rect(d, th=2)
    for b in layout.balconies:
        rect(Rect(b.x0, b.y - 0.18, b.x1, b.y), th=2)
        rect(Rect(b.x0, b.y, b.x1, b.y + 1.0), color=(90, 90, 90))
        for x in np.arange(b.x0 + 0.03, b.x1 - 0.02, 0.14):
            line((x, b.y), (x, b.y + 0.95), color=(150, 150, 150))
    for m in layout.markers:
        rect(m.rect, color=(200, 0, 0), th=1)
        rect(m.rect.grow(MARKER_BORDER_M), color=(200, 120, 120), th=1)
        org = to_px([[m.x0 + 0.04, m.y0 + 0.12]])[0]
        cv2.putText(img, str(m.id), (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (200, 0, 0), 1, cv2.LINE_AA)
    return img
