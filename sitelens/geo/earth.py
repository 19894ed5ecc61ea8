"""Earth coordinates: WGS84 geodetic ↔ local East-North-Up metres around a site origin.

The conversion is PROJ's exact pipeline (geodetic → ECEF with ``cart``, then ECEF → ENU with
``topocentric``), so a round trip is exact to well below a millimetre anywhere on a site; no
flat-earth or small-angle approximation is made. For export to GIS tools, ``utm_crs`` picks the
site's WGS 84 / UTM zone and ``EnuFrame.to_crs`` takes ENU points into it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from pyproj import CRS, Transformer
from pyproj.enums import TransformDirection

from sitelens.errors import InputError

logger = logging.getLogger(__name__)


def _check_origin(lat0: float, lon0: float, alt0: float) -> None:
    vals = {"lat0": lat0, "lon0": lon0, "alt0": alt0}
    for name, v in vals.items():
        if not np.isfinite(v):
            raise InputError(f"EnuFrame: {name} must be a finite number, got {v}")
    if abs(lat0) > 90:
        raise InputError(f"EnuFrame: lat0 must lie in [-90, 90] degrees, got {lat0}")
    if abs(lon0) > 180:
        raise InputError(f"EnuFrame: lon0 must lie in [-180, 180] degrees, got {lon0}")


@dataclass(frozen=True)
class EnuFrame:
    """A local ENU frame with its origin at (``lat0``, ``lon0`` degrees WGS84, ``alt0`` m above the ellipsoid).

    Axes: x east, y north, z up (metres), tangent to the ellipsoid at the origin.
    """

    lat0: float
    lon0: float
    alt0: float
    _tr: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_origin(self.lat0, self.lon0, self.alt0)
        # plain floats: numpy 2 writes a numpy scalar's repr as np.float64(55.7), which PROJ would
        # read as another origin, thousands of km away, without a word
        for name in ("lat0", "lon0", "alt0"):
            object.__setattr__(self, name, float(getattr(self, name)))
        pipeline = ("+proj=pipeline +step +proj=cart +ellps=WGS84 "
                    f"+step +proj=topocentric +ellps=WGS84 +lat_0={self.lat0!r} +lon_0={self.lon0!r} +h_0={self.alt0!r}")
        object.__setattr__(self, "_tr", Transformer.from_pipeline(pipeline))

    def to_enu(self, lat: np.ndarray | float, lon: np.ndarray | float, alt: np.ndarray | float) -> np.ndarray:
        """Geodetic degrees/metres (broadcastable, N values) → ENU metres, ``(N, 3)``."""
        lat_a, lon_a, alt_a = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat, lon, alt)))
        e, n, u = self._tr.transform(lon_a.ravel(), lat_a.ravel(), alt_a.ravel())
        return np.column_stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)])

    def to_geodetic(self, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ENU metres ``(N, 3)`` (or ``(3,)``) → ``(lat, lon, alt)``, each ``(N,)``, degrees and metres."""
        p = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
        lon, lat, alt = self._tr.transform(p[:, 0], p[:, 1], p[:, 2], direction=TransformDirection.INVERSE)
        return np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float)

    def to_crs(self, enu: np.ndarray, crs: CRS) -> np.ndarray:
        """ENU metres ``(N, 3)`` → ``(N, 3)`` in a projected ``crs`` (e.g. UTM, a state plane):
        x, y its easting and northing, in its units; z the frame's height, unchanged by the map
        projection, in the CRS's vertical unit (``vertical_unit_m``; US feet for a feet CRS)."""
        lat, lon, alt = self.to_geodetic(enu)
        x, y = Transformer.from_crs("EPSG:4326", horizontal_crs(crs), always_xy=True).transform(lon, lat)
        return np.column_stack([np.asarray(x, float), np.asarray(y, float), alt / vertical_unit_m(crs)])


def horizontal_crs(crs: CRS) -> CRS:
    """The horizontal part of a compound CRS (e.g. "SWEREF99 TM + RH2000 height"), else crs."""
    return crs.sub_crs_list[0] if crs.is_compound else crs


def vertical_unit_m(crs: CRS) -> float:
    """Metres per height unit of a CRS: its vertical part's unit (compound CRS), else its own
    linear unit (a projected CRS in US feet has its heights in US feet), else 1."""
    try:
        if crs.is_compound and len(crs.sub_crs_list) > 1:
            return float(crs.sub_crs_list[1].axis_info[0].unit_conversion_factor)
        if crs.is_projected:
            return float(crs.axis_info[0].unit_conversion_factor)
    except (IndexError, AttributeError):
        pass
    return 1.0


def utm_crs(lat_deg: float, lon_deg: float) -> CRS:
    """The WGS 84 / UTM zone CRS (EPSG:326zz north, 327zz south) holding (lat°, lon°): the
    regular 6° zones, without the Norway and Svalbard exceptions (as OpenDroneMap picks them);
    beyond the UTM latitudes (≥ 84° N, < 80° S) WGS 84 / UPS North or South (E, N)."""
    _check_origin(lat_deg, lon_deg, 0.0)
    if lat_deg >= 84.0 or lat_deg < -80.0:
        return CRS.from_epsg(5041 if lat_deg > 0 else 5042)
    zone = min(int((lon_deg + 180.0) // 6.0) + 1, 60)
    return CRS.from_epsg((32600 if lat_deg >= 0 else 32700) + zone)
