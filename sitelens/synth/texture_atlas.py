"""Textures of the synthetic facade, composed from real photographs.

The shipped photographs (``sitelens/synth/textures/``, see its SOURCE.md) are cut into ashlar
blocks, tinted and laid over the wall so that the facade has rich, non-repeating texture that
feature matchers can use. ``texture="default"`` uses the shipped crops; a folder path uses every
photo in it (JPEG/PNG) as the source of the wall and relief stone instead.

All images are BGR uint8 (OpenCV order). A texture maps metres on its surface to pixels at
``px_per_m``; pixel (u, v) is sampled at u = x·px_per_m, v = (height_m − y)·px_per_m.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sitelens.errors import InputError

logger = logging.getLogger(__name__)

TEXTURE_DIR = Path(__file__).resolve().parent / "textures"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class Texture:
    """``levels``: mip pyramid (level k at px_per_m / 2**k), each (H, W, 3) float32 in [0, 255]."""

    levels: tuple[np.ndarray, ...]
    px_per_m: float
    wrap: bool

    @property
    def height_m(self) -> float:
        return self.levels[0].shape[0] / self.px_per_m

    @property
    def width_m(self) -> float:
        return self.levels[0].shape[1] / self.px_per_m


@dataclass(frozen=True)
class FacadeTextures:
    wall: Texture        # the main plane, 0..width × 0..height metres, drawing coordinates
    relief: Texture      # pilasters, cornice, sills, balconies, reveals (tiled)
    ground: Texture      # cobbles (tiled, x and z)
    glass: Texture       # window panes, indexed by drawing (x, y)
    door: Texture
    neighbour_l: Texture
    neighbour_r: Texture
    load: Texture
    sky: np.ndarray      # (H, W, 3) float32 photo of sky, mapped by viewing direction
    source: str


def _read(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise InputError(f"{path}: cannot read this image")
    return im


def _pyramid(img: np.ndarray, n: int = 3) -> tuple[np.ndarray, ...]:
    levels = [img.astype(np.float32)]
    for _ in range(n - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


def _tex(img: np.ndarray, px_per_m: float, wrap: bool, levels: int = 3) -> Texture:
    return Texture(levels=_pyramid(img, levels), px_per_m=px_per_m, wrap=wrap)


def _stone_tint(crop: np.ndarray, rng: np.random.Generator, tint: np.ndarray, level: float = 150.0) -> np.ndarray:
    """A crop as one stone: mostly desaturated, its mean pulled to ``level`` (± 8 %) in the
    ``tint`` colour, its own detail kept (contrast 0.75–1.05)."""
    f = crop.astype(np.float32)
    gray = f.mean(axis=2, keepdims=True)
    f = 0.4 * f + 0.6 * gray
    mean = f.reshape(-1, 3).mean(axis=0)
    f = (f - mean) * rng.uniform(0.75, 1.05) + level * rng.uniform(0.92, 1.08)
    return f * tint


def _ashlar(sources: list[np.ndarray], width_m: float, height_m: float, px_per_m: float,
            rng: np.random.Generator, tint: np.ndarray, course_m: tuple[float, float],
            block_m: tuple[float, float], src_px_per_m: tuple[float, float]) -> np.ndarray:
    """Lay courses of stone blocks, each a random crop of a random source photo."""
    W = int(round(width_m * px_per_m))
    H = int(round(height_m * px_per_m))
    out = np.zeros((H, W, 3), np.float32)
    joint = max(1, int(round(0.012 * px_per_m)))
    y = 0
    while y < H:
        ch = int(round(rng.uniform(*course_m) * px_per_m))
        x = -int(rng.uniform(0, block_m[1]) * px_per_m)
        while x < W:
            bw = int(round(rng.uniform(*block_m) * px_per_m))
            src = sources[int(rng.integers(len(sources)))]
            scale = rng.uniform(*src_px_per_m) / px_per_m      # source px per texture px
            sw = max(8, min(src.shape[1] - 1, int(bw * scale)))
            sh = max(8, min(src.shape[0] - 1, int(ch * scale)))
            sx = int(rng.integers(0, src.shape[1] - sw))
            sy = int(rng.integers(0, src.shape[0] - sh))
            crop = src[sy:sy + sh, sx:sx + sw]
            if rng.random() < 0.5:
                crop = crop[:, ::-1]
            block = _stone_tint(cv2.resize(crop, (bw, ch), interpolation=cv2.INTER_AREA), rng, tint)
            x0, x1 = max(x, 0), min(x + bw, W)
            y1 = min(y + ch, H)
            if x1 > x0:
                out[y:y1, x0:x1] = block[: y1 - y, x0 - x: x1 - x]
                out[y:y1, x0:min(x0 + joint, x1)] *= 0.62
            x += bw
        out[y:min(y + joint, H)] *= 0.62
        y += ch
    return out


def _weathering(shape: tuple[int, int], rng: np.random.Generator, strength: float) -> np.ndarray:
    """A smooth multiplicative stain field, (H, W, 1) around 1."""
    h, w = shape
    small = rng.normal(0.0, 1.0, (max(2, h // 64), max(2, w // 64))).astype(np.float32)
    field = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    field = cv2.GaussianBlur(field, (0, 0), 12)
    field /= max(1e-6, float(np.abs(field).max()))
    streaks = cv2.resize(rng.normal(0, 1, (1, max(2, w // 6))).astype(np.float32), (w, h),
                         interpolation=cv2.INTER_LINEAR)
    streaks *= np.linspace(1.0, 0.2, h, dtype=np.float32)[:, None]
    return (1.0 + strength * field + 0.03 * streaks)[..., None]


def _tile_from(src: np.ndarray, out_hw: tuple[int, int], rng: np.random.Generator, jitter: float) -> np.ndarray:
    """Fill ``out_hw`` with randomly flipped, brightness-jittered copies of ``src``."""
    h, w = out_hw
    out = np.zeros((h, w, 3), np.float32)
    sh, sw = src.shape[:2]
    for y in range(0, h, sh):
        for x in range(0, w, sw):
            t = src.astype(np.float32)
            if rng.random() < 0.5:
                t = t[:, ::-1]
            t = t * rng.uniform(1 - jitter, 1 + jitter)
            out[y:y + sh, x:x + sw] = t[: h - y, : w - x]
    return out


def load_sources(texture: str | Path) -> tuple[list[np.ndarray], str]:
    """The stone source photos: the shipped crops for ``"default"``, else every photo in a folder."""
    if str(texture) == "default":
        paths = sorted(TEXTURE_DIR.glob("stone_*.jpg"))
        label = "default"
    else:
        folder = Path(texture)
        if not folder.is_dir():
            raise InputError(f"--texture: {folder} is neither 'default' nor a folder of photos")
        paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise InputError(f"--texture: {folder} holds no .jpg/.jpeg/.png photos")
        label = str(folder.resolve())
    sources = []
    for p in paths:
        im = _read(p)
        s = 1600.0 / max(im.shape[:2])
        if s < 1.0:
            im = cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        if min(im.shape[:2]) < 64:
            raise InputError(f"{p}: photo too small for a texture ({im.shape[1]}x{im.shape[0]})")
        sources.append(im)
    return sources, label


def build_textures(texture: str | Path, width_m: float, height_m: float, rng: np.random.Generator,
                   wall_px_per_m: float = 200.0) -> FacadeTextures:
    """Compose every texture of the scene; deterministic for a given ``rng`` state."""
    sources, label = load_sources(texture)
    logger.info("composing facade textures from %d photo(s) (%s)", len(sources), label)
    sand = np.array([0.90, 0.99, 1.08], np.float32)       # BGR: warm sandstone
    wall = _ashlar(sources, width_m, height_m, wall_px_per_m, rng, sand, (0.52, 0.66), (0.8, 1.7), (110, 260))
    wall *= _weathering(wall.shape[:2], rng, 0.10)
    light = np.array([0.96, 1.02, 1.08], np.float32) * 1.12
    relief = _ashlar(sources, 8.0, 8.0, 100.0, rng, light, (0.30, 0.45), (0.4, 0.9), (90, 200))
    cobbles = _read(TEXTURE_DIR / "cobbles_lund_10.jpg")
    cob = cv2.resize(cobbles, (cobbles.shape[1], cobbles.shape[0] * 2), interpolation=cv2.INTER_CUBIC)
    ground = _tile_from(cob, (cob.shape[0] * 3, cob.shape[1] * 2), rng, 0.06)
    ground *= _weathering(ground.shape[:2], rng, 0.08)
    sky = _read(TEXTURE_DIR / "sky_lund_23.jpg").astype(np.float32)
    glass_src = [cv2.flip(sky.astype(np.uint8), 0)] + sources
    glass = _ashlar(glass_src, width_m, height_m, 50.0, rng, np.array([0.55, 0.50, 0.45], np.float32),
                    (1.5, 2.5), (1.0, 2.0), (60, 120))
    glass = cv2.GaussianBlur(glass, (0, 0), 1.2) * 0.55 + 12.0
    door = _ashlar(sources, width_m, 4.0, 100.0, rng, np.array([0.25, 0.35, 0.30], np.float32), (0.7, 1.0), (0.4, 0.6), (200, 300))
    plaster = _read(TEXTURE_DIR / "plaster_lund_23.jpg")
    pl = cv2.resize(plaster, (plaster.shape[1] * 2, plaster.shape[0] * 2), interpolation=cv2.INTER_CUBIC)
    neighbour_l = _tile_from(pl, (pl.shape[0] * 4, pl.shape[1] * 8), rng, 0.05)
    neighbour_l *= _weathering(neighbour_l.shape[:2], rng, 0.12)
    brick = _read(TEXTURE_DIR / "brick_lund_27.jpg")
    neighbour_r = _tile_from(brick, (brick.shape[0] * 2, brick.shape[1] * 10), rng, 0.07)
    return FacadeTextures(
        wall=_tex(np.clip(wall, 0, 255), wall_px_per_m, wrap=False, levels=4),
        relief=_tex(np.clip(relief, 0, 255), 100.0, wrap=True),
        ground=_tex(np.clip(ground, 0, 255), 100.0, wrap=True),
        glass=_tex(np.clip(glass, 0, 255), 50.0, wrap=False, levels=2),
        door=_tex(np.clip(door, 0, 255), 100.0, wrap=True),
        neighbour_l=_tex(neighbour_l, 40.0, wrap=True),
        neighbour_r=_tex(neighbour_r, 60.0, wrap=True),
        load=_tex(brick.astype(np.float32), 120.0, wrap=True, levels=2),
        sky=sky, source=label)


def sample(tex: Texture, x_m: np.ndarray, y_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Bilinear colour of ``tex`` at surface metres ``(x_m, y_m)``: (N,) each → (N, 3) float32.

    ``footprint_m``: (N,) size of a sample on the surface; picks the mip level whose texel is
    closest to it, so far-away surfaces are not aliased.
    """
    n = len(x_m)
    out = np.empty((n, 3), np.float32)
    if n == 0:
        return out
    texel0 = 1.0 / tex.px_per_m
    lvl = np.clip(np.floor(np.log2(np.maximum(footprint_m, 1e-9) / texel0) + 0.5), 0, len(tex.levels) - 1).astype(np.int32)
    for k, img in enumerate(tex.levels):
        sel = np.flatnonzero(lvl == k)
        if len(sel) == 0:
            continue
        s = tex.px_per_m / 2 ** k
        h, w = img.shape[:2]
        u = x_m[sel] * s - 0.5
        v = (tex.height_m - y_m[sel]) * s - 0.5
        if tex.wrap:
            u = np.mod(u, w)
            v = np.mod(v, h)
        out[sel] = remap_points(img, u, v)
    return out


def remap_points(img: np.ndarray, u: np.ndarray, v: np.ndarray, *,
                 border: int = cv2.BORDER_REFLECT_101) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W, 3) at pixel coordinates ``(u, v)`` (N,) → (N, 3).

    ``border``: OpenCV border mode outside the image (``cv2.BORDER_WRAP`` tiles it)."""
    n = len(u)
    cols = 1024
    rows = -(-n // cols)
    mu = np.zeros(rows * cols, np.float32)
    mv = np.zeros(rows * cols, np.float32)
    mu[:n] = u
    mv[:n] = v
    res = cv2.remap(img, mu.reshape(rows, cols), mv.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=border)
    return res.reshape(-1, 3)[:n]
