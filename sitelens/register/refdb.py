"""The reference database of the features method, and its on-disk cache.

Every reference photo of a site is registered to the drawing once (``H_drawing_from_ref``, a
``sitelens.store.ReferenceRow``). The database stacks all references' RootSIFT descriptors into
one array, tags each descriptor with its reference, and indexes them with one FLANN KD-tree forest,
so a frame is matched against every reference by a single k-NN query.

Cache layout under ``SITE/cache/`` (names encode the settings, ``FeatureConf.name``)::

    features-<name>/<ref_id>.npz     one reference's keypoints + descriptors + file fingerprint
    refdb-<name>.npz                 the stacked database + fingerprint of the reference set
    refdb-<name>.flann               the FLANN index (cv2.flann_Index.save), loaded if it matches

A changed reference set (ids, ``H_drawing_from_ref``, size, image file size or mtime) changes the
fingerprint, and the database is rebuilt (only the changed references are re-extracted).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from sitelens.errors import FormatError, InputError, SiteError
from sitelens.geo.homography import apply_homography, image_corners_px
from sitelens.register.features import FeatureConf, Features, extract_reference

if TYPE_CHECKING:
    from sitelens.site import Site

logger = logging.getLogger(__name__)

FLANN_INDEX_KDTREE = 1
CACHE_VERSION = 2


@dataclass(frozen=True)
class ReferenceInfo:
    """What the database needs of one reference: ``H_drawing_from_ref`` (3, 3) ref px → drawing m."""

    id: str
    image: str                      # path relative to the site folder ("" for in-memory)
    width: int
    height: int
    H_drawing_from_ref: np.ndarray
    lat: float | None = None
    lon: float | None = None
    pairs_px: np.ndarray | None = None      # (P, 2) reference pixels of the surveyed pairs, if known
    pairs_m: np.ndarray | None = None       # (P, 2) their drawing metres


def _pairs_arrays(pairs: Any, what: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``[{"px": [u, v], "drawing_m": [x, y]}, ...]`` → two (P, 2) arrays (None, None when empty)."""
    if not pairs:
        return None, None
    try:
        px = np.array([p["px"] for p in pairs], dtype=np.float64).reshape(-1, 2)
        m = np.array([p["drawing_m"] for p in pairs], dtype=np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{what}: pairs must be a list of {{\"px\": [u, v], \"drawing_m\": [x, y]}}") from None
    if len(px) != len(m) or not (np.isfinite(px).all() and np.isfinite(m).all()):
        raise InputError(f"{what}: pairs contain NaN, infinite or mismatched coordinates")
    return px, m


@dataclass(frozen=True)
class ReferenceDB:
    """All references' features, stacked, with one FLANN index.

    ``ids``: (R,) reference ids; ``H_drawing_from_ref``: (R, 3, 3); ``sizes_px``: (R, 2) width, height;
    ``latlon``: (R, 2) WGS84 degrees, NaN where unknown; ``keypoints_px``: (M, 2) float32 reference
    pixels; ``descriptors``: (M, 128) float32 RootSIFT; ``ref_of``: (M,) int32 reference index of each
    descriptor. ``pairs_px``/``pairs_m``: (P, 2) the references' surveyed pairs (reference pixels,
    drawing metres) and ``pair_ref``: (P,) their reference, used to estimate how much a reference's
    own registration adds to a frame's error. ``from_cache``: the database was loaded, not built;
    ``extracted``: ids whose features were (re)extracted by this build.
    """

    conf_name: str
    ids: tuple[str, ...]
    H_drawing_from_ref: np.ndarray
    sizes_px: np.ndarray
    latlon: np.ndarray
    keypoints_px: np.ndarray
    descriptors: np.ndarray
    ref_of: np.ndarray
    fingerprint: str
    pairs_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    pairs_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    pair_ref: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    index: Any = field(repr=False, compare=False, default=None)
    from_cache: bool = False
    extracted: tuple[str, ...] = ()

    @property
    def n_references(self) -> int:
        return len(self.ids)

    @property
    def n_descriptors(self) -> int:
        return int(len(self.descriptors))

    def ref_size(self, r: int) -> tuple[int, int]:
        """(width, height) of reference ``r`` in pixels."""
        return int(self.sizes_px[r, 0]), int(self.sizes_px[r, 1])

    def reference_pairs(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """Reference ``r``'s surveyed pairs: (P, 2) reference pixels and (P, 2) drawing metres (P may be 0)."""
        sel = self.pair_ref == r
        return self.pairs_px[sel], self.pairs_m[sel]

    def footprints_drawing_m(self) -> np.ndarray:
        """Each reference's image corners (TL, TR, BR, BL) in drawing metres, (R, 4, 2)."""
        out = np.zeros((self.n_references, 4, 2))
        for r in range(self.n_references):
            w, h = self.ref_size(r)
            out[r] = apply_homography(self.H_drawing_from_ref[r], image_corners_px(w, h))
        return out

    def references_near(self, point_drawing_m: Sequence[float], radius_m: float) -> np.ndarray:
        """Indices of references whose drawing footprint lies within ``radius_m`` of the point (inside counts as 0)."""
        p = (float(point_drawing_m[0]), float(point_drawing_m[1]))
        out = []
        for r, quad in enumerate(self.footprints_drawing_m()):
            if not np.isfinite(quad).all():
                continue
            d = cv2.pointPolygonTest(quad.astype(np.float32).reshape(-1, 1, 2), p, True)  # > 0 inside
            if -d <= radius_m:
                out.append(r)
        return np.array(out, dtype=np.int64)

    def knn(self, descriptors: np.ndarray, k: int, checks: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest database descriptors of each query: indices (Q, k) int32 (−1 when fewer) and squared L2 (Q, k)."""
        q = np.ascontiguousarray(descriptors, dtype=np.float32)
        k_eff = min(k, self.n_descriptors)
        idx, dist = self.index.knnSearch(q, k_eff, params=dict(checks=checks))
        idx = np.asarray(idx, dtype=np.int32).reshape(len(q), k_eff)
        dist = np.asarray(dist, dtype=np.float32).reshape(len(q), k_eff)
        if k_eff < k:  # pad so that callers always see k columns
            pad = k - k_eff
            idx = np.hstack([idx, -np.ones((len(q), pad), np.int32)])
            dist = np.hstack([dist, np.full((len(q), pad), np.inf, np.float32)])
        return idx, dist

    # -- construction ---------------------------------------------------------------------
    @staticmethod
    def from_features(refs: Sequence[ReferenceInfo], feats: Sequence[Features], conf: FeatureConf, *,
                      fingerprint: str = "", extracted: Sequence[str] = ()) -> "ReferenceDB":
        """Stack per-reference features and build the FLANN index."""
        if len(refs) != len(feats):
            raise InputError(f"references: {len(refs)} references but {len(feats)} feature sets")
        ids = tuple(r.id for r in refs)
        if len(set(ids)) != len(ids):
            raise InputError("references: duplicate reference ids")
        kp = [f.keypoints_px for f in feats]
        de = [f.descriptors for f in feats]
        ref_of = np.concatenate([np.full(len(f), i, np.int32) for i, f in enumerate(feats)]) if feats else np.zeros(0, np.int32)
        with_pairs = [(i, r) for i, r in enumerate(refs) if r.pairs_px is not None and r.pairs_m is not None]
        pairs_px = np.concatenate([r.pairs_px for _, r in with_pairs]) if with_pairs else np.zeros((0, 2))
        pairs_m = np.concatenate([r.pairs_m for _, r in with_pairs]) if with_pairs else np.zeros((0, 2))
        pair_ref = (np.concatenate([np.full(len(r.pairs_px), i, np.int32) for i, r in with_pairs])
                    if with_pairs else np.zeros(0, np.int32))
        db = ReferenceDB(
            conf_name=conf.name, ids=ids,
            H_drawing_from_ref=np.array([np.asarray(r.H_drawing_from_ref, float) for r in refs]).reshape(-1, 3, 3),
            sizes_px=np.array([[r.width, r.height] for r in refs], dtype=np.int64).reshape(-1, 2),
            latlon=np.array([[np.nan if r.lat is None else r.lat, np.nan if r.lon is None else r.lon] for r in refs],
                            dtype=np.float64).reshape(-1, 2),
            keypoints_px=np.ascontiguousarray(np.concatenate(kp) if kp else np.zeros((0, 2)), dtype=np.float32),
            descriptors=np.ascontiguousarray(np.concatenate(de) if de else np.zeros((0, 128)), dtype=np.float32),
            ref_of=ref_of, fingerprint=fingerprint, pairs_px=np.asarray(pairs_px, np.float64),
            pairs_m=np.asarray(pairs_m, np.float64), pair_ref=pair_ref, extracted=tuple(extracted))
        return _with_index(db, _build_index(db.descriptors, conf))

    @staticmethod
    def from_arrays(ids: Sequence[str], images: Sequence[np.ndarray], H_drawing_from_ref: Sequence[np.ndarray],
                    conf: FeatureConf = FeatureConf(), *,
                    latlon: Sequence[tuple[float, float] | None] | None = None,
                    pairs: Sequence[Any] | None = None) -> "ReferenceDB":
        """A database from in-memory reference images (no site, no cache), e.g. for tests.

        ``images``: (H, W[, 3]) uint8 each; ``H_drawing_from_ref``: (3, 3) each, ref px → drawing m;
        ``pairs``: optional, per reference the surveyed pairs ``[{"px": [u, v], "drawing_m": [x, y]}, ...]``.
        """
        if not (len(ids) == len(images) == len(H_drawing_from_ref)):
            raise InputError("references: ids, images and H_drawing_from_ref must have the same length")
        refs, feats = [], []
        for i, (rid, img, H) in enumerate(zip(ids, images, H_drawing_from_ref)):
            H = _check_H(H, f"reference {rid}")
            ll = None if latlon is None else latlon[i]
            f = extract_reference(img, conf)
            ppx, pm = _pairs_arrays(None if pairs is None else pairs[i], f"reference {rid}")
            refs.append(ReferenceInfo(str(rid), "", f.width, f.height, H,
                                      None if ll is None else float(ll[0]), None if ll is None else float(ll[1]),
                                      pairs_px=ppx, pairs_m=pm))
            feats.append(f)
        return ReferenceDB.from_features(refs, feats, conf, extracted=[r.id for r in refs])

    @staticmethod
    def build(site: "Site", conf: FeatureConf = FeatureConf(), *, overwrite: bool = False) -> "ReferenceDB":
        """The site's database: loaded from ``cache/refdb-<conf.name>.npz`` when its fingerprint matches the
        site's references, otherwise built (reusing per-reference feature caches that are still valid)
        and written to the cache atomically."""
        refs = site_references(site)
        fp = fingerprint(site, refs, conf)
        npz_path = site.cache_path(f"refdb-{conf.name}.npz")
        flann_path = npz_path.with_suffix(".flann")
        if not overwrite:
            db = _load_db(npz_path, flann_path, fp, conf)
            if db is not None:
                logger.info("reference database %s loaded from cache (%d references, %d descriptors)",
                            npz_path.name, db.n_references, db.n_descriptors)
                return db
        feats, extracted = [], []
        for ref in tqdm(refs, desc="reference features", unit="ref", disable=None, file=None):
            f, was_extracted = _reference_features(site, ref, conf, overwrite=overwrite)
            feats.append(f)
            if was_extracted:
                extracted.append(ref.id)
        db = ReferenceDB.from_features(refs, feats, conf, fingerprint=fp, extracted=extracted)
        _save_db(db, npz_path, flann_path)
        logger.info("reference database %s built (%d references, %d descriptors, %d extracted)",
                    npz_path.name, db.n_references, db.n_descriptors, len(extracted))
        return db


def _with_index(db: ReferenceDB, index: Any) -> ReferenceDB:
    object.__setattr__(db, "index", index)
    return db


def _build_index(descriptors: np.ndarray, conf: FeatureConf) -> Any:
    if len(descriptors) == 0:
        return None
    return cv2.flann_Index(descriptors, dict(algorithm=FLANN_INDEX_KDTREE, trees=conf.flann_trees))


def _check_H(H: Any, what: str) -> np.ndarray:
    try:
        a = np.asarray(H, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: H_drawing_from_ref is not a 3x3 matrix of numbers") from None
    if a.shape != (3, 3) or not np.isfinite(a).all() or abs(np.linalg.det(a)) < 1e-300:
        raise InputError(f"{what}: H_drawing_from_ref must be a finite, invertible 3x3 matrix, got shape {a.shape}")
    return a


# -- the site's references -------------------------------------------------------------------

def site_references(site: "Site") -> list[ReferenceInfo]:
    """The site's registered references from its store, ordered by id."""
    from sqlalchemy import select
    from sqlalchemy.exc import SQLAlchemyError

    from sitelens.store import ReferenceRow

    try:
        with site.store.session() as s:
            rows = s.scalars(select(ReferenceRow).order_by(ReferenceRow.id)).all()
            out = []
            for row in rows:
                ppx, pm = _pairs_arrays(row.pairs, f"reference {row.id}")
                out.append(ReferenceInfo(id=row.id, image=row.image, width=int(row.width), height=int(row.height),
                                         H_drawing_from_ref=_check_H(row.H_drawing_from_ref, f"reference {row.id}"),
                                         lat=row.lat, lon=row.lon, pairs_px=ppx, pairs_m=pm))
    except SQLAlchemyError as e:  # a store without tables, a locked file, ...
        raise SiteError(f"{site.root}: cannot read the references from the store: {e.__class__.__name__}: "
                        f"{str(e).splitlines()[0]}") from None
    return out


def _file_stamp(path: Path) -> dict[str, int]:
    try:
        st = path.stat()
    except OSError:
        raise SiteError(f"{path}: reference image is missing") from None
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def _ref_stamp(site: "Site", ref: ReferenceInfo) -> dict[str, Any]:
    return {"id": ref.id, "image": ref.image, **_file_stamp(site.resolve(ref.image))}


def fingerprint(site: "Site", refs: Sequence[ReferenceInfo], conf: FeatureConf) -> str:
    """SHA-256 over the settings and every reference (id, image, size, H, image file size + mtime)."""
    items = [{**_ref_stamp(site, r), "w": r.width, "h": r.height,
              "H": np.asarray(r.H_drawing_from_ref, float).round(12).tolist(), "lat": r.lat, "lon": r.lon,
              "pairs": None if r.pairs_px is None else np.hstack([r.pairs_px, r.pairs_m]).round(9).tolist()}
             for r in refs]
    blob = json.dumps({"v": CACHE_VERSION, "conf": conf.name, "refs": items}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _features_path(site: "Site", ref_id: str, conf: FeatureConf) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in ref_id)
    if safe != ref_id:
        safe += "-" + hashlib.sha256(ref_id.encode()).hexdigest()[:8]
    return site.cache_path(f"features-{conf.name}/{safe}.npz")


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FormatError(f"{path}: cannot read the reference image")
    return img


def _reference_features(site: "Site", ref: ReferenceInfo, conf: FeatureConf, *,
                        overwrite: bool = False) -> tuple[Features, bool]:
    """One reference's features from its cache, or extracted and cached; (features, extracted?)."""
    path = _features_path(site, ref.id, conf)
    stamp = json.dumps(_ref_stamp(site, ref), sort_keys=True)
    if not overwrite and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["stamp"]) == stamp:
                    return Features(z["keypoints_px"].astype(np.float32), z["descriptors"].astype(np.float32),
                                    int(z["width"]), int(z["height"])), False
        except (OSError, KeyError, ValueError) as e:
            logger.warning("%s: unreadable feature cache (%s); re-extracting", path, e)
    img_path = site.resolve(ref.image)
    img = _read_image(img_path)
    if (img.shape[1], img.shape[0]) != (ref.width, ref.height):
        raise SiteError(f"{img_path}: reference {ref.id} is {img.shape[1]}x{img.shape[0]} px but the store "
                        f"says {ref.width}x{ref.height}")
    f = extract_reference(img, conf)
    _atomic_savez(path, keypoints_px=f.keypoints_px, descriptors=f.descriptors, width=f.width, height=f.height,
                  stamp=np.array(stamp))
    return f, True


def extract_reference_features(site: "Site", ref_id: str, conf: FeatureConf = FeatureConf(), *,
                               overwrite: bool = False) -> Path:
    """Extract and cache one reference's RootSIFT (``sitelens reference add`` calls this).

    Writes ``cache/features-<conf.name>/<ref_id>.npz`` (unless a valid one exists) and returns its path.
    Raises :class:`SiteError` when the store has no reference ``ref_id``.
    """
    for ref in site_references(site):
        if ref.id == ref_id:
            _reference_features(site, ref, conf, overwrite=overwrite)
            return _features_path(site, ref_id, conf)
    raise SiteError(f"{site.root}: no reference with id {ref_id!r} in the store")


# -- cache files ----------------------------------------------------------------------------

def _atomic_write(path: Path, write: Any, suffix: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_savez(path: Path, **arrays: Any) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    _atomic_write(path, write, ".npz")


def _save_db(db: ReferenceDB, npz_path: Path, flann_path: Path) -> None:
    if db.index is not None:
        _atomic_write(flann_path, lambda tmp: db.index.save(tmp), ".flann")
    else:
        flann_path.unlink(missing_ok=True)
    _atomic_savez(npz_path, fingerprint=np.array(db.fingerprint), conf_name=np.array(db.conf_name),
                  ids=np.array(db.ids, dtype=str), H_drawing_from_ref=db.H_drawing_from_ref,
                  sizes_px=db.sizes_px, latlon=db.latlon, keypoints_px=db.keypoints_px,
                  descriptors=db.descriptors, ref_of=db.ref_of, pairs_px=db.pairs_px, pairs_m=db.pairs_m,
                  pair_ref=db.pair_ref,
                  flann_size=np.int64(flann_path.stat().st_size if flann_path.is_file() else -1))


def _load_db(npz_path: Path, flann_path: Path, fp: str, conf: FeatureConf) -> ReferenceDB | None:
    if not npz_path.is_file():
        return None
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            if str(z["fingerprint"]) != fp:
                logger.info("%s: the site's references changed; rebuilding", npz_path.name)
                return None
            db = ReferenceDB(conf_name=str(z["conf_name"]), ids=tuple(str(i) for i in z["ids"]),
                             H_drawing_from_ref=z["H_drawing_from_ref"].astype(np.float64),
                             sizes_px=z["sizes_px"].astype(np.int64), latlon=z["latlon"].astype(np.float64),
                             keypoints_px=np.ascontiguousarray(z["keypoints_px"], dtype=np.float32),
                             descriptors=np.ascontiguousarray(z["descriptors"], dtype=np.float32),
                             ref_of=z["ref_of"].astype(np.int32), fingerprint=fp,
                             pairs_px=z["pairs_px"].astype(np.float64), pairs_m=z["pairs_m"].astype(np.float64),
                             pair_ref=z["pair_ref"].astype(np.int32), from_cache=True)
            flann_size = int(z["flann_size"])
    except (OSError, KeyError, ValueError) as e:
        logger.warning("%s: unreadable database cache (%s); rebuilding", npz_path, e)
        return None
    index = None
    if db.n_descriptors:
        if flann_path.is_file() and flann_path.stat().st_size == flann_size:
            index = cv2.flann_Index()
            if not index.load(db.descriptors, str(flann_path)):
                index = None
        if index is None:
            logger.info("%s: FLANN index missing or unreadable; rebuilding it from the cached descriptors", flann_path.name)
            index = _build_index(db.descriptors, conf)
    return _with_index(db, index)
