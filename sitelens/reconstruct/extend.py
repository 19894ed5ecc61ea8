"""``add_photos``: register new photos into an existing model without rebuilding it.

New photos get SIFT into the model's database (same camera as a matching device when one
exists), are matched only against their nearest registered photos (by GPS in the model's ENU
frame when both have it, else by nearest-neighbour voting on their largest SIFT features), and
are then registered by pycolmap's incremental mapper continuing from the existing model
(``input_path``) with the existing frames held fixed: absolute pose with RANSAC, triangulation of
new points, local and global bundle adjustment that cannot move the old cameras, so the
georeference is kept.
"""
from __future__ import annotations

import filecmp
import logging
import os
import shutil
import stat
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from sitelens.errors import FormatError, InputError, SiteError
from sitelens.io.exif import IMAGE_SUFFIXES, PhotoMeta, read_photo_meta
from sitelens.jsonio import finite_float, read_json
from sitelens.reconstruct import export, sfm
from sitelens.reconstruct.colmap_log import colmap_progress
from sitelens.reconstruct.georegister import EnuOrigin
from sitelens.outdir import check_free_space, replace_dir, work_dir, writes_folder
from sitelens.reconstruct.pipeline import Stages, peak_memory_mb, rtk_summary

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class AddPhotosResult:
    """report: added / not_added (with reasons), counts, seconds; also merged into MODEL/report.json."""

    model_dir: Path
    report: dict


def open_model(model_dir: Path) -> tuple[dict, dict]:
    """(report.json, georef.json) of a model folder; SiteError when it is not one, FormatError
    naming the file when one of them is not valid JSON."""
    model_dir = Path(model_dir)
    missing = [n for n in sfm.MODEL_FILES if not (model_dir / n).exists()]
    if missing:
        raise SiteError(f"{model_dir}: not a sitelens model folder (missing {', '.join(missing)})")
    report, georef = read_json(model_dir / "report.json", "model report"), read_json(model_dir / "georef.json", "georeference")
    if not isinstance(report, dict) or not isinstance(georef, dict):
        raise FormatError(f"{model_dir}: report.json and georef.json must each hold a JSON object")
    _check_georef(model_dir, georef)
    _check_report(model_dir, report, georef)
    return report, georef


CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "SIMPLE_PINHOLE", "OPENCV")   # those ``sfm.extract`` writes
_EXTRACTION_RANGES = {"max_num_features": (64, sfm.MAX_FEATURES), "max_image_size": (200, sfm.MAX_IMAGE_SIZE),
                      "first_octave": (-1, 8)}


#: new photos' fixes all within this of each other (m; three or more): one fix copied onto them
GPS_ONE_SPOT_M = 1.0

#: photos named, each with its reason, where none of a batch can be added (the rest counted)
SHOWN_REFUSED = 10


def _bad(path: Path, field: str, want: str, got) -> FormatError:
    shown = repr(got)
    return FormatError(f"{path}: {field} must be {want}, got {shown if len(shown) <= 60 else shown[:57] + '...'}")


def _is_number(v) -> bool:
    """A finite JSON number (not a boolean, nor an integer too large for a float)."""
    return finite_float(v) is not None


def _check_origin(path: Path, field: str, o) -> None:
    """An ENU origin as georef.json and report.json hold it: lat_deg, lon_deg, alt_m, all numbers."""
    if not isinstance(o, dict) or set(o) != {"lat_deg", "lon_deg", "alt_m"}:
        raise _bad(path, field, "an object of lat_deg, lon_deg and alt_m", o)
    for k, lim in (("lat_deg", 90.0), ("lon_deg", 180.0), ("alt_m", None)):
        if not _is_number(o[k]) or (lim is not None and abs(o[k]) > lim):
            raise _bad(path, f"{field}.{k}", "a number" + (f" within ±{lim:.0f}" if lim else ""), o[k])


def _check_georef(model_dir: Path, georef: dict) -> None:
    """FormatError naming georef.json and the field add-photos could not use: caught before any
    work, so that no part of the model (a PLY without its LAS) is written from it."""
    path = model_dir / "georef.json"
    method = georef.get("method")
    if method not in ("gps", "gcp", "none"):
        raise _bad(path, "method", '"gps", "gcp" or "none"', method)
    if method != "none" or georef.get("origin") is not None:
        _check_origin(path, "origin", georef.get("origin"))
    if method == "none" and (model_dir / "points.las").exists():
        raise FormatError(f"{path}: method is \"none\" but the model has a points.las (georeferenced): "
                          "georef.json does not belong to this model")
    t = georef.get("gps_threshold_m")
    if t is not None and not (_is_number(t) and t >= 0):
        raise _bad(path, "gps_threshold_m", "a number ≥ 0 or null", t)
    notes = georef.get("notes")
    if notes is not None and not (isinstance(notes, list) and all(isinstance(x, str) for x in notes)):
        raise _bad(path, "notes", "a list of strings", notes)


def _check_report(model_dir: Path, report: dict, georef: dict) -> None:
    """FormatError naming report.json and the field add-photos reads that is not as it writes it."""
    path = model_dir / "report.json"
    ex = report.get("extraction")
    if ex is not None and not isinstance(ex, dict):
        raise _bad(path, "extraction", "an object", ex)
    for k, (lo, hi) in _EXTRACTION_RANGES.items():
        v = (ex or {}).get(k)
        if v is not None and not (isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi):
            raise _bad(path, f"extraction.{k}", f"an integer from {lo} to {hi}", v)
    cm = report.get("camera_model")
    if cm is not None and cm not in CAMERA_MODELS:
        raise _bad(path, "camera_model", "one of " + ", ".join(CAMERA_MODELS), cm)
    total = report.get("images_total")
    if total is not None and not (isinstance(total, int) and not isinstance(total, bool) and total >= 0):
        raise _bad(path, "images_total", "an integer ≥ 0", total)
    unreg = report.get("unregistered")
    if unreg is not None:
        if not isinstance(unreg, list):
            raise _bad(path, "unregistered", "a list", unreg)
        for i, u in enumerate(unreg):
            if not isinstance(u, dict) or not isinstance(u.get("image"), str):
                raise _bad(path, f"unregistered[{i}]", 'an object with an "image" name', u)
    for k in ("masked_photos", "photos_without_exif", "photos_without_gps", "relinked_photos"):
        v = report.get(k)
        if v is not None and not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
            raise _bad(path, k, "a list of image names", v)
    for k in ("photo_sha1", "photo_picture_sha1"):
        sha = report.get(k)
        if k == "photo_picture_sha1" and sha is not None and not isinstance(sha, dict):
            raise _bad(path, k, "an object of image name → sha1 string", sha)
        if isinstance(sha, dict) and not all(isinstance(d, str) for d in sha.values()):
            raise _bad(path, k, "an object of image name → sha1 string", next(
                d for d in sha.values() if not isinstance(d, str)))
    if report.get("additions") is not None and not isinstance(report["additions"], list):
        raise _bad(path, "additions", "a list", report["additions"])
    if report.get("pose_prior_origin") is not None:
        _check_origin(path, "pose_prior_origin", report["pose_prior_origin"])
    rtk = report.get("gps_rtk")
    if rtk is not None and not (isinstance(rtk, dict) and isinstance(rtk.get("solutions") or {}, dict)
                                and isinstance(rtk.get("suspect_fixes") or [], list)):
        raise _bad(path, "gps_rtk", "an object of solutions and suspect_fixes", rtk)
    crs = report.get("las_crs")
    if crs is not None and not isinstance(crs, dict):
        raise _bad(path, "las_crs", "an object", crs)
    for k in ("srs", "z"):
        v = (crs or {}).get(k)
        if v is not None and not isinstance(v, str):
            raise _bad(path, f"las_crs.{k}", "a string", v)
    srs = (crs or {}).get("srs")
    if srs and georef.get("method") in ("gps", "gcp"):
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            CRS.from_user_input(srs)
        except CRSError:
            raise _bad(path, "las_crs.srs", "a coordinate reference system pyproj knows", srs) from None


