"""A site's annotations out: GeoJSON (drawing metres, and WGS84 when georeferenced), CSV and BCF.

An annotation (:class:`~sitelens.store.AnnotationRow`) is a point on the drawing in metres
(origin bottom-left, x right, y up), optionally with the frame pixel it was made on and a crop
of that frame (``snapshot``, a path relative to the site folder).

WGS84: with a facade georeference (:class:`~sitelens.site.FacadeGeo`) the drawing point
``(x, y)`` lies at ENU ``x·a + y·up`` around the drawing origin (``a`` along
``azimuth_deg``), which PROJ turns into latitude, longitude and a height in the vertical datum
of the georeference's ``alt`` (the drone telemetry's, above sea level in DJI's logs; see
:class:`~sitelens.site.FacadeGeo`). GeoJSON geometry is therefore ``[lon, lat]``: RFC 7946
makes a third coordinate a height above the WGS 84 ellipsoid, which this height is not (a geoid
undulation apart, about 47 m in central Europe); the height is the ``alt_m`` property.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Iterable, Literal

import cv2
import numpy as np

from sitelens.errors import InputError, SiteError
from sitelens.geo.homography import drawing_to_pixel
from sitelens.site import FacadeGeo, Site

logger = logging.getLogger(__name__)

CSV_COLUMNS = ("id", "created", "label", "note", "author", "x_m", "y_m", "lat", "lon", "alt_m",
               "flight_id", "frame", "frame_u_px", "frame_v_px", "snapshot")


@dataclass(frozen=True)
class AnnotationRecord:
    """One annotation as exported. ``x_m, y_m``: drawing metres; ``frame_px``: (u, v) or None."""

    id: int
    created: datetime
    label: str
    note: str
    author: str
    x_m: float
    y_m: float
    flight_id: int | None = None
    frame: str | None = None
    frame_px: tuple[float, float] | None = None
    snapshot: str | None = None


def load_annotations(site: Site) -> list[AnnotationRecord]:
    """Every annotation of ``site``'s store, oldest first."""
    from sitelens.store import AnnotationRow

    with site.store.session() as s:
        rows = s.query(AnnotationRow).order_by(AnnotationRow.id).all()
        out = []
        for r in rows:
            fp = r.frame_px
            created = r.created if r.created.tzinfo else r.created.replace(tzinfo=timezone.utc)
            out.append(AnnotationRecord(
                id=int(r.id), created=created, label=r.label, note=r.note or "", author=r.author or "",
                x_m=float(r.x_m), y_m=float(r.y_m), flight_id=r.flight_id, frame=r.frame,
                frame_px=None if not fp else (float(fp[0]), float(fp[1])), snapshot=r.snapshot))
    return out


def drawing_to_wgs84(geo: FacadeGeo, xy_m: np.ndarray) -> np.ndarray:
    """Drawing metres ``(N, 2)`` on a georeferenced facade → ``(N, 3)`` lat, lon (degrees WGS84), alt
    (m, in the vertical datum of ``geo.alt``: the telemetry's, not the ellipsoid's)."""
    from sitelens.geo.camera import facade_axes
    from sitelens.geo.earth import EnuFrame

    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    origin, a, up, _n = facade_axes(geo)
    enu = origin + xy[:, :1] * a + xy[:, 1:2] * up
    lat, lon, alt = EnuFrame(geo.lat, geo.lon, geo.alt).to_geodetic(enu)
    return np.column_stack([lat, lon, alt])


def _props(r: AnnotationRecord) -> dict[str, Any]:
    return {"id": r.id, "created": r.created.isoformat(), "label": r.label, "note": r.note, "author": r.author,
            "x_m": r.x_m, "y_m": r.y_m, "flight_id": r.flight_id, "frame": r.frame,
            "frame_px": None if r.frame_px is None else list(r.frame_px), "snapshot": r.snapshot}


