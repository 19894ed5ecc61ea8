"""Registering a site's references and marker map once, so that frames can be registered live.

``add_reference`` fits ``H_drawing_from_ref`` (reference pixels → drawing metres) to a
surveyor's pixel↔drawing pairs, copies the photo into the site and stores the result;
``add_markers`` stores an ArUco marker map (corners in drawing metres).
"""
from __future__ import annotations

import logging
import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitelens.errors import InputError
from sitelens.jsonio import is_number, read_json
from sitelens.geo.homography import apply_homography, fit_homography
from sitelens.io.images import read_image
from sitelens.site import Site
from sitelens.store import MarkerRow, ReferenceRow

logger = logging.getLogger(__name__)

#: A pair whose residual exceeds this (metres) after the fit means the pairs disagree.
MAX_PAIR_RESIDUAL_M = 0.25


@dataclass(frozen=True)
class ReferenceResult:
    """A registered reference: its id, the fitted homography and each pair's residual in cm."""

    id: str
    H_drawing_from_ref: np.ndarray
    residuals_cm: np.ndarray
    width: int
    height: int
    #: SIFT keypoints cached for the features method (None: not extracted)
    keypoints: int | None = None


def far_off_drawing(site: Site, points_m: np.ndarray) -> int | None:
    """The index of the first point (drawing metres, (N, 2)) lying farther off the drawing than
    one drawing's size (DESIGN: what the store holds must come back out of every export), or None."""
    w, h = site.drawing_size_m
    m = max(w, h)
    pts = np.asarray(points_m, float).reshape(-1, 2)
    bad = ~((pts[:, 0] >= -m) & (pts[:, 0] <= w + m) & (pts[:, 1] >= -m) & (pts[:, 1] <= h + m))
    return int(np.flatnonzero(bad)[0]) if bad.any() else None


def _far_off_message(site: Site, where: str, xy: np.ndarray) -> str:
    w, h = site.drawing_size_m
    return (f"{where}: ({xy[0]:.6g}, {xy[1]:.6g}) m lies far off the {w:.6g} x {h:.6g} m drawing (drawing metres "
            "count from its bottom-left corner; a DXF's own coordinates start where 'site init' said)")