def _param_count(model_id: int) -> int | None:
    """Parameters of COLMAP's camera model ``model_id`` (None: no such model)."""
    try:
        return len(pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params)
    except (ValueError, TypeError, RuntimeError):
        return None


def check_sparse_binary(model_dir: Path, sparse: Path) -> None:
    """Walk the record headers of sparse/cameras.bin, images.bin, points3D.bin and frames.bin
    (COLMAP's binary model) against their files' sizes, before pycolmap reads them: a file cut short (a copy
    interrupted) made pycolmap take a count from the middle of a record and allocate for it (17 GB
    of memory for two minutes, then a traceback), or read a camera's distortion from the next
    bytes (k = 384) without a word. FormatError naming the file, as model_dir holds it."""
    def bad(name: str, why: str) -> FormatError:
        return FormatError(f"{model_dir}/sparse/{name}: truncated or damaged ({why}): not this model's "
                           "COLMAP file as written (restore it from a backup, or run reconstruct again)")

    def walk(name: str, record) -> None:
        f = sparse / name
        if not f.is_file():
            return                            # text models, or none: pycolmap says what is missing
        data = f.read_bytes()
        if len(data) < 8:
            raise bad(name, f"{len(data)} bytes")
        n = int.from_bytes(data[:8], "little")
        at = 8
        for k in range(n):
            if at >= len(data):
                raise bad(name, f"it says {n} records and ends after {k}, at byte {len(data)}")
            at = record(data, at, name)
            if at > len(data):
                raise bad(name, f"record {k + 1} of {n} runs past its end, at byte {len(data)}")
        if at != len(data):
            raise bad(name, f"{len(data) - at} bytes after its {n} records")

    def camera(data: bytes, at: int, name: str) -> int:
        if at + 24 > len(data):
            return at + 24
        model = int.from_bytes(data[at + 4:at + 8], "little", signed=True)
        n = _param_count(model)
        if n is None:
            raise bad(name, f"camera model id {model}, which COLMAP has not")
        return at + 24 + 8 * n

    def image(data: bytes, at: int, name: str) -> int:
        end = data.find(b"\0", at + 64)          # id, quaternion, translation, camera id, then the name
        if at + 64 > len(data) or end < 0:
            return len(data) + 1
        return end + 1 + 8 + 24 * int.from_bytes(data[end + 1:end + 9], "little")

    def point(data: bytes, at: int, name: str) -> int:
        if at + 51 > len(data):
            return at + 51
        return at + 51 + 8 * int.from_bytes(data[at + 43:at + 51], "little")

    def frame(data: bytes, at: int, name: str) -> int:
        # frame id, rig id, rig_from_world (quaternion, translation), then its data ids (sensor
        # type, sensor id, data id: 16 bytes each)
        if at + 68 > len(data):
            return at + 68
        return at + 68 + 16 * int.from_bytes(data[at + 64:at + 68], "little")

    walk("cameras.bin", camera)
    walk("images.bin", image)
    walk("points3D.bin", point)
    walk("frames.bin", frame)


def _read_sparse(model_dir: Path, sparse: Path) -> pycolmap.Reconstruction:
    """The COLMAP model in sparse/ (of model_dir's working copy); FormatError naming model_dir
    (not a C++ exception, nor the copy) when it cannot be read (``check_sparse_binary`` first)."""
    check_sparse_binary(model_dir, sparse)
    try:
        rec = pycolmap.Reconstruction(str(sparse))
    except (RuntimeError, ValueError, IndexError) as e:
        why = str(e).replace(str(sparse.parent), str(model_dir))
        raise FormatError(f"{model_dir}/sparse: not a readable COLMAP model ({why})") from None
    if rec.num_reg_images() == 0:
        raise FormatError(f"{model_dir}/sparse: the COLMAP model holds no registered photo")
    return rec


def _largest_features(db: pycolmap.Database, image_id: int, n: int) -> np.ndarray:
    """Descriptors (float32, COLMAP's RootSIFT bytes) of the image's n largest-scale SIFT features.

    The coarse scales are the few, distinctive features that survive a change of viewpoint;
    COLMAP stores the finest first, so the first n would be the least telling."""
    d = db.read_descriptors(image_id)
    d = np.asarray(getattr(d, "data", d), dtype=np.float32)
    if not len(d):
        return d.reshape(0, 128)
    k = np.asarray(db.read_keypoints(image_id), dtype=np.float64)
    scale = np.sqrt(np.abs(k[:, 2] * k[:, 5] - k[:, 3] * k[:, 4])) if k.shape[1] >= 6 else k[:, 2]
    return d[np.argsort(-scale, kind="stable")[:n]]


def retrieval_neighbours(db_path: Path, new_ids: list[int], reg_ids: list[int], k: int,
                         per_image: int = 300, max_ratio: float = 0.8, block: int = 64) -> dict[int, list[int]]:
    """Image retrieval by nearest-neighbour voting: new id → its k most alike registered ids.

    Each registered photo's ``per_image`` largest-scale SIFT descriptors stand for it; each of
    a new photo's own is matched to its nearest in each registered photo, and counts as a vote
    for that photo where it passes Lowe's ratio test (max_ratio) against the second nearest in
    the same photo (the photos ``block`` at a time). A ratio test over all photos at once would
    drop exactly the features that several registered photos share. Ties keep the registered
    order. On Lund's 29 photos, leave-one-out, 95.4 % of the top 3 overlap the photo (≥ 50
    verified matches); with one ratio test over all photos 92.5 %, and with a 128-word tf-idf
    vocabulary on each photo's first (finest) features 39 %.
    """
    db = pycolmap.Database.open(str(db_path))
    try:
        pool = {i: _largest_features(db, i, per_image) for i in reg_ids}
        queries = {q: _largest_features(db, q, per_image) for q in new_ids}
    finally:
        db.close()
    order = [i for i in reg_ids if len(pool[i]) >= 2]     # a ratio needs two features in the photo
    if not order:
        return {q: list(reg_ids[:k]) for q in new_ids}
    P = max(len(pool[i]) for i in order)
    D = np.zeros((len(order), P, 128), np.float32)
    pad = np.zeros((len(order), P), bool)                 # padding rows: never a nearest
    for r, i in enumerate(order):
        D[r, :len(pool[i])] = pool[i]
        pad[r, len(pool[i]):] = True
    dd = np.where(pad, np.inf, (D ** 2).sum(-1))
    rank = {i: r for r, i in enumerate(reg_ids)}
    kept = set(order)
    rest = [i for i in reg_ids if i not in kept]
    out = {}
    for q, Q in queries.items():
        votes = np.zeros(len(order))
        if len(Q):
            qq = (Q ** 2).sum(1)[:, None, None]
            for s in range(0, len(order), block):
                Db = D[s:s + block]
                d2 = qq - 2 * (Q @ Db.reshape(-1, 128).T).reshape(len(Q), len(Db), P) + dd[None, s:s + block]
                two = np.maximum(np.partition(d2, 1, axis=2)[:, :, :2], 0)
                ok = np.sqrt(two[:, :, 0]) < max_ratio * np.sqrt(two[:, :, 1])
                votes[s:s + block] = ok.sum(0)
        ranked = sorted(range(len(order)), key=lambda r: (-votes[r], rank[order[r]]))
        out[q] = ([order[r] for r in ranked] + rest)[:k]
    return out