def to_geojson(records: Iterable[AnnotationRecord], geo: FacadeGeo | None, *,
               crs: Literal["auto", "wgs84", "drawing"] = "auto", site_name: str = "") -> dict[str, Any]:
    """A GeoJSON FeatureCollection of Points.

    ``crs="wgs84"`` (the default ``auto`` when ``geo`` is given): RFC 7946 geometry
    ``[lon, lat]`` (its third coordinate would be an ellipsoidal height; ``alt_m`` is in the
    datum of ``geo.alt``, which the collection's ``sitelens:height`` member says); ``"drawing"`` (``auto`` without ``geo``): geometry ``[x_m, y_m]`` in
    drawing metres, which RFC 7946 does not define, so the collection says so in its
    ``sitelens:crs`` member. Every feature's properties always carry ``x_m``/``y_m`` and, when
    georeferenced, ``lat``/``lon``/``alt_m``.
    """
    if crs not in ("auto", "wgs84", "drawing"):
        raise InputError(f"crs: must be auto, wgs84 or drawing, got {crs!r}")
    if crs == "wgs84" and geo is None:
        raise InputError("crs=wgs84: the site has no facade georeference (site init --geo)")
    records = list(records)
    use_wgs = crs == "wgs84" or (crs == "auto" and geo is not None)
    llh = drawing_to_wgs84(geo, np.array([[r.x_m, r.y_m] for r in records])) if (geo is not None and records) else None
    feats = []
    for i, r in enumerate(records):
        props = _props(r)
        # a point too far off the facade for WGS84 (stored before the server refused those) has
        # no lat/lon, and in WGS84 no geometry (RFC 7946 allows null), rather than NaN in the file
        on_earth = llh is not None and bool(np.isfinite(llh[i]).all())
        if on_earth:
            props.update(lat=float(llh[i, 0]), lon=float(llh[i, 1]), alt_m=float(llh[i, 2]))
        coords = ([float(llh[i, 1]), float(llh[i, 0])] if on_earth else None) if use_wgs else [r.x_m, r.y_m]
        feats.append({"type": "Feature", "id": r.id,
                      "geometry": None if coords is None else {"type": "Point", "coordinates": coords},
                      "properties": props})
    out: dict[str, Any] = {"type": "FeatureCollection", "features": feats,
                           "sitelens:crs": "EPSG:4326 (lon, lat; RFC 7946)" if use_wgs
                           else "drawing metres (origin bottom-left, x right, y up)"}
    if geo is not None:
        out["sitelens:height"] = ("alt_m: metres in the vertical datum of the site's georeference alt (the drone "
                                  "telemetry's abs_alt, above sea level in DJI's logs), not above the ellipsoid")
    if site_name:
        out["name"] = site_name
    return out


_PLAIN_NUMBER = re.compile(r"[+-]?[0-9]+(?:[.,][0-9]+)?")


def csv_text(text: str) -> str:
    """A free-text cell a spreadsheet shows as text: one starting with ``= + - @``, a tab or a CR
    is prefixed with ``'`` (OWASP's advice), else Excel and LibreOffice evaluate it as a formula
    ("- crack at window 3" shows as #NAME?; "=HYPERLINK(…)" becomes a link)."""
    if text[:1] not in ("=", "+", "-", "@", "\t", "\r") or _PLAIN_NUMBER.fullmatch(text):
        return text           # a number such as -5 or +0.3 is no formula: left as it is
    return "'" + text


def to_csv(records: Iterable[AnnotationRecord], geo: FacadeGeo | None) -> str:
    """CSV with :data:`CSV_COLUMNS` (lat/lon/alt_m empty without a georeference). Free text
    (label, note, author, frame name) goes through :func:`csv_text`: no cell is run as a formula."""
    records = list(records)
    llh = drawing_to_wgs84(geo, np.array([[r.x_m, r.y_m] for r in records])) if (geo is not None and records) else None
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")   # RFC 4180; with "\n" a bare CR in a note went unquoted
    w.writerow(CSV_COLUMNS)
    for i, r in enumerate(records):
        lat = lon = alt = ""
        if llh is not None and np.isfinite(llh[i]).all():
            lat, lon, alt = f"{llh[i, 0]:.9f}", f"{llh[i, 1]:.9f}", f"{llh[i, 2]:.3f}"
        fu, fv = ("", "") if r.frame_px is None else (f"{r.frame_px[0]:.2f}", f"{r.frame_px[1]:.2f}")
        w.writerow([r.id, r.created.isoformat(), csv_text(r.label), csv_text(r.note), csv_text(r.author),
                    f"{r.x_m:.4f}", f"{r.y_m:.4f}",
                    lat, lon, alt, "" if r.flight_id is None else r.flight_id, csv_text(r.frame or ""), fu, fv,
                    r.snapshot or ""])
    return buf.getvalue()


