"""Ground control points: the ``gcp.json`` format, triangulation in the model, alignment to them.

gcp.json (lengths in metres, pixels with origin top-left, pixel centres at +0.5 as COLMAP)::

    {"crs": "enu",                      # or "wgs84"
     "origin": {"lat_deg": .., "lon_deg": .., "alt_m": ..},   # required for "enu"
     "points": [{"name": "GCP01",
                 "enu_m": [e, n, u],                          # crs "enu"
                 # or "lat_deg": .., "lon_deg": .., "alt_m": ..   (crs "wgs84")
                 "observations": [{"image": "day1/IMG_0001.jpg", "px": [u, v]}, ...]}, ...]}

Image names are the photos' paths relative to PHOTOS_DIR. A point needs observations in at
least 2 registered photos to be triangulated, and the alignment at least 3 such points.
The control points are used in a similarity fit after bundle adjustment; pycolmap 4.2 has no
public cost for 2-D observations of fixed 3-D points outside its own tracks, so they are not
terms of the bundle adjustment itself.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from sitelens.errors import FormatError, InputError
from sitelens.jsonio import read_json
from sitelens.reconstruct.georegister import (EnuOrigin, GeoRegistration, align_similarity, none_registration,
                                              origin_from_fixes)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ControlPoint:
    """name; world_enu_m: (3,) ENU metres; observations: ((image name, (u, v) px), ...)."""

    name: str
    world_enu_m: np.ndarray
    observations: tuple[tuple[str, tuple[float, float]], ...]


@dataclass(frozen=True)
class GcpSet:
    path: Path
    origin: EnuOrigin
    points: tuple[ControlPoint, ...]


def _num(v, where: str) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
        raise FormatError(f"{where}: expected a number, got {v!r}")
    return float(v)


def load_gcp(path: Path) -> GcpSet:
    """Parse and check gcp.json; FormatError/InputError name the file and the field."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such control-point file")
    doc = read_json(path, "the control-point file")
    if not isinstance(doc, dict):
        raise FormatError(f"{path}: expected an object with 'crs' and 'points'")
    unknown = set(doc) - {"crs", "origin", "points"}
    if unknown:
        raise FormatError(f"{path}: unknown keys {sorted(unknown)}")
    crs = doc.get("crs")
    if crs not in ("enu", "wgs84"):
        raise FormatError(f"{path}: 'crs' must be 'enu' or 'wgs84', got {crs!r}")
    pts = doc.get("points")
    if not isinstance(pts, list) or not pts:
        raise FormatError(f"{path}: 'points' must be a non-empty list")
    raw = []
    for k, p in enumerate(pts):
        where = f"{path}: points[{k}]"
        if not isinstance(p, dict) or not isinstance(p.get("name"), str):
            raise FormatError(f"{where}: each point needs a 'name' string")
        where = f"{path}: point {p['name']!r}"
        if crs == "enu":
            xyz = p.get("enu_m")
            if not isinstance(xyz, list) or len(xyz) != 3:
                raise FormatError(f"{where}: 'enu_m' must be [e, n, u] in metres")
            world = [_num(v, f"{where} enu_m") for v in xyz]
        else:
            world = [_num(p.get(key), f"{where} {key}") for key in ("lat_deg", "lon_deg", "alt_m")]
        obs = p.get("observations")
        if not isinstance(obs, list):
            raise FormatError(f"{where}: 'observations' must be a list")
        o = []
        for j, ob in enumerate(obs):
            if not isinstance(ob, dict) or not isinstance(ob.get("image"), str) or not (
                    isinstance(ob.get("px"), list) and len(ob["px"]) == 2):
                raise FormatError(f"{where} observations[{j}]: needs 'image' (string) and 'px' ([u, v])")
            o.append((ob["image"], (_num(ob["px"][0], f"{where} px"), _num(ob["px"][1], f"{where} px"))))
        raw.append((p["name"], world, tuple(o)))
    names = [r[0] for r in raw]
    if len(set(names)) != len(names):
        raise FormatError(f"{path}: control point names repeat")
    if crs == "enu":
        og = doc.get("origin")
        if not isinstance(og, dict):
            raise FormatError(f"{path}: crs 'enu' needs 'origin' {{lat_deg, lon_deg, alt_m}}")
        origin = EnuOrigin(*(_num(og.get(k), f"{path}: origin {k}") for k in ("lat_deg", "lon_deg", "alt_m")))
        points = tuple(ControlPoint(n, np.array(w), o) for n, w, o in raw)
    else:
        lla = np.array([w for _, w, _ in raw])
        origin = origin_from_fixes(lla)
        enu = origin.to_enu(lla)
        points = tuple(ControlPoint(n, enu[i], o) for i, (n, _, o) in enumerate(raw))
    return GcpSet(path, origin, points)


def check_images(gcp: GcpSet, known_images: set[str]) -> None:
    """InputError when a control point names a photo that is not in the set."""
    for p in gcp.points:
        for name, _ in p.observations:
            if name not in known_images:
                raise InputError(f"{gcp.path}: point {p.name!r} names photo {name!r}, which is not among the photos")


def triangulate(rec: pycolmap.Reconstruction, point: ControlPoint, max_angle_error_deg: float = 1.0
                ) -> np.ndarray | None:
    """(3,) model-frame position of a control point from its observations in registered images."""
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    obs = [(by_name[n], uv) for n, uv in point.observations if n in by_name]
    if len(obs) < 2:
        return None
    opts = pycolmap.EstimateTriangulationOptions()
    opts.ransac.max_error = np.radians(max_angle_error_deg)
    r = pycolmap.estimate_triangulation(np.array([uv for _, uv in obs], float),
                                        [im.cam_from_world() for im, _ in obs],
                                        [rec.cameras[im.camera_id] for im, _ in obs], opts)
    return None if r is None else np.asarray(r["xyz"], float)


def register_to_gcp(rec: pycolmap.Reconstruction, gcp: GcpSet, *, threshold_m: float = 0.5,
                    known_images: set[str] | None = None) -> GeoRegistration:
    """Similarity enu_from_model from triangulated control points to their surveyed positions."""
    if known_images is not None:
        check_images(gcp, known_images)
    model, world, names, skipped = [], [], [], []
    for p in gcp.points:
        x = triangulate(rec, p)
        if x is None:
            skipped.append(p.name)
            continue
        model.append(x)
        world.append(p.world_enu_m)
        names.append(p.name)
    if skipped:
        logger.warning("%s: %d control points not seen in 2 registered photos: %s", gcp.path, len(skipped),
                       ", ".join(skipped))
    if len(names) < 3:
        return none_registration(f"{gcp.path}: only {len(names)} control points could be triangulated (need 3)")
    a = align_similarity(np.array(model), np.array(world), threshold_m=threshold_m)
    if a.inliers.sum() < 3:
        return none_registration(f"{gcp.path}: control points disagree (only {int(a.inliers.sum())} within "
                                 f"{threshold_m} m of one similarity)")
    res = {n: float(r) for n, r in zip(names, a.residuals_m)}
    return GeoRegistration("gcp", gcp.origin, a, res, tuple(n for n, i in zip(names, a.inliers) if not i),
                           reason=None)
