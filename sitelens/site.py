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

    The drawing origin (bottom-left) lies at (``lat``, ``lon`` WGS84, ``alt`` m); the drawing +x
    axis points along compass bearing ``azimuth_deg`` (clockwise from north), +y straight up.
    The facade faces the side from which x runs to the right. ``alt`` is in the vertical datum
    of the drone's telemetry ``abs_alt`` (height above sea level in DJI's logs), since the GPS
    registration compares the two directly: a survey's ellipsoidal height would put every GPS
    pose a geoid undulation off (about 47 m in central Europe). The local ENU frame around the
    origin is not measurably changed by that choice.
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


SITE_VERSION = 1          # the site.json layout this version writes and reads
_NOT_IN_NAME = set("/\\#?%") | {chr(c) for c in range(32)} | {"\x7f"}


def site_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a site (it is a path segment of the server's URLs), or None."""
    if not name or name in (".", "..") or len(name) > 128:
        return "must be 1..128 characters, not '.' or '..'"
    bad = sorted(set(name) & _NOT_IN_NAME)
    if bad:
        return f"must not hold {' '.join(repr(c) for c in bad)} (a URL path segment)"
    return None


def _parse_config(path: Path, d: Any) -> SiteConfig:
    if not isinstance(d, dict):
        raise SiteError(f"{path}: expected a JSON object")
    unknown = set(d) - SITE_KEYS
    if unknown:
        raise SiteError(f"{path}: unknown key(s) {sorted(unknown)}")
    try:
        geo = d.get("geo")
        cfg = SiteConfig(
            name=str(d["name"]), drawing=str(d["drawing"]), px_per_m=float(d["px_per_m"]),
            width_px=int(d["width_px"]), height_px=int(d["height_px"]),
            geo=None if geo is None else FacadeGeo(**{k: float(geo[k]) for k in ("lat", "lon", "alt", "azimuth_deg")}),
            store_url=d.get("store_url"), version=int(d.get("version", 1)))
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise SiteError(f"{path}: bad or missing field {e}") from None
    if not (np.isfinite(cfg.px_per_m) and cfg.px_per_m > 0):
        raise SiteError(f"{path}: field 'px_per_m' must be a positive number, got {cfg.px_per_m}")
    if cfg.width_px < 1 or cfg.height_px < 1:
        raise SiteError(f"{path}: fields 'width_px' and 'height_px' must be ≥ 1, got {cfg.width_px} and {cfg.height_px}")
    if cfg.geo is not None and not all(np.isfinite(v) for v in vars(cfg.geo).values()):
        raise SiteError(f"{path}: field 'geo' must hold finite numbers")
    if cfg.store_url is not None and not isinstance(cfg.store_url, str):
        raise SiteError(f"{path}: field 'store_url' must be a database URL string, got {cfg.store_url!r}")
    if not 1 <= cfg.version <= SITE_VERSION:
        raise SiteError(f"{path}: field 'version' is {cfg.version}: a site of a newer sitelens (this one reads "
                        f"version {SITE_VERSION})")
    return cfg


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
            d = json.loads(cfg_path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as e:    # JSONDecodeError and UnicodeDecodeError too
            raise SiteError(f"{cfg_path}: cannot read site config: {e}") from None
        site = Site(root.resolve(), _parse_config(cfg_path, d))
        try:
            site.resolve(site.config.drawing)
        except SiteError:
            raise SiteError(f"{cfg_path}: field 'drawing' {site.config.drawing!r} lies outside the site folder") from None
        return site

    @staticmethod
    def init(path: str | os.PathLike[str], drawing_image: np.ndarray, px_per_m: float, *,
             name: str | None = None, geo: FacadeGeo | None = None,
             camera_file: str | os.PathLike[str] | None = None) -> "Site":
        """Create a site folder with its drawing raster and an empty store.

        ``drawing_image``: (H, W[, 3]) uint8 raster at ``px_per_m`` pixels per drawing metre;
        ``camera_file``: the drone camera's intrinsics JSON, copied in as camera.json. Writes
        into a temporary sibling folder and renames it into place, so a failure leaves nothing
        half-made (the camera file too: it was copied after the rename).
        """
        import cv2

        from sitelens.outdir import folder_lock, is_os_litter, replace_dir, work_dir

        root = Path(path)
        if not (np.isfinite(px_per_m) and px_per_m > 0):
            raise InputError(f"--px-per-m: must be a positive number, got {px_per_m}")
        if drawing_image is None or drawing_image.ndim not in (2, 3) or drawing_image.size == 0:
            raise InputError("drawing: empty image")
        site_name = name or Path(os.path.abspath(root)).name
        why = site_name_problem(site_name)
        if why:
            raise InputError(f"--name {site_name!r}: a site name {why}" if name else
                             f"{root}: the folder's name {site_name!r} is the site's name, and a site name {why}; "
                             "give another with --name")
        with folder_lock(root):              # two inits into one folder: the second is refused
            if root.exists() and not root.is_dir():
                raise SiteError(f"{root}: exists and is a file, not a folder")
            if root.is_dir() and any(not is_os_litter(e.name) for e in root.iterdir()):
                raise SiteError(f"{root}: already exists and is not empty")
            tmp = work_dir(root, "init")    # and what a killed init left beside it is tidied
            try:
                (tmp / "references").mkdir()
                (tmp / "cache").mkdir()
                if not cv2.imwrite(str(tmp / "drawing.png"), drawing_image):
                    raise SiteError(f"{root}: could not write drawing.png")
                h, w = drawing_image.shape[:2]
                cfg = SiteConfig(name=site_name, drawing="drawing.png", px_per_m=float(px_per_m),
                                 width_px=int(w), height_px=int(h), geo=geo)
                d = asdict(cfg)
                (tmp / SITE_FILE).write_text(json.dumps(d, indent=2))
                site = Site(tmp, cfg)
                if camera_file is not None:
                    try:
                        shutil.copyfile(camera_file, site.camera_path())
                    except OSError as e:
                        raise SiteError(f"{camera_file}: cannot copy the camera file ({e.strerror or e})") from None
                site.store.create_all()
                site.store.dispose()
                replace_dir(tmp, root)          # the usual permissions, a symlinked root written through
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
            what = self.root / "store.sqlite" if not self.config.store_url else f"{self.root / SITE_FILE}: store_url"
            try:
                store = Store(url)
            except Exception as e:          # sqlalchemy's ArgumentError, a driver not installed
                raise SiteError(f"{what}: cannot open the store {url!r} ({e})") from None
            store.open_checked(str(what))
            self._store = store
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