class _Unread:
    """The model's unregistered photos that have no image in its database (files that could not
    be read, or whose names COLMAP cannot take), to know one given again: by its file's real path
    (report.json's ``file``: relative to ``photos_dir`` for reconstruct's entries, absolute for
    add-photos'), by its bytes (``sha1``, where they could be read), or by the bytes now at the
    path it was read from (mended there, and given again from a copy elsewhere). A file that
    could not be read is known only by where it was and what its bytes were: another photo put
    at its path (a memory card re-used) is taken for it mended. Entries are known by their index
    in ``unregistered`` (two may share an image name: ``DJI_0001.JPG`` given from two folders)."""

    def __init__(self, report: dict, in_database: set[str]):
        root = report.get("photos_dir")
        self.entries: list[tuple[int, str | None, str | None]] = []     # (index, real path, sha1)
        self._legacy: dict[int, str] = {}    # entries older versions wrote without a file: the path given
        for i, u in enumerate(report.get("unregistered") or []):
            if u["image"] in in_database:
                continue
            if not isinstance(u.get("file"), str):
                self._legacy[i] = u["image"]
            f = u.get("file") if isinstance(u.get("file"), str) else u["image"]
            p = Path(f) if Path(f).is_absolute() else Path(root) / f if isinstance(root, str) else None
            self.entries.append((i, os.path.realpath(p) if p is not None else None,
                                 u.get("sha1") if isinstance(u.get("sha1"), str) else None))
        self._now: dict[str, str | None] = {}           # real path → sha1 of the bytes there now

    def _bytes_now(self, real: str) -> str | None:
        if real not in self._now:
            try:
                self._now[real] = sfm.file_sha1(Path(real)) if os.path.isfile(real) else None
            except OSError:
                self._now[real] = None
        return self._now[real]

    @property
    def indices(self) -> set[int]:
        return {i for i, _, _ in self.entries}

    def given_again(self, real: str, digest: str | None, given_as: str) -> set[int]:
        """The entries (their indices) that the photo at real path ``real``, of bytes ``digest``
        (None: unreadable), given as ``given_as`` (the path string), is a new try of."""
        return {i for i, path, sha in self.entries
                if path == real or self._legacy.get(i) == given_as
                or (digest is not None and (sha == digest or (path is not None and self._bytes_now(path) == digest)))}


def _unique_name(name: str, taken: set[str], batch: str) -> str:
    """name, else ``added-BATCH/name``, else ``added-BATCH-2/name``… : the first one not taken."""
    out, k = name, 1
    while out in taken:
        out = f"added-{batch}{'' if k == 1 else f'-{k}'}/{name}"
        k += 1
    return out


def _camera_list(model_dir: Path) -> dict[str, dict] | None:
    """The model's cameras.json entries by image name; None when it is missing or unreadable."""
    try:
        doc = read_json(model_dir / "cameras.json", "camera list")
    except FormatError:
        return None
    images = doc.get("images") if isinstance(doc, dict) else None
    if not isinstance(images, list):     # another shape: as unreadable (written anew, with a warning)
        return None
    return {e["image"]: e for e in images if isinstance(e, dict) and isinstance(e.get("image"), str)}


def _taken_at_another_time(path: Path, modelled: str | None) -> bool:
    """Whether the photo at path was taken at another time than ``modelled`` (a capture time as
    cameras.json holds it). Unknown on either side (or unreadable): another photo, since its
    bytes differ."""
    try:
        now = read_photo_meta(path.absolute()).capture_time
    except FormatError:
        return True
    return modelled is None or now is None or now != modelled


def model_device_keys(db: pycolmap.Database, image_dir: Path, known_sha1: dict[str, str]) -> dict[int, tuple | None]:
    """Each camera of the database: the device key (``sfm.device_key``) its photos were grouped
    by, read from the EXIF of the first of its photos that can still be read through image_dir's
    links with the bytes the model recorded (known_sha1: name → sha1; a link whose path now holds
    another photo does not speak for the camera); None for a camera none of whose photos can."""
    by_cam: dict[int, list[str]] = {}
    for im in db.read_all_images():
        by_cam.setdefault(int(im.camera_id), []).append(im.name)
    keys: dict[int, tuple | None] = {}
    for cam in db.read_all_cameras():
        keys[int(cam.camera_id)] = None
        for name in sorted(by_cam.get(int(cam.camera_id), [])):
            path = Path(os.path.realpath(image_dir / name))
            try:
                if name in known_sha1 and sfm.file_sha1(path) != known_sha1[name]:
                    continue
                keys[int(cam.camera_id)] = sfm.device_key(read_photo_meta(path))
                break
            except (FormatError, OSError):
                continue
    return keys


def _camera_for(meta: PhotoMeta, db: pycolmap.Database, keys: dict[int, tuple | None]) -> int | None:
    """The model's camera of the new photo's device (same make, model, size and focal prior, as
    ``reconstruct`` groups photos), else None (the photo gets a camera of its own). Only where no
    camera is known to be of that device is one whose photos cannot be read any more taken, by
    size and a focal prior within 15 %."""
    key = sfm.device_key(meta)
    cams = db.read_all_cameras()
    for cam in cams:
        if keys.get(int(cam.camera_id)) == key:
            return int(cam.camera_id)
    for cam in cams:
        if keys.get(int(cam.camera_id)) is None and cam.width == meta.width and cam.height == meta.height \
                and cam.has_prior_focal_length == (meta.focal_px is not None):
            if meta.focal_px is None or abs(cam.params[0] - meta.focal_px) / meta.focal_px < 0.15:
                return int(cam.camera_id)
    return None


