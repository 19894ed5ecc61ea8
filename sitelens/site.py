"""The Site: a project folder and its store. It knows paths, not algorithms.

Layout of a site folder::

    SITE/site.json        name, drawing file, px_per_m, size, optional facade georeference
    SITE/drawing.png      the drawing raster (drawing metres: origin bottom-left, x right, y up)
    SITE/store.sqlite     the SQLAlchemy store (references, markers, flights, annotations, ...)
    SITE/references/      reference photos, copied in
    SITE/cache/           derived artefacts whose names encode their settings
    SITE/camera.json      optional drone camera intrinsics (gps method, follow-up plans)
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitelens.errors import InputError, SiteError

SITE_FILE = "site.json"
SITE_KEYS = {"name", "drawing", "px_per_m", "width_px", "height_px", "geo", "store_url", "version"}


@dataclass(frozen=True)
class FacadeGeo:
    """Georeference of the drawing plane (a vertical facade).

    The drawing origin (bottom-left) lies at (``lat``, ``lon``, ``alt`` m above the ellipsoid,
    WGS84); the drawing +x axis points along compass bearing ``azimuth_deg`` (clockwise from
    north), +y straight up. The facade faces the side from which x runs to the right.
    """

    lat: float
    lon: float
    alt: float
    azimuth_deg: float


@dataclass(frozen=True)
class SiteConfig:
    name: str
    drawing: str
    px_per_m: float
    width_px: int
    height_px: int
    geo: FacadeGeo | None = None
    store_url: str | None = None
    version: int = 1


def _parse_config(path: Path, d: Any) -> SiteConfig:
    if not isinstance(d, dict):
        raise SiteError(f"{path}: expected a JSON object")
    unknown = set(d) - SITE_KEYS
    if unknown:
        raise SiteError(f"{path}: unknown key(s) {sorted(unknown)}")
    try:
        geo = d.get("geo")
        return SiteConfig(
            name=str(d["name"]), drawing=str(d["drawing"]), px_per_m=float(d["px_per_m"]),
            width_px=int(d["width_px"]), height_px=int(d["height_px"]),
            geo=None if geo is None else FacadeGeo(**{k: float(geo[k]) for k in ("lat", "lon", "alt", "azimuth_deg")}),
            store_url=d.get("store_url"), version=int(d.get("version", 1)))
    except (KeyError, TypeError, ValueError) as e:
        raise SiteError(f"{path}: bad or missing field {e}") from None


class Site:
    """An open site folder. ``Site.open(path)`` raises :class:`SiteError` when it is not one."""

    def __init__(self, root: Path, config: SiteConfig) -> None:
        self.root = root
        self.config = config
        self._store = None

    # -- opening and creating -------------------------------------------------------------
    @staticmethod
    def open(path: str | os.PathLike[str]) -> "Site":
        root = Path(path)
        if not root.is_dir():
            raise SiteError(f"{root}: site folder does not exist")
        cfg_path = root / SITE_FILE
        if not cfg_path.is_file():
            raise SiteError(f"{root}: not a site folder (no {SITE_FILE}); create one with 'sitelens site init'")
        try:
            d = json.loads(cfg_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SiteError(f"{cfg_path}: cannot read site config: {e}") from None
        return Site(root.resolve(), _parse_config(cfg_path, d))

    @staticmethod
    def init(path: str | os.PathLike[str], drawing_image: np.ndarray, px_per_m: float, *,
             name: str | None = None, geo: FacadeGeo | None = None) -> "Site":
        """Create a site folder with its drawing raster and an empty store.

        ``drawing_image``: (H, W[, 3]) uint8 raster at ``px_per_m`` pixels per drawing metre.
        Writes into a temporary sibling folder and renames it into place, so a failure leaves
        nothing half-made.
        """
        import cv2

        root = Path(path)
        if root.exists() and any(root.iterdir()):
            raise SiteError(f"{root}: already exists and is not empty")
        if not (np.isfinite(px_per_m) and px_per_m > 0):
            raise InputError(f"--px-per-m: must be a positive number, got {px_per_m}")
        if drawing_image is None or drawing_image.ndim not in (2, 3) or drawing_image.size == 0:
            raise InputError("drawing: empty image")
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}-", dir=root.parent))
        try:
            (tmp / "references").mkdir()
            (tmp / "cache").mkdir()
            if not cv2.imwrite(str(tmp / "drawing.png"), drawing_image):
                raise SiteError(f"{root}: could not write drawing.png")
            h, w = drawing_image.shape[:2]
            cfg = SiteConfig(name=name or root.name, drawing="drawing.png", px_per_m=float(px_per_m),
                             width_px=int(w), height_px=int(h), geo=geo)
            d = asdict(cfg)
            (tmp / SITE_FILE).write_text(json.dumps(d, indent=2))
            site = Site(tmp, cfg)
            site.store.create_all()
            site.store.dispose()
            if root.exists():
                root.rmdir()
            tmp.rename(root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return Site.open(root)

    # -- paths ----------------------------------------------------------------------------
    @property
    def store(self):
        from sitelens.store import Store

        if self._store is None:
            url = self.config.store_url or f"sqlite:///{self.root / 'store.sqlite'}"
            self._store = Store(url)
        return self._store

    def drawing_path(self) -> Path:
        return self.root / self.config.drawing

    def drawing(self) -> np.ndarray:
        """The drawing raster, (H, W, 3) uint8 BGR."""
        import cv2

        img = cv2.imread(str(self.drawing_path()), cv2.IMREAD_COLOR)
        if img is None:
            raise SiteError(f"{self.drawing_path()}: cannot read the site's drawing")
        return img

    @property
    def drawing_size_m(self) -> tuple[float, float]:
        """(width, height) of the drawing in metres."""
        c = self.config
        return c.width_px / c.px_per_m, c.height_px / c.px_per_m

    def camera_path(self) -> Path:
        """``SITE/camera.json``: the drone camera's intrinsics, when the site knows them."""
        return self.root / "camera.json"

    def intrinsics(self):
        """The site's camera :class:`~sitelens.geo.camera.Intrinsics`, or None without ``camera.json``."""
        from sitelens.geo.camera import Intrinsics

        p = self.camera_path()
        return Intrinsics.from_json(p) if p.is_file() else None

    def cache_path(self, name: str) -> Path:
        p = self.root / "cache" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def resolve(self, rel: str) -> Path:
        """A path inside the site folder; raises :class:`SiteError` for one that escapes it."""
        p = (self.root / rel).resolve()
        if not p.is_relative_to(self.root):
            raise SiteError(f"{rel}: path is outside the site folder")
        return p

    def references_dir(self) -> Path:
        return self.root / "references"

    def close(self) -> None:
        if self._store is not None:
            self._store.dispose()
            self._store = None
