"""Ground control points: the ``gcp.json`` format, triangulation in the model, alignment to them.

gcp.json (lengths in metres, pixels with origin top-left, pixel centres at +0.5 as COLMAP)::

    {"crs": "enu",                      # or "wgs84", or a survey CRS PROJ knows ("EPSG:3006", …)
     "origin": {"lat_deg": .., "lon_deg": .., "alt_m": ..},   # required for "enu"
     "points": [{"name": "GCP01",
                 "enu_m": [e, n, u],                          # crs "enu"
                 # or "lat_deg": .., "lon_deg": .., "alt_m": ..   (crs "wgs84")
                 # or "xyz": [x, y, z]   (a survey CRS: easting, northing, height in its units)
                 "observations": [{"image": "day1/IMG_0001.jpg", "px": [u, v]}, ...],
                 "check": false, "description": ".."}, ...]}  # both optional; check: true = check point

OpenDroneMap's ``gcp_list.txt`` (``sitelens.io.gcp_list``) is read as well, so a survey
prepared for ODM or WebODM's GCP editor needs no conversion. Survey coordinates become WGS84
through PROJ (horizontal) with the height taken as given, in metres (US feet and others
converted by the CRS's units): the model's heights are then in the survey's vertical datum.
The model's points.las is then written back in that survey CRS when it is a projected one.

A point with ``"check": true`` is a *check point*, as surveyors use them: it takes no part in the
alignment or the bundle adjustment, and its residual (triangulated in the final model vs
surveyed) is reported apart (``georegistration.check_points``): an independent accuracy figure.

Image names are the photos' paths relative to PHOTOS_DIR. A point needs observations in at
least 2 registered photos to be triangulated, and the alignment at least 3 such points.

How the control points are used (``register_to_gcp`` then ``adjust_to_gcps``):

1. Each point is triangulated in the SfM model from its observations, and a robust similarity
   model → ENU is fitted to the surveyed positions (the inlier points).
2. With the model transformed into ENU by that similarity, every inlier control point becomes
   a *constant* 3-D point of the reconstruction at its surveyed ENU position
   (``Reconstruction.add_point3D``), observed by extra 2-D points appended to the images that
   see it. An observation whose reprojection error (surveyed point projected into the aligned
   camera) exceeds ``max_reproj_px`` beyond what the point's own residual after the similarity
   spans at its depth (``observation_limit_px``) is a mis-click or a wrong photo: it is left
   out, counted and listed. A full bundle adjustment then runs (``pycolmap.BundleAdjustmentConfig`` with all
   registered images, the control points in ``add_constant_point``, gauge
   ``BundleAdjustmentGauge.UNSPECIFIED`` since the constant points fix position, rotation and
   scale; ``create_default_bundle_adjuster(...).solve()``): tie points and poses are variable,
   intrinsics as the mapper held them (focal constant when EXIF gave it, principal point
   constant, distortion refined); soft-L1 loss of scale 1 px on every observation. The model
   may so bend onto the survey where a similarity cannot.
3. The control points and the appended 2-D points are removed again, so each image keeps
   exactly its database keypoints as points2D (``add-photos`` continues from the database).
   If the adjustment fails or raises the median control-point residual, the similarity-only
   model is kept and the report says why.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from sitelens.errors import FormatError, InputError
from sitelens.jsonio import finite_float, read_json, shown
from sitelens.reconstruct import sfm
from sitelens.reconstruct.georegister import (EnuOrigin, GeoRegistration, align_similarity, cameras_tops_model,
                                              none_registration, origin_from_fixes, upside_down_photos)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ControlPoint:
    """name; world_enu_m: (3,) ENU metres; observations: ((image name, (u, v) px), ...);
    check: a check point (reported, never fitted)."""

    name: str
    world_enu_m: np.ndarray
    observations: tuple[tuple[str, tuple[float, float]], ...]
    check: bool = False


@dataclass(frozen=True)
class GcpSet:
    """path: the file read; origin: the ENU frame of ``world_enu_m``; crs: the coordinates'
    system as the file gave it ("enu", "wgs84", or a survey CRS's name)."""

    path: Path
    origin: EnuOrigin
    points: tuple[ControlPoint, ...]
    crs: str = "enu"
    odm: bool = False         # read from ODM's gcp_list.txt: photos named by file name, unknown ones skipped
    survey_srs: str | None = None   # the survey CRS as given (EPSG code, PROJ string), None for enu/wgs84
    skipped_photos: tuple[str, ...] = ()   # photos an ODM list names that the folder does not hold

    @property
    def control(self) -> tuple[ControlPoint, ...]:
        """The points used for the alignment and the bundle adjustment."""
        return tuple(p for p in self.points if not p.check)

    @property
    def checks(self) -> tuple[ControlPoint, ...]:
        return tuple(p for p in self.points if p.check)


def _num(v, where: str) -> float:
    f = finite_float(v)                 # None too for a JSON integer beyond any float (10**400)
    if f is None:
        raise FormatError(f"{where}: expected a number, got {shown(v)}")
    return f


def _lat_lon(lat: float, lon: float, where: str) -> None:
    if abs(lat) > 90:
        raise FormatError(f"{where} lat_deg: must lie in [-90, 90] degrees, got {lat}")
    if abs(lon) > 180:
        raise FormatError(f"{where} lon_deg: must lie in [-180, 180] degrees, got {lon}")


def lla_from_crs(crs, xyz: np.ndarray, where: str, names: list[str] | None = None,
                 margin_deg: float = 2.0) -> np.ndarray:
    """(N, 3) x, y, z in a pyproj CRS → (N, 3) latitude°, longitude°, height m.

    x, y: easting, northing (longitude, latitude for a geographic CRS; ECEF x, y, z for a
    geocentric one, whose height is then ellipsoidal). z: the height in the CRS's vertical unit
    (a compound CRS), else its horizontal linear unit, else metres; its datum is kept as given.
    FormatError naming ``where`` (and the points, given ``names``) for a CRS that is none of
    these, or points more than ``margin_deg`` outside the CRS's area of use (x and y swapped,
    or coordinates of another system).
    """
    from pyproj import Transformer

    from sitelens.geo.earth import horizontal_crs, vertical_unit_m

    xyz = np.asarray(xyz, float)
    if crs.is_geocentric:
        lon, lat, h = Transformer.from_crs(crs, "EPSG:4979", always_xy=True).transform(*xyz.T)
    else:
        horiz = horizontal_crs(crs)
        if not (horiz.is_projected or horiz.is_geographic):
            raise FormatError(f"{where}: coordinate system {crs.name!r} is neither projected nor geographic")
        lon, lat = Transformer.from_crs(horiz, "EPSG:4326", always_xy=True).transform(xyz[:, 0], xyz[:, 1])
        h = xyz[:, 2] * vertical_unit_m(crs)
    out = np.column_stack([lat, lon, h]).astype(float)
    bad = ~np.isfinite(out).all(axis=1) | (np.abs(out[:, 0]) > 90)
    area = crs.area_of_use
    if area is not None:
        m = margin_deg
        inside_lon = ((out[:, 1] >= area.west - m) & (out[:, 1] <= area.east + m)) if area.west <= area.east else (
            (out[:, 1] >= area.west - m) | (out[:, 1] <= area.east + m))         # an area across the antimeridian
        bad |= ~inside_lon | (out[:, 0] < area.south - m) | (out[:, 0] > area.north + m)
    if bad.any():
        which = [n for n, b in zip(names or [], bad) if b]
        raise FormatError(f"{where}: {int(bad.sum())} control point{'s' if bad.sum() > 1 else ''}"
                          + (f" ({', '.join(which[:5])}{' …' if len(which) > 5 else ''})" if which else "")
                          + f" fall outside the area of {crs.name!r} (x and y swapped, or another coordinate system?)")
    return out


def _unique_names(path: Path, names: list[str]) -> None:
    from collections import Counter

    twice = sorted(n for n, k in Counter(names).items() if k > 1)
    if twice:
        raise FormatError(f"{path}: control point names repeat: {', '.join(twice[:5])}")


def _one_per_photo(path: Path, raw: list) -> list:
    """raw (name, world, observations, check) rows with each point observed once per photo: a
    repeated observation (a line given twice) is dropped with a warning; two different pixels
    for one point in one photo are a FormatError naming both."""
    out = []
    for name, world, obs, check in raw:
        first: dict[str, tuple[float, float]] = {}
        for img, uv in obs:
            if img not in first:
                first[img] = uv
            elif max(abs(uv[0] - first[img][0]), abs(uv[1] - first[img][1])) > 0.5:
                raise FormatError(f"{path}: control point {name} is observed twice in {img}, at "
                                  f"{first[img][0]:g}, {first[img][1]:g} and {uv[0]:g}, {uv[1]:g} px: keep one")
            else:
                logger.warning("%s: control point %s is given twice in %s; counted once", path, name, img)
        out.append((name, world, tuple(first.items()), check))
    return out


def _gcp_set(path: Path, crs_name: str, raw: list, lla: np.ndarray) -> GcpSet:
    """GcpSet of raw (name, _, observations, check) rows whose positions are ``lla`` (N, 3)."""
    _unique_names(path, [r[0] for r in raw])
    raw = _one_per_photo(path, raw)
    origin = origin_from_fixes(lla)
    enu = origin.to_enu(lla)
    return GcpSet(path, origin, tuple(ControlPoint(n, enu[i], o, c) for i, (n, _, o, c) in enumerate(raw)), crs_name)


def load_gcp_list(path: Path) -> GcpSet:
    """OpenDroneMap's gcp_list.txt (``sitelens.io.gcp_list``) as a GcpSet (no check points:
    ODM's format has none)."""
    from sitelens.io.gcp_list import read_gcp_list

    crs, pts = read_gcp_list(path)
    lla = lla_from_crs(crs, np.array([p.xyz for p in pts]), str(path), [p.name for p in pts])
    g = _gcp_set(Path(path), crs.name, [(p.name, None, p.observations, False) for p in pts], lla)
    return dataclasses.replace(g, odm=True, survey_srs=crs.srs)


def with_folder_spelling(gcp: GcpSet, files: list[str]) -> GcpSet:
    """Observations' photo names spelt as the folder spells them where they differ only in
    Unicode normalisation ("é" as one code point or as e + accent: macOS writes the second, most
    editors the first; they print alike)."""
    import unicodedata

    known = set(files)
    by_nfc: dict[str, list[str]] = {}
    for f in files:
        by_nfc.setdefault(unicodedata.normalize("NFC", f), []).append(f)

    def spelt(name: str) -> str:
        same = by_nfc.get(unicodedata.normalize("NFC", name), [])
        return same[0] if name not in known and len(same) == 1 else name
    pts = tuple(dataclasses.replace(p, observations=tuple((spelt(n), uv) for n, uv in p.observations))
                for p in gcp.points)
    return dataclasses.replace(gcp, points=pts)


def resolve_photos(gcp: GcpSet, files: list[str], unreadable: dict[str, str] | None = None) -> GcpSet:
    """The control points' photo names → the folder's files (paths relative to PHOTOS_DIR): the
    same name, else the one file of that name in a subfolder. Observations of photos the folder
    does not hold are dropped with a warning and listed in ``skipped_photos``, as ODM and OpenSfM
    do: one survey file serves a whole project, each day's photos a part of it (gcp.json and
    ODM's gcp_list.txt alike). InputError for a name that is a photo of the folder that cannot be
    read (unreadable: relative path → why), found the same way, and for a file name that several
    subfolders hold (which one is meant cannot be told)."""
    def by_base(names) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for f in names:
            out.setdefault(f.rsplit("/", 1)[-1], []).append(f)
        return out
    unreadable = unreadable or {}
    readable, broken = by_base(files), by_base(unreadable)
    known, dropped, pts = set(files), [], []
    for p in gcp.points:
        obs = []
        for name, uv in p.observations:
            same_name = readable.get(name, [])
            if name in known or len(same_name) == 1:
                obs.append((name if name in known else same_name[0], uv))
                continue
            if len(same_name) > 1:
                raise InputError(f"{gcp.path}: point {p.name!r} names photo {name!r}, which the folder holds "
                                 f"{len(same_name)} times ({', '.join(sorted(same_name)[:3])}): give its path")
            bad = name if name in unreadable else (broken[name][0] if len(broken.get(name, [])) == 1 else None)
            if bad is not None:
                raise InputError(f"{gcp.path}: point {p.name!r} names photo {name!r}, which cannot be read "
                                 f"({unreadable[bad]})")
            dropped.append(name)
        pts.append(dataclasses.replace(p, observations=tuple(obs)))
    if dropped:
        names = sorted(set(dropped))
        logger.warning("%s: %d observations name photos not in the folder, skipped as ODM does: %s", gcp.path,
                       len(dropped), ", ".join(names[:5]) + (" …" if len(names) > 5 else ""))
    return dataclasses.replace(gcp, points=tuple(pts), skipped_photos=tuple(sorted(set(dropped))))


def check_enough_seen(gcp: GcpSet, min_points: int = 3) -> None:
    """InputError, before any SfM, when fewer than ``min_points`` control points (check points
    aside) are observed in 2 or more of the photos: the alignment could never be made (an ODM
    list of another flight, whose photos this folder does not hold, said so only at the end)."""
    seen = sum(len({n for n, _ in p.observations}) >= 2 for p in gcp.control)
    if seen >= min_points:
        return
    why = ""
    if gcp.skipped_photos:
        sk = gcp.skipped_photos
        why = (f"; its observations of {len(sk)} photos not in the folder were skipped: "
               + ", ".join(sk[:3]) + (" …" if len(sk) > 3 else ""))
    raise InputError(f"{gcp.path}: only {seen} control points are seen in 2 or more of the photos "
                     f"(need {min_points} to align the model{why})")


def load_gcp(path: Path) -> GcpSet:
    """Parse and check gcp.json, or ODM's gcp_list.txt (a ``.txt`` file); FormatError/InputError
    name the file and the field."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such control-point file")
    if path.suffix.lower() == ".txt":
        return load_gcp_list(path)
    doc = read_json(path, "the control-point file")
    if not isinstance(doc, dict):
        raise FormatError(f"{path}: expected an object with 'crs' and 'points'")
    unknown = set(doc) - {"crs", "origin", "points"}
    if unknown:
        raise FormatError(f"{path}: unknown keys {sorted(unknown)}")
    crs = doc.get("crs")
    if not isinstance(crs, str) or not crs.strip():
        raise FormatError(f"{path}: 'crs' must be 'enu', 'wgs84' or a coordinate system PROJ knows, got {crs!r}")
    survey = None
    if crs.strip().lower() in ("enu", "wgs84"):     # the keywords in any case ("WGS84", "ENU")
        crs = crs.strip().lower()
    if crs not in ("enu", "wgs84"):
        from sitelens.io.gcp_list import parse_crs

        survey = parse_crs(crs, f"{path}: crs")
    pts = doc.get("points")
    if not isinstance(pts, list) or not pts:
        raise FormatError(f"{path}: 'points' must be a non-empty list")
    raw = []
    for k, p in enumerate(pts):
        where = f"{path}: points[{k}]"
        if not isinstance(p, dict) or not isinstance(p.get("name"), str):
            raise FormatError(f"{where}: each point needs a 'name' string")
        where = f"{path}: point {p['name']!r}"
        if crs == "enu" or survey is not None:
            key = "enu_m" if survey is None else "xyz"
            xyz = p.get(key)
            if not isinstance(xyz, list) or len(xyz) != 3:
                raise FormatError(f"{where}: {key!r} must be " + ("[e, n, u] in metres" if survey is None else
                                  f"[x, y, z] in {survey.name}"))
            world = [_num(v, f"{where} {key}") for v in xyz]
        else:
            world = [_num(p.get(key), f"{where} {key}") for key in ("lat_deg", "lon_deg", "alt_m")]
            _lat_lon(world[0], world[1], where)
        obs = p.get("observations")
        if not isinstance(obs, list):
            raise FormatError(f"{where}: 'observations' must be a list")
        o = []
        for j, ob in enumerate(obs):
            if not isinstance(ob, dict) or not isinstance(ob.get("image"), str) or not (
                    isinstance(ob.get("px"), list) and len(ob["px"]) == 2):
                raise FormatError(f"{where} observations[{j}]: needs 'image' (string) and 'px' ([u, v])")
            o.append((ob["image"], (_num(ob["px"][0], f"{where} px"), _num(ob["px"][1], f"{where} px"))))
        check = p.get("check", False)
        if not isinstance(check, bool):
            raise FormatError(f"{where}: 'check' must be true or false, got {check!r}")
        unknown = set(p) - {"name", "enu_m", "xyz", "lat_deg", "lon_deg", "alt_m", "observations", "check", "description"}
        if unknown:
            raise FormatError(f"{where}: unknown keys {sorted(unknown)}")
        raw.append((p["name"], world, tuple(o), check))
    if crs == "enu":
        _unique_names(path, [r[0] for r in raw])
        raw = _one_per_photo(path, raw)
        og = doc.get("origin")
        if not isinstance(og, dict):
            raise FormatError(f"{path}: crs 'enu' needs 'origin' {{lat_deg, lon_deg, alt_m}}")
        origin = EnuOrigin(*(_num(og.get(k), f"{path}: origin {k}") for k in ("lat_deg", "lon_deg", "alt_m")))
        _lat_lon(origin.lat_deg, origin.lon_deg, f"{path}: origin")
        return GcpSet(path, origin, tuple(ControlPoint(n, np.array(w), o, c) for n, w, o, c in raw), "enu")
    world = np.array([w for _, w, _, _ in raw])
    lla = world if survey is None else lla_from_crs(survey, world, str(path), [r[0] for r in raw])
    g = _gcp_set(path, "wgs84" if survey is None else survey.name, raw, lla)
    return g if survey is None else dataclasses.replace(g, survey_srs=survey.srs)


def with_image_names(gcp: GcpSet, name_of_file: dict[str, str]) -> GcpSet:
    """The set with each observation's photo (a file name relative to the photo folder, as in
    gcp.json) renamed to what the model calls it (``sfm.PhotoScan.name_of_file``)."""
    pts = tuple(dataclasses.replace(p, observations=tuple((name_of_file.get(n, n), uv) for n, uv in p.observations))
                for p in gcp.points)
    return dataclasses.replace(gcp, points=pts)


def check_images(gcp: GcpSet, known_images: set[str], unreadable: dict[str, str] | None = None,
                 sizes: dict[str, tuple[int, int]] | None = None) -> None:
    """InputError when a control point names a photo that is not in the set (unreadable: name →
    why, for photos of the folder that could not be read) or, given the photos' sizes (name →
    (width, height) px), an observation that falls outside its photo."""
    for p in gcp.points:
        for name, (u, v) in p.observations:
            if name in (unreadable or {}):
                raise InputError(f"{gcp.path}: point {p.name!r} names photo {name!r}, which cannot be read "
                                 f"({unreadable[name]})")
            if name not in known_images:
                raise InputError(f"{gcp.path}: point {p.name!r} names photo {name!r}, which is not among the photos")
            if sizes and name in sizes and not (0 <= u <= sizes[name][0] and 0 <= v <= sizes[name][1]):
                w, h = sizes[name]
                raise InputError(f"{gcp.path}: point {p.name!r} in photo {name!r}: px [{u:g}, {v:g}] lies outside "
                                 f"the {w}×{h} photo")


def check_near_photos(gcp: GcpSet, photo_fix: dict[str, tuple[float, float]], max_km: float = 5.0) -> None:
    """InputError when a control point lies more than ``max_km`` (horizontally) from the GPS
    fixes (their median) of the photos it is observed in: a survey in another coordinate system
    than the file says, or with x and y swapped. photo_fix: photo name (as the file names them)
    → (lat°, lon°). Points seen in no photo with GPS are not judged (a corridor survey may
    reach far beyond today's photos)."""
    far, dist = [], []
    for p in gcp.points:
        ll = [photo_fix[n] for n, _ in p.observations if n in photo_fix]
        if not ll:
            continue
        lat, lon = np.median(np.asarray(ll, float), axis=0)
        e = gcp.origin.to_enu([[lat, lon, gcp.origin.alt_m]])[0]
        d = float(np.linalg.norm(p.world_enu_m[:2] - e[:2])) / 1000.0
        if d > max_km:
            far.append(p.name)
            dist.append(d)
    if far:
        raise InputError(f"{gcp.path}: control point{'s' if len(far) > 1 else ''} {', '.join(far[:5])}"
                         f"{' …' if len(far) > 5 else ''} lie {np.median(dist):.0f} km from the GPS of the photos "
                         f"they are seen in (crs {gcp.crs!r}: x and y swapped, or another coordinate system?)")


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


def upside_down(rec: pycolmap.Reconstruction, enu_from_model_rotation: np.ndarray,
                orientations: dict[str, int] | None = None) -> bool:
    """Whether a rotation into ENU (z up) turns the model over: most of its photos would have
    their tops towards the ground (``georegister.upside_down_photos``; nadir and zenith photos,
    a drone survey or a soffit inspection, are not judged). A mirrored survey whose points lie
    at one height (east and north swapped) can fit a similarity only by flipping the model over.
    orientations: image name → EXIF Orientation (1 if absent), for which way each photo's top is."""
    T = np.eye(4)
    T[:3, :3] = enu_from_model_rotation
    ids = sorted(rec.reg_image_ids())
    return upside_down_photos(T, [rec.images[i].cam_from_world().rotation.matrix() for i in ids],
                              [(orientations or {}).get(rec.images[i].name, 1) for i in ids], min_photos=1) is not None


#: control points whose spread across their line is under this share of their spread along it
#: lie on one line (the turn about it is left to the photos' up direction)
GCP_LINE_RATIO = 0.01
#: the length of the mean of the photos' top directions (unit vectors) for them to give an up
TOPS_AGREE = 0.8


def register_to_gcp(rec: pycolmap.Reconstruction, gcp: GcpSet, *, threshold_m: float = 0.5,
                    known_images: set[str] | None = None, orientations: dict[str, int] | None = None
                    ) -> GeoRegistration:
    """Similarity enu_from_model from triangulated control points to their surveyed positions;
    orientations: image name → EXIF Orientation, for which way each photo's top is (``upside_down``)."""
    if known_images is not None:
        check_images(gcp, known_images)
    model, world, names, unseen, failed = [], [], [], [], []
    reg = {rec.images[i].name for i in rec.reg_image_ids()}
    for p in gcp.control:
        x = triangulate(rec, p)
        if x is None:
            (unseen if sum(n in reg for n, _ in p.observations) < 2 else failed).append(p.name)
            continue
        model.append(x)
        world.append(p.world_enu_m)
        names.append(p.name)
    if unseen:
        logger.warning("%s: %d control points not seen in 2 registered photos: %s", gcp.path, len(unseen),
                       ", ".join(unseen))
    if failed:
        logger.warning("%s: %d control points whose observations do not meet in one point (rays more than "
                       "1° apart): %s", gcp.path, len(failed), ", ".join(failed))
    seen = {p.name: sum(m in reg for m, _ in p.observations) for p in gcp.control}
    not_used = {n: f"seen in {seen[n]} registered photo{'' if seen[n] == 1 else 's'} (needs 2)" for n in unseen}
    not_used |= {n: "its observations do not meet in one point (rays more than 1° apart)" for n in failed}
    if len(names) < 3:
        return none_registration(f"{gcp.path}: only {len(names)} control points could be triangulated (need 3"
                                 + (f"; {len(gcp.checks)} more are check points, never fitted" if gcp.checks else "")
                                 + ")", not_used)
    w = np.array(world)
    spread = float(np.linalg.norm(w - w.mean(0), axis=1).max())
    if spread < 0.01:
        return none_registration(f"{gcp.path}: the control points' surveyed positions coincide (spread "
                                 f"{spread:.3f} m): they fix no scale or orientation", not_used)
    # points on one line leave the turn about it free: with all points on a kerb the free fit
    # turned the model 66° (centres 20 m off). Where the photos' tops all point one way (photos
    # held upright) that way levels the model about the line, as GPS along a straight street is
    # levelled; nadir photos' tops lie in the horizontal (and cancel in lanes flown both ways),
    # so they give no up, and points merely along a corridor fix the turn well enough themselves
    ids = sorted(rec.reg_image_ids())
    turns = [(orientations or {}).get(rec.images[i].name, 1) for i in ids]
    rots = [rec.images[i].cam_from_world().rotation.matrix() for i in ids]
    tops = cameras_tops_model(rots, turns).sum(0)
    sv = np.linalg.svd(w - w.mean(0), compute_uv=False)
    on_a_line = bool(sv[0] > 0 and sv[1] / sv[0] < GCP_LINE_RATIO)
    agree = float(np.linalg.norm(tops)) / len(ids) if ids else 0.0
    up = tops / np.linalg.norm(tops) if on_a_line and agree >= TOPS_AGREE else None
    a = align_similarity(np.array(model), w, threshold_m=threshold_m, up_model=up, points="control points")
    if on_a_line and up is not None:
        logger.warning("%s: the %d control points lie on one line: the turn of the model about it is taken "
                       "from the photos' up direction (photos held upright); survey one point off the line "
                       "to fix it", gcp.path, len(names))
    elif on_a_line:
        logger.warning("%s: the %d control points lie on one line and the photos' tops point no common way "
                       "(nadir photos?): the turn of the model about the line is barely fixed; survey one "
                       "point off the line", gcp.path, len(names))
    if not (np.isfinite(a.scale) and a.scale > 0):
        return none_registration(f"{gcp.path}: no similarity fits the control points (scale {a.scale})", not_used)
    if a.inliers.sum() < 3 or a.inliers.sum() < 0.5 * len(names):
        return none_registration(f"{gcp.path}: control points disagree (only {int(a.inliers.sum())} of "
                                 f"{len(names)} within {threshold_m} m of one similarity: a wrong CRS, swapped "
                                 "axes or mislabelled points?)", not_used)
    if upside_down(rec, a.enu_from_model[:3, :3] / a.scale, orientations):
        return none_registration(f"{gcp.path}: the control points that agree ({int(a.inliers.sum())} of "
                                 f"{len(names)}) would turn the model upside down (the photos looking up, "
                                 "their tops to the ground): swapped axes or a mirrored survey?", not_used)
    res = {n: float(r) for n, r in zip(names, a.residuals_m)}
    not_used |= {n: f"{r:.2f} m off the similarity that the others agree on (threshold {threshold_m} m)"
                 for n, r, i in zip(names, a.residuals_m, a.inliers) if not i}
    return GeoRegistration("gcp", gcp.origin, a, res, tuple(n for n, i in zip(names, a.inliers) if not i),
                           reason=None, not_used=not_used)


@dataclass(frozen=True)
class GcpObservation:
    """One control-point observation: point and image names, (u, v) px as in gcp.json, and the
    reprojection error (px) of the surveyed ENU position in the similarity-aligned camera
    (inf: the point lies behind the camera)."""

    point: str
    image: str
    uv_px: tuple[float, float]
    error_px: float

    def to_dict(self) -> dict:
        return {"point": self.point, "image": self.image, "px": list(self.uv_px),
                "error_px": (round(self.error_px, 2) if np.isfinite(self.error_px) else None)}


@dataclass(frozen=True)
class GcpAdjustment:
    """Outcome of the control-point bundle adjustment (lengths ENU metres, image errors px).

    reconstruction: the adjusted copy of the model with the control points removed again (None
    when not used); used: it replaces the similarity-only model; reason: why not (None when
    used); residual_{before,after}_m: control point → |re-triangulated − surveyed| (m) after
    the similarity only / after the adjustment, both from the kept observations;
    reproj_{before,after}_px: control point → mean reprojection error (px) of the surveyed
    position in its kept observations; n_observations: control point → kept observations;
    rejected: observations left out (error > max_reproj_px, or behind the camera);
    tie_reproj_{before,after}_px: mean reprojection error of the tie points (px; after is None
    when the adjustment did not run); ba_report: Ceres' one-line report; seconds: wall time;
    left_out: control point → why it is not in the adjustment (seen in one photo only, or in
    none within max_reproj_px); its similarity residual stays in the georegistration's
    ``per_item_residual_similarity_m``.
    """

    reconstruction: pycolmap.Reconstruction | None
    used: bool
    reason: str | None
    residual_before_m: dict[str, float]
    residual_after_m: dict[str, float]
    reproj_before_px: dict[str, float]
    reproj_after_px: dict[str, float]
    n_observations: dict[str, int]
    rejected: tuple[GcpObservation, ...]
    max_reproj_px: float
    tie_reproj_before_px: float
    tie_reproj_after_px: float | None
    ba_report: str = ""
    seconds: float = 0.0
    left_out: dict[str, str] = field(default_factory=dict)

    @property
    def residual_median_before_m(self) -> float:
        return _median(self.residual_before_m)

    @property
    def residual_median_after_m(self) -> float:
        return _median(self.residual_after_m)

    def to_dict(self) -> dict:
        """The ``gcp_ba`` entry of georef.json / report.json georegistration."""
        per = {n: {"residual_before_m": _or_none(self.residual_before_m.get(n)),
                   "residual_after_m": _or_none(self.residual_after_m.get(n)),
                   "reproj_before_px": _or_none(self.reproj_before_px.get(n)),
                   "reproj_after_px": _or_none(self.reproj_after_px.get(n)),
                   "observations": k} for n, k in self.n_observations.items()}
        return {"used": self.used, "reason": self.reason,
                "residual_median_before_m": _or_none(self.residual_median_before_m),
                "residual_median_after_m": _or_none(self.residual_median_after_m),
                "observations_used": int(sum(self.n_observations.values())),
                "observations_rejected": len(self.rejected), "max_reproj_px": self.max_reproj_px,
                "rejected": [o.to_dict() for o in self.rejected],
                "tie_reproj_before_px": _or_none(self.tie_reproj_before_px),
                "tie_reproj_after_px": _or_none(self.tie_reproj_after_px),
                "per_point": per, "left_out": dict(self.left_out), "ba_report": self.ba_report,
                "seconds": round(self.seconds, 3)}


def _median(d: dict[str, float]) -> float:
    return float(np.median(list(d.values()))) if d else float("nan")


def _or_none(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def inlier_points(gcp: GcpSet, geo: GeoRegistration) -> list[ControlPoint]:
    """The control points the similarity fit kept (triangulated and within its threshold)."""
    return [p for p in gcp.control if p.name in geo.per_item_residual_m and p.name not in geo.outliers]


def check_point_residuals(rec: pycolmap.Reconstruction, gcp: GcpSet) -> dict:
    """Check points triangulated in rec (already in ENU metres) against their surveyed positions.

    Returns {"residual_m": {name: m}, "median_m", "rmse_m", "not_triangulated": [names]}; the
    residuals are independent of the fit, since check points take no part in it.
    """
    res = _residuals_m(rec, list(gcp.checks))
    missing = [p.name for p in gcp.checks if p.name not in res]
    v = np.array(list(res.values()))
    return {"residual_m": res, "median_m": float(np.median(v)) if len(v) else None,
            "rmse_m": float(np.sqrt((v**2).mean())) if len(v) else None, "not_triangulated": missing}


def _reproj_px(image: pycolmap.Image, xyz: np.ndarray, uv: tuple[float, float]) -> float:
    q = image.project_point(np.asarray(xyz, float))
    return float("inf") if q is None else float(np.linalg.norm(np.asarray(q) - uv))


def observation_limit_px(image: pycolmap.Image, xyz: np.ndarray, max_reproj_px: float, residual_m: float) -> float:
    """How far (px) the surveyed point ``xyz`` (ENU, the model aligned) may reproject from a
    click in ``image`` and the click still be taken: ``max_reproj_px`` for the click itself, plus
    what the point's own residual after the similarity (``residual_m``, the model's bend there,
    which the adjustment is to take out) spans at its depth in that photo (focal px × residual
    / depth). A fixed 10 px turned away every click of a point 0.2 m off the similarity in a
    5472 px drone photo from 60 m (12 px), so the adjustment never ran where the model bent."""
    z = float((image.cam_from_world() * np.asarray(xyz, float))[2])
    if not z > 0:
        return max_reproj_px
    return max_reproj_px + float(image.camera.mean_focal_length()) * max(residual_m, 0.0) / z


def select_observations(rec: pycolmap.Reconstruction, point: ControlPoint, max_reproj_px: float,
                        residual_m: float = 0.0) -> tuple[ControlPoint, list[GcpObservation]]:
    """Split a point's observations in registered images of rec (already in ENU) by the
    reprojection error of its surveyed position (``observation_limit_px``; residual_m: the
    point's residual after the similarity, m): (point with the kept ones, rejected ones).
    A photo named twice keeps its observation with the smaller error."""
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    best: dict[str, tuple[float, tuple[float, float]]] = {}
    rejected = []
    for name, uv in point.observations:
        if name not in by_name:
            continue
        e = _reproj_px(by_name[name], point.world_enu_m, uv)
        if not e <= observation_limit_px(by_name[name], point.world_enu_m, max_reproj_px, residual_m):
            rejected.append(GcpObservation(point.name, name, uv, e))
        elif name not in best or e < best[name][0]:
            best[name] = (e, uv)
    kept = tuple((n, best[n][1]) for n in dict.fromkeys(n for n, _ in point.observations) if n in best)
    return ControlPoint(point.name, point.world_enu_m, kept), rejected


def _mean_reproj_px(rec: pycolmap.Reconstruction, point: ControlPoint) -> float:
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    return float(np.mean([_reproj_px(by_name[n], point.world_enu_m, uv) for n, uv in point.observations]))


def _residuals_m(rec: pycolmap.Reconstruction, points: list[ControlPoint]) -> dict[str, float]:
    """Control point → |triangulated in rec − surveyed| (m; rec in ENU); untriangulable ones left out."""
    out = {}
    for p in points:
        x = triangulate(rec, p)
        if x is not None:
            out[p.name] = float(np.linalg.norm(x - p.world_enu_m))
    return out


def _tie_reproj_px(rec: pycolmap.Reconstruction) -> float:
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def _add_control_points(rec: pycolmap.Reconstruction, points: list[ControlPoint]) -> list[int]:
    """Add each point as a 3-D point at its surveyed ENU position, observed by 2-D points appended
    to the images that see it; returns the new point3D ids."""
    by_name = {rec.images[i].name: i for i in rec.reg_image_ids()}
    ids = []
    for p in points:
        track = pycolmap.Track()
        for name, uv in p.observations:
            iid = by_name[name]
            pts = rec.images[iid].points2D
            pts.append(pycolmap.Point2D(np.asarray(uv, float)))
            track.add_element(iid, len(pts) - 1)
        ids.append(rec.add_point3D(np.asarray(p.world_enu_m, float), track))
    return ids


def _remove_control_points(rec: pycolmap.Reconstruction, point_ids: list[int], n_points2d: dict[int, int]) -> None:
    """Delete the control points and truncate each image's points2D to its original count."""
    for pid in point_ids:
        rec.delete_point3D(pid)
    for iid, n in n_points2d.items():
        pts = rec.images[iid].points2D
        del pts[n:]
        if rec.images[iid].num_points2D() != n:
            raise RuntimeError(f"image {rec.images[iid].name}: points2D could not be restored to {n}")


def bundle_adjust(rec: pycolmap.Reconstruction, constant_point_ids: list[int], *, refine_focal: bool
                  ) -> pycolmap.BundleAdjustmentSummary:
    """Full bundle adjustment of rec in place: every registered image, its tie points variable,
    the given points constant (they fix the gauge), intrinsics as the mapper holds them."""
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        cfg.add_image(iid)
    for pid in constant_point_ids:
        cfg.add_constant_point(pid)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.UNSPECIFIED)
    return pycolmap.create_default_bundle_adjuster(sfm.ba_options(refine_focal), cfg, rec).solve()


def adjust_to_gcps(rec: pycolmap.Reconstruction, gcp: GcpSet, geo: GeoRegistration, *, refine_focal: bool,
                   max_reproj_px: float = 10.0, min_points: int = 3) -> GcpAdjustment:
    """Bundle-adjust a copy of rec (already transformed into ENU by geo's similarity) with the
    inlier control points as constant 3-D points (see the module docstring); rec is not changed.

    max_reproj_px: observations whose surveyed point reprojects farther than this (px) in the
    aligned camera, beyond what the point's residual after the similarity spans there
    (``observation_limit_px``), are left out and listed. The copy is used (``used``) only when the solver
    gives a usable solution, the median control-point residual does not rise (by more than
    1 % + 1 mm, which a converged model may show from rounding alone) and the tie
    points' mean reprojection error stays within max(2 ×, +1 px) of before; otherwise
    ``reason`` says why and ``reconstruction`` is None.
    """
    t0 = time.perf_counter()
    if geo.method != "gcp" or geo.alignment is None:
        raise InputError(f"{gcp.path}: the model is not aligned to the control points (method {geo.method!r})")
    points, rejected, left_out = [], [], {}
    for p in inlier_points(gcp, geo):
        kept, rej = select_observations(rec, p, max_reproj_px, geo.per_item_residual_m.get(p.name, 0.0))
        rejected += rej
        if len(kept.observations) >= 2:
            points.append(kept)
        elif kept.observations:      # COLMAP's bundle adjustment takes no point seen once, constant or not
            left_out[kept.name] = "seen in one photo only (the bundle adjustment takes no point seen once)"
        else:
            left_out[kept.name] = (f"no observation within {max_reproj_px:.0f} px (beyond its similarity residual) "
                                   "after the similarity")
    if left_out:
        logger.info("%s: control points not in the bundle adjustment: %s", gcp.path,
                    "; ".join(f"{n}: {why}" for n, why in left_out.items()))
    if rejected:
        logger.warning("%s: %d control-point observations reproject > %.0f px (beyond their point's similarity "
                       "residual) after the similarity, left out: %s",
                       gcp.path, len(rejected), max_reproj_px,
                       ", ".join(f"{o.point}@{o.image} {o.error_px:.0f} px" for o in rejected))
    work = pycolmap.Reconstruction(rec)
    tie_before = _tie_reproj_px(work)
    before = _residuals_m(rec, points)
    result = dict(residual_before_m=before, reproj_before_px={p.name: _mean_reproj_px(rec, p) for p in points},
                  n_observations={p.name: len(p.observations) for p in points}, rejected=tuple(rejected),
                  max_reproj_px=max_reproj_px, tie_reproj_before_px=tie_before, left_out=left_out)
    n_seen = len(points)
    if n_seen < min_points:
        return _not_used(f"only {n_seen} control points keep 2 observations within {max_reproj_px} px (beyond "
                         "their similarity residual) "
                         f"(need {min_points})", result, t0)
    n_points2d = {i: work.images[i].num_points2D() for i in work.reg_image_ids()}
    try:
        ids = _add_control_points(work, points)
        summary = bundle_adjust(work, ids, refine_focal=refine_focal)
        reproj_after = {p.name: _mean_reproj_px(work, p) for p in points}
        _remove_control_points(work, ids, n_points2d)
    except (RuntimeError, ValueError) as e:   # pycolmap's failed checks
        return _not_used(f"bundle adjustment failed: {e}", result, t0)
    after = _residuals_m(work, points)
    tie_after = _tie_reproj_px(work)
    result |= dict(residual_after_m=after, reproj_after_px=reproj_after, tie_reproj_after_px=tie_after,
                   ba_report=summary.brief_report().strip())
    reason = _worse(summary, before, after, tie_before, tie_after)
    if reason is not None:
        return _not_used(reason, result, t0)
    return GcpAdjustment(reconstruction=work, used=True, reason=None, seconds=time.perf_counter() - t0, **result)


def _worse(summary: pycolmap.BundleAdjustmentSummary, before: dict[str, float], after: dict[str, float],
           tie_before: float, tie_after: float) -> str | None:
    """Why the adjusted model must not replace the similarity-only one (None: it may)."""
    if not summary.is_solution_usable():
        return f"bundle adjustment gave no usable solution ({summary.termination_type})"
    if _median(after) > 1.01 * _median(before) + 1e-3 or len(after) < len(before):   # 1 % + 1 mm: rounding
        return (f"bundle adjustment raised the median control-point residual "
                f"({_median(before):.3f} → {_median(after):.3f} m)")
    if tie_after > max(2.0 * tie_before, tie_before + 1.0):
        return f"bundle adjustment raised the tie points' reprojection error ({tie_before:.2f} → {tie_after:.2f} px)"
    return None


def _not_used(reason: str, result: dict, t0: float) -> GcpAdjustment:
    logger.warning("control points not used in the bundle adjustment: %s; keeping the similarity-only model", reason)
    fields = dict(residual_after_m={}, reproj_after_px={}, tie_reproj_after_px=None) | result
    return GcpAdjustment(reconstruction=None, used=False, reason=reason, seconds=time.perf_counter() - t0, **fields)