def extraction_options(report: dict, *, seed: int, num_threads: int = -1) -> sfm.SfmOptions:
    """SIFT settings for new photos: the model's own (report.json "extraction"), so that new and
    old keypoints are alike; sitelens' defaults for models written before it was recorded. A new
    device's camera gets the model's camera model (report.json "camera_model", ``--camera-model``).

    (Extracting new photos without SIFT's 2×-upsampled first octave was tried to make adding
    cheaper: 3.5× faster extraction, but only 2 of Lund's 10 photos were added, against 10.
    Extracting them at ¾ size added all 10 in about 30 % less time, but each new photo observed
    about 20 % fewer points, and on the synthetic log the new cameras were 1.4× less precise
    (8.4 mm against 5.9 mm mean centre error relative to the old cameras). The new photos would be
    weaker than the old ones, so that was not done either.)
    """
    ex = report.get("extraction") or {}
    d = sfm.SfmOptions()
    got = {k: int(ex[k]) if ex.get(k) is not None else getattr(d, k) for k in _EXTRACTION_RANGES}
    return sfm.SfmOptions(seed=seed, **got, camera_model=report.get("camera_model") or d.camera_model,
                          num_threads=num_threads)


def heights_relative(report: dict, georef: dict) -> bool:
    """Whether the model's heights are relative (no GPS fix of its fit had an altitude): its LAS
    says so (``export.RELATIVE_HEIGHT``), or its georeference's notes do."""
    if (report.get("las_crs") or {}).get("z") == export.RELATIVE_HEIGHT:
        return True
    return any(n.startswith("no GPS fix has an altitude") for n in georef.get("notes") or [])


def _gps_off_model(rec: pycolmap.Reconstruction, origin: EnuOrigin, listed: dict[str, dict] | None,
                   image_dir: Path, max_m: float) -> tuple[int, int]:
    """(far, checked): of the model's registered photos with a GPS fix (cameras.json's "gps",
    else the EXIF of the photo its images/ link reaches), how many lie more than max_m
    horizontally from their fix in the model's ENU frame (around ``origin``)."""
    far = checked = 0
    for i in rec.reg_image_ids():
        im = rec.images[i]
        g = (listed or {}).get(im.name, {}).get("gps")
        if isinstance(g, dict) and _is_number(g.get("lat_deg")) and _is_number(g.get("lon_deg")):
            lat, lon = g["lat_deg"], g["lon_deg"]
        elif listed is None or im.name not in listed:
            try:
                m = read_photo_meta(Path(os.path.realpath(image_dir / im.name)))
            except (FormatError, OSError):
                continue
            if not m.has_gps:
                continue
            lat, lon = m.lat_deg, m.lon_deg
        else:                                   # listed without GPS
            continue
        e = origin.to_enu([[lat, lon, origin.alt_m]])[0]
        checked += 1
        far += float(np.linalg.norm(im.projection_center()[:2] - e[:2])) > max_m
    return far, checked


def _num_inliers(db: pycolmap.Database, a: int, b: int) -> int:
    """Verified (two-view geometry) matches between images a and b; 0 when the pair has none."""
    if not db.exists_two_view_geometry(a, b):
        return 0
    return len(db.read_two_view_geometry(a, b).inlier_matches)