# -- BCF -----------------------------------------------------------------------------------
def drawing_crop_png(site: Site, xy_m: tuple[float, float], *, half_size_m: float = 2.0,
                     out_px: int = 400, drawing: np.ndarray | None = None) -> bytes:
    """A square crop of the drawing around ``xy_m`` with a red cross on the point, as PNG bytes.

    ``drawing``: the site's drawing raster when the caller has it already (read once per export).
    """
    img = site.drawing() if drawing is None else drawing
    ppm = site.config.px_per_m
    u, v = drawing_to_pixel(np.array([xy_m]), ppm, img.shape[0])[0]
    r = max(int(round(half_size_m * ppm)), 8)
    cu, cv_ = int(round(u)), int(round(v))
    crop = np.full((2 * r, 2 * r, 3), 235, np.uint8)  # beyond the drawing's edge: light grey
    h, w = img.shape[:2]
    x0, y0, x1, y1 = max(cu - r, 0), max(cv_ - r, 0), min(cu + r, w), min(cv_ + r, h)
    if x1 > x0 and y1 > y0:
        crop[y0 - (cv_ - r):y1 - (cv_ - r), x0 - (cu - r):x1 - (cu - r)] = img[y0:y1, x0:x1]
    crop = cv2.resize(crop, (out_px, out_px), interpolation=cv2.INTER_AREA)
    c = out_px // 2
    cv2.drawMarker(crop, (c, c), (0, 0, 255), cv2.MARKER_CROSS, out_px // 8, 2, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", crop)
    if not ok:
        raise SiteError(f"{site.root}: could not encode a drawing crop")
    return png.tobytes()


def snapshot_png(site: Site, r: AnnotationRecord, drawing: np.ndarray | None = None) -> bytes:
    """The annotation's snapshot as PNG: its stored frame crop when there is one, else a drawing crop."""
    if r.snapshot:
        try:
            p = site.resolve(r.snapshot)
        except SiteError:
            logger.warning("annotation %s: snapshot path %r is outside the site; using a drawing crop", r.id, r.snapshot)
            p = None
        if p is not None and p.is_file():
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is not None:
                ok, png = cv2.imencode(".png", img)
                if ok:
                    return png.tobytes()
            logger.warning("annotation %s: snapshot %s is unreadable; using a drawing crop", r.id, p)
    return drawing_crop_png(site, (r.x_m, r.y_m), drawing=drawing)


def to_bcfzip(site: Site, records: Iterable[AnnotationRecord], version: str = "2.1", *,
              view_height_m: float = 4.0) -> bytes:
    """A ``.bcfzip`` with one topic per annotation (see :mod:`sitelens.io.bcf`)."""
    from sitelens.io.bcf import BcfProject, BcfTopic, OrthoView, bcfzip_bytes

    geo = site.config.geo
    az = 90.0 if geo is None else float(geo.azimuth_deg)
    drawing = site.drawing()
    ok, drawing_png = cv2.imencode(".png", drawing)
    if not ok:
        raise SiteError(f"{site.drawing_path()}: could not encode the drawing")
    project = BcfProject(name=site.config.name, drawing_name=site.config.drawing, drawing_png=drawing_png.tobytes())
    topics = []
    for r in records:
        where = f"at ({r.x_m:.3f} m, {r.y_m:.3f} m) on the drawing"
        if r.frame:
            where += f", made on frame {r.frame}"
            if r.frame_px is not None:
                where += f" at pixel ({r.frame_px[0]:.1f}, {r.frame_px[1]:.1f})"
        topics.append(BcfTopic(
            key=str(r.id), title=r.label.strip() or f"annotation {r.id}", created=r.created,
            author=r.author.strip() or "sitelens", description=f"{r.label} {where}.",
            labels=(r.label,) if r.label.strip() else (), comment=r.note, snapshot_png=snapshot_png(site, r, drawing),
            view=OrthoView(target_drawing_m=(r.x_m, r.y_m), height_m=view_height_m, aspect=1.0, azimuth_deg=az),
            marker_drawing_m=(r.x_m, r.y_m), index=r.id))
    return bcfzip_bytes(topics, project, version)


def geojson_bytes(records: Iterable[AnnotationRecord], site: Site, crs: str = "auto") -> bytes:
    return json.dumps(to_geojson(records, site.config.geo, crs=crs, site_name=site.config.name),  # type: ignore[arg-type]
                      allow_nan=False).encode()
