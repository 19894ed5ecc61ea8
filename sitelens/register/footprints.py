"""Pictures of registrations: frame footprints drawn on the drawing."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from sitelens.geo.homography import drawing_to_pixel
from sitelens.register.result import Registration

#: One colour per method in every picture and page (the live page's ``--features`` etc. in
#: sitelens/web/live.css, the CDF, the footprints): RGB hex.
METHOD_RGB = {"fiducial": "#2c9a3c", "features": "#d9651e", "gps": "#2a4fd8", "track": "#9a3ca8",
              "auto": "#3b3f4a"}


def _bgr(hex_rgb: str) -> tuple[int, int, int]:
    r, g, b = (int(hex_rgb[i:i + 2], 16) for i in (1, 3, 5))
    return b, g, r


#: the same colours as OpenCV draws them (BGR)
METHOD_COLOURS = {m: _bgr(c) for m, c in METHOD_RGB.items()}


def draw_footprints(drawing_bgr: np.ndarray, px_per_m: float, regs: Iterable[Registration], *,
                    true_corners_m: Iterable[np.ndarray] | None = None, thickness: int = 2,
                    legend: bool = True) -> np.ndarray:
    """The drawing with each registered frame's footprint (its 4 corners mapped to drawing metres).

    ``true_corners_m``: optional (4, 2) true footprints in metres, drawn thin in grey beneath.
    Footprints that reach far outside the drawing are clipped by OpenCV's line drawing. With
    ``legend``, a key in the top-left corner gives each method's colour and count.
    """
    img = drawing_bgr.copy()
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    img = cv2.addWeighted(img, 0.6, np.full_like(img, 255), 0.4, 0)
    h = img.shape[0]
    if true_corners_m is not None:
        for c in true_corners_m:
            if c is None:
                continue
            px = drawing_to_pixel(np.asarray(c), px_per_m, h)
            if np.isfinite(px).all():
                cv2.polylines(img, [np.round(px * 4).astype(np.int32)], True, (150, 150, 150), 1, cv2.LINE_AA, shift=2)
    shown: dict[str, int] = {}
    for r in regs:
        c = r.corners_drawing_m()
        if c is None or not np.isfinite(c).all():
            continue
        px = drawing_to_pixel(c, px_per_m, h)
        if np.abs(px).max() > 1e5:
            continue
        shown[r.method] = shown.get(r.method, 0) + 1
        col = METHOD_COLOURS.get(r.method, (0, 0, 0))
        cv2.polylines(img, [np.round(px * 4).astype(np.int32)], True, col, thickness, cv2.LINE_AA, shift=2)
        ctr = drawing_to_pixel(r.center_drawing_m()[None], px_per_m, h)[0]
        cv2.circle(img, (int(round(ctr[0])), int(round(ctr[1]))), 3, col, -1, cv2.LINE_AA)
    if shown and legend:
        _legend(img, shown, true_corners_m is not None)
    return img


def _legend(img: np.ndarray, shown: dict[str, int], with_truth: bool) -> None:
    """A key in the top-left corner: each method's colour and its count of footprints drawn."""
    rows = [(f"{m}: {n} frame{'s' if n != 1 else ''}", METHOD_COLOURS.get(m, (0, 0, 0))) for m, n in sorted(shown.items())]
    if with_truth:
        rows.append(("true footprint", (150, 150, 150)))
    scale = max(0.4, min(1.0, img.shape[1] / 1600))
    line = int(26 * scale)
    width = int(max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, 1)[0][0] for t, _ in rows) + 50 * scale)
    cv2.rectangle(img, (4, 4), (8 + width, 10 + line * len(rows)), (255, 255, 255), -1)
    cv2.rectangle(img, (4, 4), (8 + width, 10 + line * len(rows)), (120, 120, 120), 1)
    for i, (text, col) in enumerate(rows):
        y = 8 + line * i + line // 2
        cv2.line(img, (12, y), (int(12 + 28 * scale), y), col, 3, cv2.LINE_AA)
        cv2.putText(img, text, (int(18 + 30 * scale), y + int(6 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                    (20, 20, 20), 1, cv2.LINE_AA)


def write_footprints(path: str | Path, drawing_bgr: np.ndarray, px_per_m: float, regs: Iterable[Registration],
                     *, shown_as: str | Path | None = None, **kw) -> Path:
    """Write :func:`draw_footprints` to ``path`` (format by its suffix). InputError naming
    ``shown_as`` (the file the user asked for, when ``path`` is a temporary beside it) when it
    cannot be written."""
    from sitelens.errors import InputError

    path = Path(path)
    shown = shown_as if shown_as is not None else path
    ok, buf = cv2.imencode(path.suffix or ".png", draw_footprints(drawing_bgr, px_per_m, regs, **kw))
    if not ok:
        raise InputError(f"{shown}: OpenCV cannot write a picture ending {path.suffix!r}")
    try:      # written here, not by cv2.imwrite: its failure is a log line and False, with no reason
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(buf.tobytes())
    except OSError as e:
        raise InputError(f"{shown}: the footprints picture cannot be written: {e.strerror or e}") from None
    return path