@writes_folder("model_dir")
def add_photos(model_dir: Path, photos: list[Path], *, neighbors: int = 6, new_neighbors: int = 3, seed: int = 0,
               gps_check_m: float = 50.0, widen_min_inliers: int = 30, mask_dir: Path | None = None,
               num_threads: int = -1) -> AddPhotosResult:
    """Register ``photos`` into the model at model_dir; the folder is replaced only on success.

    neighbors: registered photos each new one is matched against at most (nearest half first,
    the rest where that half all overlaps with ≥ widen_min_inliers verified matches);
    new_neighbors: other new photos each is matched against (its nearest by GPS, and as many next
    ones in name order), which is what triangulates the part of the site only the new photos see.
    New photos are extracted with the model's own SIFT settings (``extraction_options``). A new
    photo whose registered camera lies more than ``gps_check_m`` from its own GPS fix
    (georeferenced models) is taken out again as a mis-registration; where most of the model's own
    photos lie that far from theirs (control points of a survey the GPS does not agree with), the
    new photos' GPS neither chooses their neighbours nor is checked (one warning says so). Masks
    as ``reconstruct`` reads them: ``mask_dir/PHOTO.png`` (the photo's file name), else
    OpenDroneMap's ``NAME_mask.EXT`` beside it. Raises SiteError for a folder that is not a model,
    FormatError (naming the file and field) for a model file add-photos cannot use, and
    InputError when no new photo is readable, or mask_dir is not a folder or holds no mask of any
    new photo. num_threads: COLMAP's threads (-1: all cores; 1 gives the same model every run).
    """
    if neighbors < 1 or new_neighbors < 0:
        raise InputError(f"--neighbors must be ≥ 1 and --new-neighbors ≥ 0, got {neighbors} and {new_neighbors}")
    if mask_dir is not None and not Path(mask_dir).is_dir():
        raise InputError(f"--masks {mask_dir}: not a folder")
    sfm.SfmOptions(num_threads=num_threads)      # --threads checked before anything is written
    t0 = time.perf_counter()
    model_dir = Path(model_dir)
    report, georef = open_model(model_dir)
    stages = Stages(["copy", "extract", "match", "map", "export"], label="add-photos")
    seconds = stages.seconds
    work = work_dir(model_dir, "add")
    try:
        model_bytes = sum(f.stat().st_size for f in model_dir.rglob("*") if f.is_file() and not f.is_symlink())
        features = extraction_options(report, seed=seed).max_num_features
        new_bytes = sfm.database_bytes(len(photos), len(photos) * (neighbors + new_neighbors), features)
        check_free_space(work.parent, model_bytes + new_bytes, f"adding {len(photos)} photos to a copy of {model_dir}")
        stages.start("copy")
        for item in model_dir.iterdir():   # copy everything; images/ holds symlinks (kept as links)
            dst = work / item.name
            if item.is_dir():
                shutil.copytree(item, dst, symlinks=True)
            else:
                shutil.copy2(item, dst)
        for f in work.rglob("*"):         # the copy is written in place: read-only modes would stop that
            if f.is_file() and not f.is_symlink() and not f.stat().st_mode & stat.S_IWUSR:
                f.chmod(f.stat().st_mode | stat.S_IWUSR)
        stages.done()
        db_path, image_dir = work / "database.db", work / "images"

        stages.start("extract")
        rec = _read_sparse(model_dir, work / "sparse")
        try:
            db = pycolmap.Database.open(str(db_path))
        except RuntimeError as e:
            raise FormatError(f"{model_dir}/database.db: not a COLMAP database ({e})") from None
        try:
            id_of = {i.name: i.image_id for i in db.read_all_images()}
        finally:
            db.close()
        taken = set(id_of)
        # a photo already registered is not added again; one that failed to register before may be
        # given again (tried again under its name in the model), with new photos that now bridge to it
        registered = {rec.images[i].name for i in rec.reg_image_ids()}
        # the mapper continues from sparse/ by image id: the database must number them alike
        same_ids = sum(id_of.get(rec.images[i].name) == i for i in rec.reg_image_ids())
        if not registered <= taken or same_ids < len(registered):
            raise FormatError(f"{model_dir}/database.db: holds {same_ids} of the model's {len(registered)} "
                              "photos under their ids in sparse/: not this model's database")
        in_model = {os.path.realpath(image_dir / n): n for n in sorted(registered, reverse=True)
                    if (image_dir / n).is_symlink()}        # two names at one path: the first in name order
        batch = time.strftime("%Y%m%d-%H%M%S")
        not_added: list[dict] = []
        metas: dict[str, PhotoMeta] = {}
        given: dict[str, str] = {}           # real path → name, this batch
        masks: dict[str, Path] = {}          # real path → its mask
        given_sha1: dict[str, str] = {}      # sha1 → name, this batch
        odd_sha1: dict[str, str] = {}        # sha1 → shown path, this batch's photos not taken (odd name, unreadable)
        # the model's photos by their bytes (as recorded when they were modelled)
        known_sha1 = report.get("photo_sha1") if isinstance(report.get("photo_sha1"), dict) else {}
        # and by their pictures without metadata (a copy re-dated or re-geotagged is the same photo)
        known_picture = dict(report.get("photo_picture_sha1") or {})
        if not known_sha1 or "photo_picture_sha1" not in report:
            # a model written before they were recorded: its registered photos read now, each once
            # (not the others: a path of one may hold another photo by now, which would be taken
            # for it and tried again with its features); a picture only where the file still holds
            # the bytes modelled
            had_sha1 = bool(known_sha1)
            for n in registered:
                try:
                    d, pic = sfm.photo_digests(Path(os.path.realpath(image_dir / n)))
                except OSError:               # moved or unreadable: not known by its bytes
                    continue
                if not had_sha1:
                    known_sha1[n] = d
                if "photo_picture_sha1" not in report and pic is not None and known_sha1.get(n) == d:
                    known_picture[n] = pic
        sha1_registered = {d: n for n, d in known_sha1.items() if n in registered}
        picture_registered = {d: n for n, d in known_picture.items() if n in registered}
        given_picture: dict[str, str] = {}   # picture sha1 → the path given, this batch
        new_pictures: dict[str, str] = {}    # name → picture sha1, of this batch's photos taken
        shown_as: dict[str, str] = {}        # real path → the path given, this batch's photos taken
        shown_sha1: dict[str, str] = {}      # sha1 → the path given, likewise
        # photos of the model that did not register, in its database: one given again is tried again
        # under its own name and features (under a new name the continued mapper could register it
        # twice, as both)
        sha1_unregistered = {d: n for n, d in known_sha1.items() if n not in registered and n in id_of}
        retry: set[str] = set()              # of this batch, those photos (their names in the model)
        superseded: set[str] = set()         # their old images, where one comes with a mask it had not
        masked_before = set(report.get("masked_photos") or [])
        relinked: list[str] = []             # model photos whose linked path now holds another photo
        listed = _camera_list(model_dir)      # cameras.json: each model photo's entry
        shot_at = {n: e.get("capture_time") for n, e in (listed or {}).items()}
        n_images = 0                          # image files considered (not missing, not duplicates)
        unread_sha1: dict[str, str] = {}      # their bytes' sha1, where they could be read
        unread_before = _Unread(report, set(id_of))
        tried_again: set[int] = set()         # the model's unreadable photos given again (their entries)
        refused_again: set[str] = set()       # its unregistered photos given again and refused (a bad mask)
        any_mask = False                      # a mask found for some photo (readable or not)
        given_stems = {(Path(q).parent, Path(q).stem) for q in photos}
        read_stems = {(Path(q).parent, Path(q).stem) for q in photos if Path(q).suffix.lower() in IMAGE_SUFFIXES}
        for p in photos:
            p = Path(p)
            if not p.is_file():
                why = ("a folder, not a photo (give its photos: FOLDER/*.jpg)" if p.is_dir()
                       else "not a regular file (a pipe or device)" if p.exists() else "no such file")
                not_added.append({"image": str(p), "reason": why, "skipped": True})
                continue
            if p.suffix.lower() not in IMAGE_SUFFIXES and not sfm.is_unread_photo(p):
                not_added.append({"image": str(p), "reason": sfm.not_an_image_reason(p),
                                  "skipped": True})
                continue
            real = os.path.realpath(p)
            if p.suffix.lower() not in IMAGE_SUFFIXES:   # a HEIC or raw photo: counted, listed in the model
                if (p.parent, p.stem) in read_stems:    # IMG_1.HEIC given with its IMG_1.JPG (as reconstruct)
                    not_added.append({"image": str(p), "reason": f"{sfm.not_an_image_reason(p).split(',')[0]}, "
                                                                "beside a photo of its name that is read",
                                      "skipped": True})
                    continue
                if real in given:
                    not_added.append({"image": str(p), "reason": f"given twice (also as {given[real]})",
                                      "skipped": True})
                    continue
                n_images += 1
                not_added.append({"image": str(p), "reason": sfm.not_an_image_reason(p), "file": os.path.abspath(p)})
                given[real] = str(p)
                tried_again |= unread_before.given_again(real, None, str(p))
                continue
            try:
                digest, picture = sfm.photo_digests(p)
            except OSError as e:             # a photo, counted: known again by its path
                if real in given:
                    not_added.append({"image": str(p), "reason": f"given twice (also as {given[real]})",
                                      "skipped": True})
                    continue
                n_images += 1
                not_added.append({"image": str(p), "reason": f"cannot be read ({e.strerror or e})",
                                  "file": os.path.abspath(p)})
                given[real] = str(p)
                tried_again |= unread_before.given_again(real, None, str(p))
                continue
            relink = None
            same = sha1_registered.get(digest)               # the model's bytes, under whatever name
            if same is None:
                same = in_model.get(real)
                if same is not None and known_sha1.get(same) not in (None, digest) \
                        and _taken_at_another_time(p, shot_at.get(same)):
                    # other bytes at a modelled photo's path, taken at another time: a memory card
                    # re-used (DJI_0001.JPG again) is a new photo, and the model's link to that
                    # path now shows it. Same time: the photo edited in place (EXIF written).
                    relink, same = same, None
            plain = sfm.model_image_name(p.name)
            for n in dict.fromkeys((p.name, plain)):        # models written before names lost their spaces
                if same is None and relink is None and n in registered and (image_dir / n).exists() \
                        and filecmp.cmp(p, image_dir / n, shallow=False):
                    same = n
            if same is not None:
                not_added.append({"image": str(p), "reason": f"already in the model as {same}", "skipped": True})
                continue
            if picture is not None and picture in picture_registered:   # a copy with its EXIF edited
                not_added.append({"image": str(p), "reason": f"already in the model as {picture_registered[picture]} "
                                                            "(the same picture, with other metadata)", "skipped": True})
                continue
            if real in given or digest in given_sha1 or digest in odd_sha1:
                also = shown_as.get(real) or given.get(real) or shown_sha1.get(digest) or odd_sha1.get(digest)
                not_added.append({"image": str(p), "reason": f"given twice (also as {also})", "skipped": True})
                continue
            if picture is not None and picture in given_picture:
                not_added.append({"image": str(p), "reason": f"given twice (the same picture as {given_picture[picture]}, "
                                                            "with other metadata)", "skipped": True})
                continue
            if sfm.is_odm_mask(p, given_stems):
                not_added.append({"image": str(p), "reason": "a mask (OpenDroneMap's NAME_mask.EXT) of a photo "
                                                            "given with it", "skipped": True})
                continue
            n_images += 1
            tried_again |= unread_before.given_again(real, digest, str(p))
            if not sfm.is_utf8(p.name):      # a photo, counted; known again by its bytes when retried
                shown = sfm.shown_name(str(p))
                not_added.append({"image": shown, "reason": "its name is not valid UTF-8, which COLMAP needs: rename it",
                                  "file": sfm.shown_name(os.path.abspath(p))})
                unread_sha1[shown] = digest
                given[real] = odd_sha1[digest] = shown
                continue
            try:
                m = read_photo_meta(p.absolute())
            except FormatError as e:
                not_added.append({"image": str(p), "reason": str(e).split(": ", 1)[-1], "file": os.path.abspath(p)})
                unread_sha1[str(p)] = digest
                given[real] = odd_sha1[digest] = str(p)
                continue
            mask = sfm.mask_file(p, p.name, mask_dir)
            any_mask |= mask is not None
            if mask is not None:
                try:
                    masks[real] = sfm.check_mask(mask, m)
                except InputError as e:          # names the mask file; the photo is known again as an unreadable one
                    not_added.append({"image": str(p), "reason": str(e), "file": os.path.abspath(p)})
                    unread_sha1[str(p)] = digest
                    given[real] = odd_sha1[digest] = str(p)
                    if digest in sha1_unregistered:     # a model photo that did not register: this try's entry stands
                        refused_again.add(sha1_unregistered[digest])
                    continue
            old = sha1_unregistered.get(digest)
            if old is not None and (mask is None or old in masked_before):
                name = old                       # its first try's features serve (masked as they were)
                retry.add(old)
            else:                                # a mask it did not have: extracted again, as a new image
                name = _unique_name(plain, taken | set(metas), batch)
                if old is not None:
                    superseded.add(old)
            if relink is not None and relink not in relinked:
                relinked.append(relink)
                logger.warning("%s: not the photo the model holds as %s (other bytes at its path, taken at another "
                               "time: a re-used name?): added as %s; the model's images/%s now links to it",
                               p, relink, name, relink)
            metas[name] = m
            given[real] = name
            given_sha1[digest] = name
            shown_as[real] = shown_sha1[digest] = str(p)
            if picture is not None:
                given_picture[picture] = str(p)
                new_pictures[name] = picture
        if not metas:
            raise InputError(f"add-photos: none of the {len(not_added)} new photos can be added: "
                             + "; ".join(f"{a['image']}: {a['reason']}" for a in not_added[:SHOWN_REFUSED])
                             + (f"; and {len(not_added) - SHOWN_REFUSED} more" if len(not_added) > SHOWN_REFUSED
                                else ""))
        if mask_dir is not None and not any_mask:
            first = next(iter(metas.values())).path.name
            raise InputError(f"--masks {mask_dir}: no mask of any new photo (the mask of {first} is "
                             f"{Path(mask_dir) / (first + '.png')})")
        for name, m in metas.items():
            dst = image_dir / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            if dst.is_symlink() or dst.exists():
                dst.unlink()
            dst.symlink_to(m.path.resolve())
        opts = extraction_options(report, seed=seed, num_threads=num_threads)
        db = pycolmap.Database.open(str(db_path))
        keys = model_device_keys(db, image_dir, known_sha1)
        # a photo tried again keeps its camera, features and pose prior from its first try
        cam_of = {n: db.read_image(id_of[n]).camera_id if n in retry else _camera_for(m, db, keys)
                  for n, m in metas.items()}
        db.close()
        # GPS pose priors in the frame the model's own are in; a model without any gets one origin
        # for all new photos (the first group's), kept for the next additions
        og = report.get("pose_prior_origin") or georef.get("origin")
        prior_origin = EnuOrigin(**og) if og else None
        for cam_id in {c for n, c in cam_of.items() if n not in retry}:
            group = [n for n, c in cam_of.items() if c == cam_id and n not in retry]
            mask_of = {n: masks[os.path.realpath(metas[n].path)] for n in group
                       if os.path.realpath(metas[n].path) in masks}
            scan = sfm.PhotoScan(image_dir, tuple(metas[n] for n in group), tuple(group), (), (), tuple(group),
                                 tuple(mask_of.items()))
            if cam_id is None:
                prior_origin = sfm.extract(db_path, image_dir, scan, group, opts, prior_origin=prior_origin) or prior_origin
            else:
                ro = pycolmap.ImageReaderOptions()
                ro.existing_camera_id = cam_id
                mask_root = sfm.link_masks(scan, group, work)
                if mask_root is not None:
                    ro.mask_path = str(mask_root)
                eo = pycolmap.FeatureExtractionOptions()
                eo.max_image_size = opts.max_image_size
                eo.sift.max_num_features = opts.max_num_features
                eo.sift.first_octave = opts.first_octave
                eo.num_threads = opts.num_threads
                with colmap_progress("extract (photos)", kind="extract", total=len(group), work=work):
                    pycolmap.extract_features(db_path, image_dir, image_names=group,
                                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro,
                                              extraction_options=eo)
                prior_origin = sfm.set_priors(db_path, scan, group, prior_origin) or prior_origin
        if prior_origin is not None and not og:
            report["pose_prior_origin"] = prior_origin.to_dict()
        stages.done()

        stages.start("match")
        db = pycolmap.Database.open(str(db_path))
        ids = {i.name: i.image_id for i in db.read_all_images()}
        db.close()
        reg_ids = sorted(rec.reg_image_ids())
        centre = {i: rec.images[i].projection_center() for i in reg_ids}
        origin = EnuOrigin(**georef["origin"]) if georef.get("method") in ("gps", "gcp") and georef.get("origin") else None
        # the new photos' GPS chooses their neighbours and judges where they land only where the
        # model's own photos lie near their fixes (a survey's frame and the photos' GPS may not agree)
        gps_origin = origin
        if origin is not None:
            far, checked = _gps_off_model(rec, origin, listed, image_dir, gps_check_m)
            if checked and far > checked / 2:
                logger.warning("%d of %d registered photos lie more than %.0f m (horizontally) from their GPS fix: "
                               "the model's frame is not their GPS's, so new photos' GPS neither chooses their "
                               "neighbours nor is checked against them", far, checked, gps_check_m)
                gps_origin = None
        # the new photos' fixes, where they can be used: three or more all at one spot (within
        # 1 m, as reconstruct judges "identical GPS") are one fix copied onto every photo, not
        # where each was taken: they neither choose neighbours nor are checked (all 3 photos of a
        # walk given 05.jpg's fix failed to register; with no GPS at all, by retrieval, 3/3)
        use_gps = {n for n, m in metas.items() if m.has_gps}
        fixed = sfm.PhotoScan(image_dir, tuple(metas[n] for n in sorted(use_gps)), tuple(sorted(use_gps)), (), (), ())
        if len(use_gps) >= 3 and sfm.gps_spread_m(fixed) <= GPS_ONE_SPOT_M:
            logger.warning("the GPS fixes of all %d new photos lie within %.0f m of each other (one fix copied onto "
                           "every photo?): not used to choose their neighbours nor checked against where they land",
                           len(use_gps), GPS_ONE_SPOT_M)
            use_gps = set()
        need_retrieval = []
        ranked: dict[str, list[str]] = {}    # new photo → registered photos, nearest / most alike first
        how: dict[str, str] = {}
        turned_away: set[str] = set()        # new photos whose GPS is of another place
        for n, m in metas.items():
            if n not in ids:
                continue
            if gps_origin is not None and n in use_gps:
                e = origin.to_enu([[m.lat_deg, m.lon_deg, m.alt_m if m.alt_m is not None else origin.alt_m]])[0]
                d = sorted(reg_ids, key=lambda i: float(np.linalg.norm(centre[i][:2] - e[:2])))
                how[n] = "gps"
                if np.linalg.norm(centre[d[0]][:2] - e[:2]) > 5000:
                    not_added.append({"image": n, "reason": "GPS fix is more than 5 km from every registered photo "
                                                            "(another place?)"})
                    turned_away.add(n)
                    continue
                ranked[n] = [rec.images[i].name for i in d[:neighbors]]
            else:
                need_retrieval.append(ids[n])
        half = max(1, (neighbors + 1) // 2)
        first = {n: half for n in ranked}       # how many of each list are matched at once
        if need_retrieval:
            inv = {v: k for k, v in ids.items()}
            if len(reg_ids) <= 3 * neighbors:   # small model: matching against all of it is cheap and surest
                nb, label = {q: reg_ids for q in need_retrieval}, "all_registered"
            else:
                nb, label = retrieval_neighbours(db_path, need_retrieval, reg_ids, neighbors), "retrieval"
            for q, lst in nb.items():
                how[inv[q]] = label
                ranked[inv[q]] = [rec.images[i].name for i in lst]
                first[inv[q]] = len(lst) if label == "all_registered" else half
        # new photos taken together see each other: the new part of the site is triangulated
        # from them. Each is paired with its nearest new photos by GPS, else with the next ones
        # in name (capture) order.
        # a photo turned away (GPS of another place) is matched with nothing, so the mapper
        # cannot take it in behind the report's back
        names_new = [n for n in metas if n in ids and n not in turned_away]
        pos = {n: origin.to_enu([[metas[n].lat_deg, metas[n].lon_deg, origin.alt_m]])[0] for n in names_new
               if gps_origin is not None and n in use_gps}
        pairs: set[tuple[str, str]] = set()
        for i, a in enumerate(names_new):
            if a in pos:
                near = sorted((b for b in pos if b != a), key=lambda b: float(np.linalg.norm(pos[a] - pos[b])))
                pairs |= {tuple(sorted((a, b))) for b in near[:new_neighbors]}
            pairs |= {tuple(sorted((a, b))) for b in names_new[i + 1:i + 1 + new_neighbors]}
        # registered photos nearest first: the first half of each list now, the rest only where
        # all of the first half still overlaps (≥ widen_min_inliers verified matches each). On a
        # walk that leaves the modelled part of the site, farther old photos share nothing and
        # matching them is wasted (Lund 19+10: 84 → 60 pairs, same 10/10 added).
        pairs |= {(n, o) for n, lst in ranked.items() for o in lst[:first[n]]}
        mo, vo = sfm.matching_options(opts)
        sfm.match_pairs(db_path, sorted(pairs), work / "pairs-added.txt", mo, vo)
        db = pycolmap.Database.open(str(db_path))
        try:
            wide = {n for n, lst in ranked.items() if len(lst) > first[n]
                    and all(_num_inliers(db, ids[n], ids[o]) >= widen_min_inliers for o in lst[:first[n]])}
        finally:
            db.close()
        widened = {(n, o) for n in wide for o in ranked[n][first[n]:]}
        sfm.match_pairs(db_path, sorted(widened), work / "pairs-added.txt", mo, vo)
        pairs_matched = {"first": len(pairs), "widened": len(widened), "photos_widened": len(wide)}
        stages.done()

        stages.start("map")
        # the model's cameras (those of its registered photos) keep their calibration (focal,
        # distortion) as the model has them; a new camera without an EXIF focal starts from a guess,
        # and only then is the focal refined (as ``reconstruct`` does), on the new cameras alone. A
        # camera only unregistered photos have is a new one (a photo tried again may be its own).
        old_cameras = {int(rec.images[i].camera_id) for i in rec.reg_image_ids()}
        guessed = any((cam_of[n] is None or cam_of[n] not in old_cameras) and m.focal_px is None
                      for n, m in metas.items())
        mopts = sfm.mapper_options(opts, refine_focal=guessed)
        mopts.constant_cameras = old_cameras
        mopts.mapper.constant_cameras = old_cameras
        mopts.fix_existing_frames = True
        mopts.mapper.fix_existing_frames = True
        mopts.multiple_models = False
        # the mapper sees the model's photos, this batch, and the unregistered ones the model still
        # lists; not an old image of a photo tried again as a new one, nor one an earlier version
        # left behind that way (it could register them as second copies of their photos)
        listed_unreg = {u.get("image") for u in report.get("unregistered", [])}
        mopts.image_names = sorted(registered | set(metas) | ((listed_unreg & set(ids)) - superseded))
        # old cameras are fixed: no periodic global BA over the whole model, only the final one
        mopts.ba_global_frames_ratio = 1e6
        mopts.ba_global_points_ratio = 1e6
        mopts.ba_global_frames_freq = 1_000_000
        mopts.ba_global_points_freq = 1_000_000_000
        recs = sfm.map_incremental(db_path, image_dir, work / "mapper", mopts, n_images=len(metas),
                                   input_path=work / "sparse")
        if not recs:
            raise InputError(f"{model_dir}: the mapper could not continue the model")
        new_rec = max(recs.values(), key=lambda r: r.num_reg_images())
        if new_rec.num_points3D() == 0:      # every point dropped: the model's cameras are not as modelled
            raise InputError(f"{model_dir}: the continued model holds no points (the model's sparse/ "
                             "and database.db do not agree: a damaged model?); the model is unchanged")
        shutil.rmtree(work / "mapper", ignore_errors=True)
        stages.done()

        stages.start("export")
        reg_names = {new_rec.images[i].name: i for i in new_rec.reg_image_ids()}
        added = []
        misregistered: set[str] = set()      # registered far from their GPS fix, and taken out again
        for n, m in metas.items():
            if n in reg_names and n in turned_away:     # never matched; should it come in anyway, out
                new_rec.deregister_frame(new_rec.images[reg_names.pop(n)].frame_id)
            if n in turned_away:
                continue
            if n not in reg_names:
                continue
            img = new_rec.images[reg_names[n]]
            if gps_origin is not None and n in use_gps:
                e = origin.to_enu([[m.lat_deg, m.lon_deg, m.alt_m if m.alt_m is not None else origin.alt_m]])[0]
                err = float(np.linalg.norm(img.projection_center()[:2] - e[:2]))
                if err > gps_check_m:
                    new_rec.deregister_frame(img.frame_id)
                    misregistered.add(n)
                    not_added.append({"image": n, "reason": f"registered {err:.0f} m from its GPS fix: "
                                                            "taken as a mis-registration and removed"})
                    continue
            added.append({"image": n, "file": str(m.path), "neighbours_by": how.get(n), "points_observed": img.num_points3D})
        added_names = {a["image"] for a in added}
        left = [n for n in metas if n not in added_names and n not in turned_away | misregistered]
        if left:
            for n, r in sfm.explain_unregistered(db_path, new_rec, left, []):
                not_added.append({"image": n, "reason": r})
        # photos of the original run that the continued mapper registered as well
        old_unreg = {u["image"] for u in report.get("unregistered", [])}
        also = sorted((old_unreg - retry) & set(reg_names))
        unchanged = not added and not also
        if unchanged:
            # nothing new registered: the model's geometry stays as it was, byte for byte (the
            # copy's sparse/, PLY and LAS; the continued mapper's last adjustment and
            # retriangulation would still have moved its points)
            new_rec = rec
        else:
            sparse = work / "sparse"
            shutil.rmtree(sparse)
            sparse.mkdir()
            new_rec.write_binary(str(sparse))
            xyz, rgb, _ = export.point_arrays(new_rec)
            export.write_ply(work / "points.ply", xyz, rgb)
        if origin is not None and not unchanged:
            report["las_crs"] = export.write_las(   # in the CRS the model's LAS was first written in
                work / "points.las", xyz, rgb, origin,
                (report.get("las_crs") or {}).get("z")
                or (export.GCP_HEIGHT if georef.get("method") == "gcp" else export.GPS_HEIGHT),
                export.las_crs_for(origin, (report.get("las_crs") or {}).get("srs")))
        # old photos keep their entries' file, date, GPS and thumbnail (their files may have
        # moved since); photos of the first run registered only now are read again
        if listed is None:           # missing or unreadable: written anew, from the photos alone
            logger.warning("%s/cameras.json: missing or unreadable; written anew", model_dir)
        before = listed or {}
        all_metas = {}
        for i in new_rec.reg_image_ids():
            nm = new_rec.images[i].name
            if nm in metas:
                all_metas[nm] = metas[nm]
            elif nm not in before:
                try:
                    all_metas[nm] = read_photo_meta(Path(os.path.realpath(image_dir / nm)))
                except FormatError:
                    pass
        frame = "enu" if origin is not None else "sfm"
        # each photo's distance from its GPS fix, as reconstruct gives it (horizontal on control
        # points, and where no fix of the model had an altitude: its heights are relative, so a new
        # photo's altitude is of another datum); the old cameras did not move, so theirs stand
        horizontal = georef.get("method") == "gcp" or heights_relative(report, georef)
        gps_res = export.gps_residuals_m(new_rec, all_metas, origin, horizontal=horizontal) if origin else {}
        for a in added:
            a["gps_residual_m"] = gps_res.get(a["image"])
        # the new photos' RTK solutions, and their fixes far from their camera, join the model's
        rtk = rtk_summary(metas, {a["image"]: a["gps_residual_m"] for a in added},
                          georef.get("gps_threshold_m") if georef.get("method") == "gps" else None,
                          report.get("gps_rtk"))
        if rtk is not None:
            report["gps_rtk"] = rtk
        cams = export.camera_entries(new_rec, all_metas, frame=frame, thumbs_dir=work / "thumbs", model_dir=work,
                                     gps_residual_m=gps_res)
        for e in cams:
            if e["image"] in before and e["image"] not in metas:
                e.update({k: before[e["image"]].get(k) for k in ("file", "capture_time", "gps", "thumbnail",
                                                                  "thumbnail_shown", "exif_orientation",
                                                                  "gps_residual_m")})
        export.write_json(work / "cameras.json", {"frame": frame, "origin": georef.get("origin"),
                                                  "gps_residual": ("horizontal" if horizontal else "3d") if gps_res else None,
                                                  "images": cams})
        stages.done()
        for a in not_added:              # photos that got a name in the model: their file too
            if a["image"] in metas:
                a["file"] = str(metas[a["image"]].path)
        seconds_total = round(time.perf_counter() - t0, 3)
        add_report = {"added": added, "not_added": not_added, "also_registered_from_before": also,
                      "relinked_photos": relinked,
                      "masked_photos": sorted(n for n, m in metas.items()
                                              if n not in retry and os.path.realpath(m.path) in masks),
                      "pairs_matched": pairs_matched,
                      "extraction": {"max_num_features": opts.max_num_features, "max_image_size": opts.max_image_size,
                                     "first_octave": opts.first_octave},
                      "seconds_per_stage": seconds, "seconds_total": seconds_total,
                      "peak_memory_mb": round(peak_memory_mb(), 1), **export.model_stats(new_rec)}
        report.update(export.model_stats(new_rec))
        # photos that failed to register before and are given again (by their bytes): counted
        # once, and their earlier entry gives way to this try's (under the name they have now)
        retried = {n for n, d in known_sha1.items() if n not in registered and d in given_sha1}
        # an old entry gives way to this try's where its photo was given again: an unreadable one
        # known again by its file (``_Unread``), one of the model's by its bytes (also when refused
        # now for its mask); the count drops by the entries that go, so a photo is counted once
        # even where an earlier refusal's entry stood for it
        unread_entries = unread_before.indices
        again = retried | refused_again
        old_unreg = report.get("unregistered", [])
        superseded = {i for i, u in enumerate(old_unreg)
                      if (i in tried_again if i in unread_entries else u["image"] in again)}
        report["images_total"] = int(report.get("images_total", 0)) + n_images - len(superseded)
        report["photo_sha1"] = {n: d for n, d in known_sha1.items() if n not in retried} | {
            n: d for d, n in given_sha1.items()}
        report["photo_picture_sha1"] = {n: d for n, d in known_picture.items() if n not in retried} | new_pictures
        # photos of this batch that were tried and not added; files that are no photo, or photos
        # the model already has, stay in this batch's not_added only
        report["unregistered"] = [u for i, u in enumerate(old_unreg) if i not in superseded
                                  and (i in unread_entries or u["image"] not in reg_names)] + [
            {"image": a["image"], "reason": a["reason"], **({"file": a["file"]} if "file" in a else {}),
             **({"sha1": unread_sha1[a["image"]]} if a["image"] in unread_sha1 else {})}
            for a in not_added if not a.get("skipped")]
        for key, has in (("photos_without_exif", lambda m: m.has_exif), ("photos_without_gps", lambda m: m.has_gps)):
            report[key] = [n for n in report.get(key, []) if n not in retried] + [n for n, m in metas.items() if not has(m)]
        # (a photo tried again has the features, so the mask, of its first try)
        report["masked_photos"] = sorted((set(report.get("masked_photos", [])) - (retried - retry))
                                         | set(add_report["masked_photos"]))
        if relinked:
            report["relinked_photos"] = sorted(set(report.get("relinked_photos", [])) | set(relinked))
        report.setdefault("additions", []).append({"batch": batch, "added": [a["image"] for a in added],
                                                   "not_added": len(not_added), "seconds_per_stage": dict(seconds),
                                                   "seconds_total": seconds_total})
        export.write_json(work / "report.json", report)
        replace_dir(work, model_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    finally:
        stages.close()
    return AddPhotosResult(model_dir, add_report)
