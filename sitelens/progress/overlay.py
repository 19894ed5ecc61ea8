"""The as-planned model drawn over the site photos (the D4AR picture): every planned element
ray-cast (Open3D) through a registered photo's camera, filled with its progress colour at
``alpha`` over the undistorted photo, with its outline.

Cameras are :class:`sitelens.progress.status.ViewCamera` (pinhole, in the plan meshes' frame); the photo is
undistorted first with the model's radial coefficients (COLMAP SIMPLE_RADIAL / RADIAL / OPENCV),
so that the pinhole projection and the photo agree.
"""
from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from sitelens.progress.status import ViewCamera


def element_buffer(scene: o3d.t.geometry.RaycastingScene, lut: np.ndarray, cam: ViewCamera,
                   scale: float = 1.0) -> np.ndarray:
    """(H, W) index of the element first seen through each pixel (-1: none). lut maps the scene's
    geometry ids to element indices (``status.plan_scene``); ``scale`` < 1 renders a smaller
    buffer with the same view."""
    w, h = max(1, int(round(cam.width * scale))), max(1, int(round(cam.height * scale)))
    K = cam.K.copy()
    K[:2] *= np.array([[w / cam.width], [h / cam.height]])
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = cam.R, cam.t
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(E), w, h)
    g = scene.cast_rays(rays)["geometry_ids"].numpy().astype(np.int64)
    hit = (g != o3d.t.geometry.RaycastingScene.INVALID_ID) & (g >= 0) & (g < len(lut))
    out = np.full(g.shape, -1, np.int64)
    out[hit] = lut[g[hit]]
    return out


def undistort(photo_bgr: np.ndarray, K: np.ndarray, model: str, params: list[float]) -> np.ndarray:
    """The photo without its lens distortion (COLMAP camera model and parameters)."""
    if model == "SIMPLE_RADIAL":
        dist = [params[3], 0.0, 0.0, 0.0]
    elif model == "RADIAL":
        dist = [params[3], params[4], 0.0, 0.0]
    elif model == "OPENCV":
        dist = list(params[4:8])
    else:
        return photo_bgr
    if not any(abs(x) > 0 for x in dist):
        return photo_bgr
    return cv2.undistort(photo_bgr, K, np.array(dist, float))


def draw_overlay(photo_bgr: np.ndarray, element_of_pixel: np.ndarray, colours_rgb: np.ndarray,
                 alpha: float = 0.45) -> np.ndarray:
    """Photo (H, W, 3) BGR with each pixel's element (H, W; -1 none) filled in its colour
    (colours_rgb: (E, 3) uint8) at alpha, and the elements' outlines at full colour."""
    out = photo_bgr.copy()
    m = element_of_pixel >= 0
    if not m.any():
        return out
    col = colours_rgb[element_of_pixel[m]][:, ::-1].astype(np.float32)
    out[m] = np.clip((1 - alpha) * out[m].astype(np.float32) + alpha * col, 0, 255).astype(np.uint8)
    e = element_of_pixel
    edge = np.zeros_like(m)
    edge[:, 1:] |= e[:, 1:] != e[:, :-1]
    edge[1:, :] |= e[1:, :] != e[:-1, :]
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((2, 2), np.uint8)).astype(bool)
    src = np.maximum(e, np.roll(e, 1, axis=1))
    sel = edge & (src >= 0)
    out[sel] = (colours_rgb[src[sel]][:, ::-1] * 0.6).astype(np.uint8)
    return out


def legend(width: int, items: list[tuple[str, tuple[int, int, int]]], height: int = 34) -> np.ndarray:
    """A BGR strip naming each colour."""
    bar = np.full((height, width, 3), 255, np.uint8)
    x = 10
    for label, rgb in items:
        cv2.rectangle(bar, (x, 9), (x + 16, 25), tuple(int(c) for c in rgb[::-1]), -1)
        cv2.putText(bar, label, (x + 22, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
        x += 32 + 9 * len(label)
    return bar


def element_pixels(scene: o3d.t.geometry.RaycastingScene, lut: np.ndarray, cams: list[ViewCamera],
                   n_elements: int, width_px: int = 160) -> np.ndarray:
    """(cameras, elements) pixel count of each element in a small (width_px wide) id buffer of
    each camera: which photos show which elements, and how large."""
    out = np.zeros((len(cams), n_elements), np.int64)
    for k, c in enumerate(cams):
        el = element_buffer(scene, lut, c, scale=min(1.0, width_px / max(c.width, 1)))
        out[k] = np.bincount(el[el >= 0], minlength=n_elements)
    return out


def pick_views(pixels: np.ndarray, n: int) -> list[int]:
    """Up to n cameras that together show the most elements (greedy over element_pixels; ties
    by the plan's share of the image)."""
    seen = [set(np.nonzero(row)[0].tolist()) for row in pixels]
    chosen: list[int] = []
    covered: set[int] = set()
    while len(chosen) < min(n, len(pixels)):
        best = max((i for i in range(len(pixels)) if i not in chosen),
                   key=lambda i: (len(seen[i] - covered), int(pixels[i].sum())))
        if not seen[best]:
            break
        chosen.append(best)
        covered |= seen[best]
    return chosen