def load_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Read a pairs file ``[{"px": [u, v], "drawing_m": [x, y]}, ...]`` → (px (N,2), drawing_m (N,2), raw)."""
    path = Path(path)
    raw = read_json(path, "the pairs file")
    if not isinstance(raw, list):
        raise InputError(f"{path}: expected a JSON list of {{\"px\": [u, v], \"drawing_m\": [x, y]}} objects")
    px: list[list[float]] = []
    dm: list[list[float]] = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict) or set(item) - {"px", "drawing_m", "label"}:
            raise InputError(f"{path}: pair {i}: expected keys 'px' and 'drawing_m'")
        xy: dict[str, list[float]] = {}
        for key in ("px", "drawing_m"):
            v = item.get(key)
            if (not isinstance(v, list) or len(v) != 2
                    or not all(is_number(c) for c in v)):
                raise InputError(f"{path}: pair {i}: field '{key}' must be a list of two numbers")
            try:
                xy[key] = [float(c) for c in v]
            except (OverflowError, TypeError, ValueError):   # an integer such as 10**400
                raise InputError(f"{path}: pair {i}: field '{key}' holds a number beyond float range") from None
            if not all(math.isfinite(c) for c in xy[key]):
                raise InputError(f"{path}: pair {i}: field '{key}' is NaN or infinite")
        px.append(xy["px"])
        dm.append(xy["drawing_m"])
    return np.asarray(px, float).reshape(-1, 2), np.asarray(dm, float).reshape(-1, 2), raw


def _ref_id(site: Site, image: Path, wanted: str | None) -> str:
    rid = wanted or re.sub(r"[^A-Za-z0-9_.-]+", "_", image.stem)[:60] or "ref"
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", rid):
        raise InputError(f"--id: {rid!r} may only hold letters, digits, '_', '.', '-'")
    return rid


def _flips_y(H: np.ndarray, at_px: np.ndarray) -> bool:
    """Whether H (image pixels, v down → drawing metres, y up) turns handedness at ``at_px``, as a
    true image-to-drawing map does: a unit step right then down maps to a clockwise turn."""
    p = np.asarray(at_px, float)
    q = apply_homography(H, np.array([p, p + [1.0, 0.0], p + [0.0, 1.0]]))
    a, b = q[1] - q[0], q[2] - q[0]
    return float(a[0] * b[1] - a[1] * b[0]) < 0


def add_reference(site: Site, image_path: str | Path, pairs_path: str | Path, *, ref_id: str | None = None,
                  lat: float | None = None, lon: float | None = None, extract: bool = True) -> ReferenceResult:
    """Register a reference photo onto the site's drawing from ≥ 4 pixel↔drawing pairs.

    Refuses fewer than 4 pairs, collinear pairs, pixels outside the image and pairs that
    disagree (a residual over :data:`MAX_PAIR_RESIDUAL_M`). The photo is copied into
    ``SITE/references/`` and the row is committed only after everything succeeded.
    """
    image_path = Path(image_path)
    img = read_image(str(image_path))
    h, w = img.shape[:2]
    px, dm, raw = load_pairs(pairs_path)
    if len(px) and ((px < -0.5).any() or (px[:, 0] > w - 0.5).any() or (px[:, 1] > h - 0.5).any()):
        bad = int(np.where((px < -0.5).any(1) | (px[:, 0] > w - 0.5) | (px[:, 1] > h - 0.5))[0][0])
        raise InputError(f"{pairs_path}: pair {bad}: px {px[bad].tolist()} lies outside the {w}x{h} image")
    off = far_off_drawing(site, dm)
    if off is not None:
        raise InputError(_far_off_message(site, f"{pairs_path}: pair {off}: drawing_m", dm[off]))
    fit = fit_homography(px, dm, what=str(pairs_path), max_residual=MAX_PAIR_RESIDUAL_M)
    if not _flips_y(fit.H, px.mean(axis=0)):
        # image v runs down and drawing y up: a fit that keeps the photo's handedness mirrors it
        # (drawing y measured downwards, as a drawing image's pixels run). It fits as exactly,
        # and every frame through it registered "ok", upside down, metres off.
        raise InputError(f"{pairs_path}: the pairs map the photo mirrored: drawing_m y must point up (metres "
                         "from the drawing's bottom edge), not down as the drawing image's pixel rows run")
    rid = _ref_id(site, image_path, ref_id)
    with site.store.session() as s:
        if s.get(ReferenceRow, rid) is not None:
            raise InputError(f"{image_path}: a reference with id {rid!r} already exists in {site.root}")
        others = [(r.id, r.image) for r in s.query(ReferenceRow).all()]
    size = image_path.stat().st_size           # bytes compared only where the sizes agree
    same = next((oid for oid, rel in others if (site.root / rel).is_file() and (site.root / rel).stat().st_size == size
                 and (site.root / rel).read_bytes() == image_path.read_bytes()), None)
    if same is not None:
        logger.warning("%s: the same photo as reference %r; added again as %r", image_path, same, rid)
    dest_rel = f"references/{rid}{image_path.suffix.lower() or '.jpg'}"
    dest = site.root / dest_rel
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.copyfile(image_path, tmp)
    try:
        with site.store.session() as s:
            s.add(ReferenceRow(id=rid, image=dest_rel, width=w, height=h,
                               H_drawing_from_ref=fit.H.tolist(), pairs=raw,
                               residuals_cm=(fit.residuals * 100).round(3).tolist(), lat=lat, lon=lon))
            s.flush()
            tmp.replace(dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        dest.unlink(missing_ok=True)
        raise
    keypoints = None
    if extract:
        try:
            from sitelens.register.features import FeatureConf, extract_reference_features
        except ImportError:
            logger.warning("features module not available: reference features not cached")
        else:
            conf = FeatureConf()
            with np.load(extract_reference_features(site, rid, conf), allow_pickle=False) as z:
                keypoints = int(len(z["keypoints_px"]))
            if keypoints < 5 * conf.min_inliers:
                logger.warning("%s: only %d SIFT keypoints (a frame needs %d matching inliers): frames will rarely, "
                               "if ever, register through this reference; a sharp photo of textured surfaces works",
                               image_path, keypoints, conf.min_inliers)
    return ReferenceResult(id=rid, H_drawing_from_ref=fit.H, residuals_cm=fit.residuals * 100, width=w, height=h,
                           keypoints=keypoints)


def add_markers(site: Site, map_path: str | Path) -> int:
    """Store (or replace) the site's marker map from a JSON file; returns the number of markers."""
    from sitelens.io.markers import load_marker_map

    mm = load_marker_map(map_path)
    for mid, corners in sorted(mm.corners_drawing_m.items()):
        off = far_off_drawing(site, corners)
        if off is not None:
            raise InputError(_far_off_message(site, f"{map_path}: marker {mid}: corner {off}",
                                              np.asarray(corners, float).reshape(-1, 2)[off]))
    with site.store.session() as s:
        s.query(MarkerRow).delete()
        for mid, corners in sorted(mm.corners_drawing_m.items()):
            s.add(MarkerRow(dictionary=mm.dictionary, marker_id=int(mid),
                            corners_drawing_m=np.asarray(corners, float).tolist()))
    return len(mm.corners_drawing_m)


def load_site_marker_map(site: Site):
    """The site's :class:`~sitelens.io.markers.MarkerMap`, or None when it has none."""
    from sitelens.io.markers import marker_map_from_json

    with site.store.session() as s:
        rows = s.query(MarkerRow).all()
        if not rows:
            return None
        obj = {"dictionary": rows[0].dictionary,
               "markers": [{"id": r.marker_id, "corners_drawing_m": r.corners_drawing_m} for r in rows]}
    return marker_map_from_json(obj, source=f"{site.root}/store.sqlite")
