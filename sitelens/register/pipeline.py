"""One entry point for every registration method: the :class:`Registrar`.

A Registrar belongs to one site and holds what the methods need, loaded once: the
reference database (features), the marker map (fiducial), the facade georeference and
camera intrinsics (gps). It is not thread-safe: use one per worker thread.

``auto`` tries the fiducial method where the map's markers are seen and the features method
otherwise, or where a lone marker fixes the frame without an error estimate (features win there
when they register it); the GPS position (when telemetry is given) narrows the features candidates.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sitelens.errors import InputError
from sitelens.io.images import decode_image, read_image  # noqa: F401  (re-exported: the pipeline's image entry points)
from sitelens.register.result import Registration, failed
from sitelens.site import Site

logger = logging.getLogger(__name__)

METHODS = ("gps", "fiducial", "features", "auto")



def check_site_can(site: Site, method: str, *, camera_given: bool = False) -> None:
    """InputError when ``site`` lacks what ``method`` registers with, before any frame: reference
    photos (features), a marker map (fiducial), either (auto); for gps the facade georeference
    (site init --geo/--azimuth) and the camera's intrinsics (``camera_given``: --camera, else the
    site's camera.json). Every frame would fail alike otherwise (`register` exit 0, a Gabriel
    engine answering each frame "not ok")."""
    from sitelens.store import MarkerRow, ReferenceRow

    if method == "gps":
        if site.config.geo is None:
            raise InputError(f"--method gps: site {site.root} has no facade georeference "
                             "(sitelens site init --geo LAT,LON,ALT --azimuth DEG)")
        if not camera_given and not site.camera_path().is_file():
            raise InputError(f"--method gps: needs the drone camera's intrinsics: --camera FILE, or {site.camera_path()}")
        return
    with site.store.session() as s:
        refs = s.query(ReferenceRow).count()
        markers = s.query(MarkerRow).count()
    if method == "features" and not refs:
        raise InputError(f"--method features: site {site.root} has no reference photos (sitelens reference add)")
    if method == "fiducial" and not markers:
        raise InputError(f"--method fiducial: site {site.root} has no marker map (sitelens markers add)")
    if method == "auto" and not (refs or markers):
        raise InputError(f"--method auto: site {site.root} has neither reference photos (sitelens reference add) "
                         "nor a marker map (sitelens markers add)")


@dataclass(frozen=True)
class RegisterConf:
    """Settings of the registration pipeline. ``features``/``fiducial`` hold the methods' own confs."""

    method: str = "auto"
    features: Any = None       # sitelens.register.features.FeatureConf; None → its defaults
    fiducial: Any = None       # sitelens.register.fiducial.FiducialConf; None → its defaults
    gps_narrowing: bool = True  # let telemetry narrow the features candidates
    gps_radius_m: float = 6.0  # drawing metres; overrides FeatureConf.gps_radius_m (the benchmarks ran with 6)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"--method: must be one of {', '.join(METHODS)}, got {self.method!r}")


