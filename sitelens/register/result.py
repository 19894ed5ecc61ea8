"""The result every registration method returns, and its JSON form.

Frames of reference: frame pixels (u right, v down, origin top-left of the frame image);
drawing metres (x right, y up, origin bottom-left of the drawing).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from sitelens.geo.homography import apply_homography, image_centre_px, image_corners_px

Method = Literal["gps", "fiducial", "features", "track", "auto"]
Status = Literal["ok", "too_few_inliers", "no_candidates", "no_markers", "no_telemetry",
                 "degenerate", "unreadable", "no_texture", "dropped", "error"]


@dataclass(frozen=True)
class Registration:
    """One frame registered (or not) onto the drawing.

    ``H_drawing_from_frame``: (3, 3), frame pixels → drawing metres; None unless ``ok``.
    ``error_estimate_cm``: the expected drawing error of this frame in cm (from inlier
    residuals and their spread), None when not ok.
    """

    frame: str
    method: str
    status: Status
    width: int = 0
    height: int = 0
    H_drawing_from_frame: np.ndarray | None = None
    inliers: int = 0
    references: tuple[str, ...] = ()
    latency_ms: float = 0.0
    error_estimate_cm: float | None = None
    reason: str | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def corners_drawing_m(self) -> np.ndarray | None:
        """The frame's four outer corners (TL, TR, BR, BL) in drawing metres, (4, 2)."""
        if self.H_drawing_from_frame is None:
            return None
        return apply_homography(self.H_drawing_from_frame, image_corners_px(self.width, self.height))

    def center_drawing_m(self) -> np.ndarray | None:
        """The frame centre in drawing metres, (2,)."""
        if self.H_drawing_from_frame is None:
            return None
        return apply_homography(self.H_drawing_from_frame, image_centre_px(self.width, self.height)[None])[0]

    def to_json(self) -> dict[str, Any]:
        """The JSON object that ``sitelens register`` prints for this frame."""
        def lst(a: np.ndarray | None) -> Any:
            return None if a is None else np.asarray(a, dtype=float).round(9).tolist()
        out: dict[str, Any] = {
            "frame": self.frame,
            "method": self.method,
            "ok": self.ok,
            "status": self.status,
            "H_drawing_from_frame": lst(self.H_drawing_from_frame),
            "corners_drawing_m": lst(self.corners_drawing_m()),
            "center_drawing_m": lst(self.center_drawing_m()),
            "inliers": int(self.inliers),
            "references": list(self.references),
            "latency_ms": round(float(self.latency_ms), 3),
            # None where no finite estimate exists (e.g. one marker: 4 corners fix the 8 dof exactly)
            "error_estimate_cm": (round(float(self.error_estimate_cm), 3)
                                  if self.error_estimate_cm is not None and np.isfinite(self.error_estimate_cm) else None),
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            "width": self.width,
            "height": self.height,
        }
        if not self.ok:
            out["reason"] = self.reason or self.status
        return out

    @staticmethod
    def from_json(d: dict[str, Any]) -> "Registration":
        H = d.get("H_drawing_from_frame")
        return Registration(
            frame=d["frame"], method=d["method"], status=d.get("status", "ok" if d.get("ok") else "error"),
            width=int(d.get("width", 0)), height=int(d.get("height", 0)),
            H_drawing_from_frame=None if H is None else np.asarray(H, dtype=float),
            inliers=int(d.get("inliers", 0)), references=tuple(d.get("references", ())),
            latency_ms=float(d.get("latency_ms", 0.0)), error_estimate_cm=d.get("error_estimate_cm"),
            reason=d.get("reason"), timings_ms=dict(d.get("timings_ms", {})))


def failed(frame: str, method: str, status: Status, reason: str, *, width: int = 0, height: int = 0,
           latency_ms: float = 0.0, timings_ms: dict[str, float] | None = None) -> Registration:
    """A not-ok registration with its reason."""
    return Registration(frame=frame, method=method, status=status, width=width, height=height,
                        reason=reason, latency_ms=latency_ms, timings_ms=timings_ms or {})


def _jacobian(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """d(mapped point)/d(h) for the 8 free entries of H (H[2, 2] = 1): (N, 2, 8)."""
    x, y = pts[:, 0], pts[:, 1]
    hom = np.column_stack([x, y, np.ones_like(x)]) @ H.T
    w = hom[:, 2]
    u, v = hom[:, 0] / w, hom[:, 1] / w
    J = np.zeros((len(pts), 2, 8))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = x / w, y / w, 1 / w
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = x / w, y / w, 1 / w
    J[:, 0, 6], J[:, 0, 7] = -u * x / w, -u * y / w
    J[:, 1, 6], J[:, 1, 7] = -v * x / w, -v * y / w
    return J


def error_estimate_cm(H_drawing_from_frame: np.ndarray, src_px: np.ndarray, dst_m: np.ndarray,
                      eval_px: np.ndarray) -> float:
    """Expected drawing error (cm) of a homography, by first-order covariance propagation.

    ``src_px``: (N, 2) inlier points in frame pixels; ``dst_m``: (N, 2) where they lie on the
    drawing (metres); ``eval_px``: (M, 2) frame pixels where the error matters (a grid over the
    frame). The residual variance σ² = Σ r² / (2N − 8) gives the parameter covariance
    σ² (JᵀJ)⁻¹; pushed through the mapping at ``eval_px`` it gives each point's expected
    error, and the result is their RMS, plus σ/√2 per axis for the unmodelled part. A fit from few
    points, or from points clustered in one corner of the frame, extrapolates badly and so gets
    a large estimate — which is what tells an engineer whether an annotation can be trusted.
    """
    H = np.asarray(H_drawing_from_frame, dtype=float)
    H = H / H[2, 2]
    src = np.asarray(src_px, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst_m, dtype=float).reshape(-1, 2)
    n = len(src)
    if n < 5:
        return float("inf")
    # Condition: scale frame pixels to ~unit so that JᵀJ is well conditioned.
    scale = max(float(np.abs(src).max()), 1.0)
    T = np.diag([1 / scale, 1 / scale, 1.0])
    Hn = H @ np.linalg.inv(T)
    Hn = Hn / Hn[2, 2]
    s_n, e_n = src / scale, np.asarray(eval_px, dtype=float).reshape(-1, 2) / scale
    hom = np.column_stack([s_n, np.ones(n)]) @ Hn.T
    res = hom[:, :2] / hom[:, 2:3] - dst
    sigma2 = float(np.sum(res ** 2) / max(2 * n - 8, 1))
    J = _jacobian(Hn, s_n).reshape(-1, 8)
    try:
        cov_h = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf")
    Je = _jacobian(Hn, e_n)
    var = np.einsum("mij,jk,mik->m", Je, cov_h, Je)
    return float(100.0 * np.sqrt(np.mean(np.maximum(var, 0.0)) + sigma2 / 2))
