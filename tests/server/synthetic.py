"""A planar synthetic flight with exact homographies, for the server and tracking tests.

The drawing is a textured facade raster at ``PX_PER_M``; each frame is a perspective view of
it (``cv2.warpPerspective``) along a smooth path, so ``H_drawing_from_frame`` is known exactly.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from sitelens.geo.homography import H_drawingpx_from_drawing, apply_homography, normalize
from sitelens.register.result import Registration, failed

PX_PER_M = 80.0
DRAWING_M = (24.0, 14.0)


def facade_texture(seed: int = 3) -> np.ndarray:
    """A (H, W, 3) uint8 facade raster: brick-like noise, windows, ledges."""
    rng = np.random.default_rng(seed)
    w, h = int(DRAWING_M[0] * PX_PER_M), int(DRAWING_M[1] * PX_PER_M)
    img = np.zeros((h, w), np.float32)
    for scale, amp in ((4, 40), (16, 50), (64, 60)):
        n = rng.normal(0, 1, (h // scale + 2, w // scale + 2)).astype(np.float32)
        img += amp * cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w]
    img += 128
    for _ in range(60):
        x, y = int(rng.uniform(0, w - 120)), int(rng.uniform(0, h - 160))
        cv2.rectangle(img, (x, y), (x + int(rng.uniform(50, 120)), y + int(rng.uniform(60, 160))),
                      float(rng.uniform(20, 90)), -1)
    gray = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.merge([gray, cv2.add(gray, 10), cv2.subtract(gray, 10)])


@dataclass(frozen=True)
class Flight:
    drawing: np.ndarray
    frames: list[np.ndarray]
    H_drawing_from_frame: list[np.ndarray]


def frame_homography(t: float, width: int, height: int) -> np.ndarray:
    """H_drawing_from_frame at time ``t`` in [0, 1]: a view ~8 m wide sweeping along the facade."""
    cx = 6.0 + 12.0 * t
    cy = 7.0 + 1.5 * np.sin(2 * np.pi * t)
    half_w = 4.0 + 0.5 * np.sin(3 * t)
    half_h = half_w * height / width
    k = 0.08 * np.sin(2 * np.pi * t)  # keystone: perspective changes along the flight
    corners_m = np.array([[cx - half_w * (1 + k), cy + half_h], [cx + half_w * (1 - k), cy + half_h],
                          [cx + half_w * (1 + k), cy - half_h], [cx - half_w * (1 - k), cy - half_h]])
    corners_px = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    return normalize(cv2.getPerspectiveTransform(corners_px.astype(np.float32), corners_m.astype(np.float32)))


def make_flight(n: int = 30, width: int = 640, height: int = 360, seed: int = 3) -> Flight:
    drawing = facade_texture(seed)
    A = H_drawingpx_from_drawing(PX_PER_M, drawing.shape[0])
    frames, Hs = [], []
    for i in range(n):
        H = frame_homography(i / max(n - 1, 1) * 0.5, width, height)
        H_drawingpx_from_frame = A @ H
        frame = cv2.warpPerspective(drawing, np.linalg.inv(H_drawingpx_from_frame), (width, height),
                                    flags=cv2.INTER_LINEAR | cv2.WARP_FILL_OUTLIERS)
        frames.append(frame)
        Hs.append(H)
    return Flight(drawing, frames, Hs)


def drawing_error_cm(H_est: np.ndarray, H_true: np.ndarray, width: int, height: int) -> float:
    """Max drawing error (cm) over a 5×5 grid of frame pixels."""
    gx, gy = np.meshgrid(np.linspace(0, width, 5), np.linspace(0, height, 5))
    g = np.column_stack([gx.ravel(), gy.ravel()])
    return float(100 * np.linalg.norm(apply_homography(H_est, g) - apply_homography(H_true, g), axis=1).max())


class KnownKeyframes:
    """A keyframe source for tests that knows each frame's true H (the last number in the frame name is its index).

    It stands in for feature localisation so that a tracking test measures tracking alone;
    ``fail`` names frames it refuses, ``calls`` records which frames it was asked for.
    """

    def __init__(self, flight: Flight, fail: set[str] | None = None) -> None:
        self.flight = flight
        self.fail = fail or set()
        self.calls: list[str] = []

    def register(self, image: np.ndarray, *, name: str, telemetry=None) -> Registration:
        self.calls.append(name)
        h, w = image.shape[:2]
        if name in self.fail:
            return failed(name, "features", "too_few_inliers", "refused by the test", width=w, height=h)
        H = self.flight.H_drawing_from_frame[int(re.findall(r"\d+", name)[-1])]
        return Registration(frame=name, method="features", status="ok", width=w, height=h,
                            H_drawing_from_frame=H, inliers=500, error_estimate_cm=0.5)


def live_factory(flight, interval: int = 8):
    """A registrar factory for the server: tracking with keyframes from the flight's exact truth."""
    from sitelens.register.track import LiveRegistrar, TrackConf

    def factory(site):
        return LiveRegistrar(KnownKeyframes(flight), TrackConf(keyframe_interval=interval), DRAWING_M)
    return factory