class Registrar:
    """Registers frames of one site with the configured method."""

    def __init__(self, site: Site, conf: RegisterConf = RegisterConf(), intrinsics: Any = None) -> None:
        self.site = site
        self.conf = conf
        self.intrinsics = intrinsics
        self._warned_aspect: set[tuple[int, int]] = set()   # frame sizes told of a stretched camera
        self._db = None
        self._markers = None
        self._markers_loaded = False

    # -- lazily loaded method state -------------------------------------------------------
    def feature_conf(self):
        from sitelens.register.features import FeatureConf

        return self.conf.features or FeatureConf()

    def fiducial_conf(self):
        from sitelens.register.fiducial import FiducialConf

        return self.conf.fiducial or FiducialConf()

    @property
    def db(self):
        if self._db is None:
            from sitelens.register.features import ReferenceDB

            self._db = ReferenceDB.build(self.site, self.feature_conf())
        return self._db

    @property
    def marker_map(self):
        if not self._markers_loaded:
            from sitelens.register.site_setup import load_site_marker_map

            self._markers = load_site_marker_map(self.site)
            self._markers_loaded = True
        return self._markers

    def warm_up(self) -> None:
        """Load everything the configured method needs now, not on the first frame."""
        if self.conf.method in ("features", "auto") and self._has_references():
            _ = self.db
        if self.conf.method in ("fiducial", "auto"):
            _ = self.marker_map

    def _has_references(self) -> bool:
        from sitelens.store import ReferenceRow

        with self.site.store.session() as s:
            return s.query(ReferenceRow).count() > 0

    # -- registration --------------------------------------------------------------------
    def register(self, image: np.ndarray, *, name: str, telemetry: Any = None,
                 method: str | None = None) -> Registration:
        """Register one frame (BGR or grey uint8). A frame that cannot be registered is a
        not-ok :class:`Registration` with its reason, never an exception."""
        method = method or self.conf.method
        t0 = time.perf_counter()
        h, w = image.shape[:2]
        try:
            if method == "gps":
                reg = self._gps(image, name, telemetry)
            elif method == "fiducial":
                reg = self._fiducial(image, name)
            elif method == "features":
                reg = self._features(image, name, telemetry)
            elif method == "auto":
                reg = self._auto(image, name, telemetry)
            else:
                raise InputError(f"method: unknown registration method {method!r}")
        except InputError:
            raise
        except Exception as e:  # a frame never kills a flight: report it
            logger.exception("registering %s failed", name)
            reg = failed(name, method, "error", f"{type(e).__name__}: {e}", width=w, height=h)
        total = 1000.0 * (time.perf_counter() - t0)
        return _with(reg, latency_ms=total, width=w, height=h)

    def _gps(self, image: np.ndarray, name: str, telemetry: Any) -> Registration:
        from sitelens.register.gps import localize_gps

        h, w = image.shape[:2]
        geo = self.site.config.geo
        if geo is None:
            return failed(name, "gps", "no_telemetry", "the site has no facade georeference (site init --geo/--azimuth)", width=w, height=h)
        if self.intrinsics is None:
            return failed(name, "gps", "no_telemetry", "no camera intrinsics given (--camera)", width=w, height=h)
        intr = self.intrinsics
        if (intr.width, intr.height) != (w, h):
            if abs(math.log((intr.width / intr.height) / (w / h))) > 0.01 and (w, h) not in self._warned_aspect:
                self._warned_aspect.add((w, h))
                logger.warning("camera intrinsics are %dx%d but the frames %dx%d, another aspect ratio: they are "
                               "stretched to fit, which a video mode that crops the sensor is not (give --camera "
                               "for this video mode)", intr.width, intr.height, w, h)
            intr = intr.scaled(w, h)
        return localize_gps(telemetry, intr, geo, name=name)

    def _fiducial(self, image: np.ndarray, name: str) -> Registration:
        from sitelens.register.fiducial import localize_fiducial

        h, w = image.shape[:2]
        if self.marker_map is None:
            return failed(name, "fiducial", "no_markers", "the site has no marker map (sitelens markers add)", width=w, height=h)
        return localize_fiducial(image, self.marker_map, name=name, conf=self.fiducial_conf())

    def _near(self, telemetry: Any) -> tuple[tuple[float, float] | None, float | None]:
        if telemetry is None or not self.conf.gps_narrowing or self.site.config.geo is None:
            return None, None
        try:
            from sitelens.register.gps import gps_drawing_position

            x, y, _dist = gps_drawing_position(telemetry, self.site.config.geo)
        except Exception as e:  # narrowing is an optimisation only
            logger.debug("no GPS narrowing: %s", e)
            return None, None
        if not (np.isfinite(x) and np.isfinite(y)):
            return None, None
        return (float(x), float(y)), self.conf.gps_radius_m

    def _features(self, image: np.ndarray, name: str, telemetry: Any) -> Registration:
        from sitelens.register.features import localize_features

        h, w = image.shape[:2]
        if not self._has_references():
            return failed(name, "features", "no_candidates", "the site has no reference images (sitelens reference add)", width=w, height=h)
        near, radius = self._near(telemetry)
        return localize_features(image, self.db, name=name, conf=self.feature_conf(),
                                 near_drawing_m=near, near_radius_m=radius)

    def _auto(self, image: np.ndarray, name: str, telemetry: Any) -> Registration:
        """Markers where they fix the frame, else features. One marker's four corners fit a
        homography exactly and say nothing of its error (``error_estimate_cm`` infinite): a 30 px
        marker in a corner of a 720p frame put its centre 0.8 m off and the far corner metres.
        Such a frame is registered by features where they succeed, by its marker where not."""
        fid = None
        if self.marker_map is not None:
            fid = self._fiducial(image, name)
            if fid.ok and fid.error_estimate_cm is not None and math.isfinite(fid.error_estimate_cm):
                return fid
        reg = self._features(image, name, telemetry)
        return fid if fid is not None and fid.ok and not reg.ok else reg


def _with(reg: Registration, **changes: Any) -> Registration:
    from dataclasses import replace

    if reg.width and reg.height:
        changes.pop("width", None)
        changes.pop("height", None)
    return replace(reg, **changes)
