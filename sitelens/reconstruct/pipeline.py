"""``reconstruct``: a folder of photos → a geo-registered model folder, built in a temp folder.

MODEL/ layout (docs in sitelens/reconstruct/__init__.py):
  sparse/        COLMAP binary model (cameras.bin, images.bin, points3D.bin) in ENU metres
                 when geo-registered, else in the SfM frame; opens in COLMAP's GUI
  database.db    the COLMAP database (features, matches): add-photos continues from it
  images/        symlinks to the photos under their relative names
  masks/         (only with masks) COLMAP's NAME.png per photo: links to the masks given, all
                 white for the photos without one
  points.ply     coloured points (same frame as sparse/); points.las (only when geo-registered:
                 WGS 84 / UTM, or the control points' projected survey CRS, its CRS in the
                 header; report.json las_crs says which, and which height)
  cameras.json   per registered image: file, capture time, pose, intrinsics, thumbnail
  georef.json    site origin (WGS84) and the similarity enu_from_sfm with residuals; with --gcp
                 also the control points' bundle adjustment (gcp_in_ba, gcp_ba: residuals before/after)
  report.json    counts, errors, georegistration, seconds per stage, unregistered photos + reasons
"""
from __future__ import annotations

import dataclasses
import logging
import os
import resource
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from sitelens.errors import FormatError, InputError
from sitelens.io.exif import PhotoMeta, plausible_focal
from sitelens.jsonio import read_json
from sitelens.outdir import check_free_space, check_inputs_outside, check_out_dir, is_os_litter, replace_dir, work_dir, writes_folder
from sitelens.reconstruct import export, sfm
from sitelens.reconstruct.gcp import (GcpSet, adjust_to_gcps, check_enough_seen, check_images, check_near_photos,
                                     check_point_residuals, load_gcp, register_to_gcp, resolve_photos,
                                     with_folder_spelling, with_image_names)
from sitelens.reconstruct.georegister import GeoRegistration, folded_note, none_registration, register_to_gps

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReconstructResult:
    """What a run produced. report: the dict written to MODEL/report.json."""

    model_dir: Path
    report: dict
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def images_registered(self) -> int:
        return int(self.report["images_registered"])


class Stages:
    """Times stages and shows one progress bar over them (stderr), labelled with the command."""

    def __init__(self, names: list[str], label: str = "reconstruct"):
        self.bar = tqdm(total=len(names), desc=label, unit="stage", disable=None)
        self.label = label
        self.seconds: dict[str, float] = {}
        self._t = 0.0
        self._name = ""

    def start(self, name: str) -> None:
        self.bar.set_description(f"{self.label}: {name}")
        logger.info("stage %s", name)
        self._name, self._t = name, time.perf_counter()

    def done(self) -> None:
        self.seconds[self._name] = round(time.perf_counter() - self._t, 3)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def peak_memory_mb() -> float:
    """Peak resident memory of this process (MiB; Linux ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


GPS_THRESHOLD_M = 15.0     # GPS alignment's RANSAC inlier distance for consumer GPS (m)
RTK_MIN_THRESHOLD_M = 0.5  # ... and the least for an RTK drone's fixes (m): the model's own error stays below it
#: mis-registration limits (``misregistration_limits_m``): this many times the GPS fit's inlier
#: distance, at least this many times the photo's own fix σ; without a GPS fit (control
#: points) a fixed distance (m)
MISREG_THRESHOLD_FACTOR, MISREG_SIGMAS, MISREG_GCP_M = 2.0, 6.0, 50.0
#: a photo registered again this close (m) to where it was first is where its vision puts it
REREG_AGREE_M = 3.0
MIN_MODEL_POINTS = 10      # fewer 3-D points than this: a degenerate start, not a model
#: verified matches with a registered photo that make an unregistered one "strongly linked": the
#: mapping is tried again from a looser initial pair while such a photo stays out
STRONG_LINK_INLIERS = 100



def added_elsewhere(model_dir: Path, photos_dir: Path) -> list[str]:
    """The files of the photos that add-photos added to the model at model_dir (report.json's
    "additions") that lie outside photos_dir: a new model of photos_dir in its place leaves them
    out. [] for no model there, or one whose report cannot be read."""
    if not sfm.is_model_dir(model_dir):
        return []
    try:
        report = read_json(model_dir / "report.json", "model report")
        names = [n for a in report.get("additions") or [] for n in a.get("added") or []]
    except (FormatError, AttributeError, TypeError):
        return []
    root = Path(os.path.realpath(photos_dir))
    out = []
    for n in names:
        if not isinstance(n, str):
            continue
        real = Path(os.path.realpath(model_dir / "images" / n))
        if real != root and root not in real.parents:
            out.append(str(real))
    return out


def check_better_than_nothing(report: dict, model_dir: Path, n_photos: int) -> None:
    """A model that registered fewer than half of ``n_photos`` does not replace a model already
    at model_dir that registered more (a run gone wrong, e.g. on a weak start, must not cost a
    good model): InputError with the first reasons; with no model there, or a poorer one, it is
    written, with a warning."""
    n_reg = int(report["images_registered"])
    if n_reg >= 0.5 * n_photos:
        return
    why = "; ".join(f"{u['image']}: {u['reason']}" for u in report.get("unregistered", [])[:2])
    if sfm.is_model_dir(model_dir):
        try:
            before = int(read_json(model_dir / "report.json", "model report").get("images_registered", 0))
        except (FormatError, AttributeError, TypeError, ValueError):
            before = 0                    # unreadable: no good model to keep
        if n_reg < before:
            raise InputError(f"only {n_reg} of {n_photos} photos registered ({why}); the model already in "
                             f"{model_dir} ({before} photos) is kept as it was: run again with another --out "
                             "to keep such a result")
    logger.warning("only %d of %d photos registered (%s)", n_reg, n_photos, why)


# what a model folder holds that sitelens wrote: reconstruct and add-photos, and `sitelens progress`
MODEL_ENTRIES = frozenset({"report.json", "georef.json", "database.db", "sparse", "images", "masks", "thumbs",
                           "points.ply", "points.las", "cameras.json", "progress",
                           "database.db-wal", "database.db-shm", "database.db-journal"})   # SQLite's, when opened


def check_replaceable_model(model_dir: Path, inputs: dict[str, Path | None], *, warn: bool = True) -> None:
    """A model folder that a new model is to replace must hold nothing else of the user's:
    InputError naming the inputs (``--gcp``, ``--masks``) that lie inside it, or the entries
    sitelens did not write, which the swap would delete (a file browser's litter aside:
    ``outdir.is_os_litter``). Its ``progress/`` (the old model's) goes with it, with a warning."""
    model_dir = Path(model_dir)
    if not sfm.is_model_dir(model_dir):
        return
    check_inputs_outside(model_dir, inputs, "the model folder")
    foreign = sorted(e.name for e in model_dir.iterdir()          # .progress.*: a progress run's lock
                     if e.name not in MODEL_ENTRIES and not is_os_litter(e.name)   # or temp folder
                     and not e.name.startswith(".progress."))
    if foreign:
        shown = ", ".join(foreign[:4]) + (f" and {len(foreign) - 4} more" if len(foreign) > 4 else "")
        raise InputError(f"{model_dir}: holds {shown}, which sitelens did not write and the new model would "
                         "delete: move them out, or give another --out")
    if warn and (model_dir / "progress").exists():
        logger.warning("%s/progress: the old model's progress results go with it when the new model replaces "
                       "it; run `sitelens progress` again then", model_dir)


def rtk_sigmas_h_m(scan: sfm.PhotoScan) -> list[float]:
    """The horizontal σ's (m) of the RTK drone fixes (fixed or float solution, stated σ) when
    they are most of the set's GPS fixes; [] otherwise."""
    rtk = [sfm.gps_sigmas_m(m)[0] for m in scan.photos if m.has_gps and m.gps_rtk in ("fixed", "float")
           and m.gps_accuracy_m is not None]
    return rtk if len(rtk) * 2 > sum(m.has_gps for m in scan.photos) else []


def gps_threshold_for(rtk: list[float]) -> float:
    """The GPS alignment's RANSAC inlier distance (m) when none is given: 15 m for consumer
    GPS; for a set whose fixes are mostly an RTK drone's (``rtk``: ``rtk_sigmas_h_m``) ten
    times their median σ, at least ``RTK_MIN_THRESHOLD_M`` (a wrong fix metres off would
    otherwise be taken in among centimetre ones)."""
    return float(np.clip(10.0 * np.median(rtk), RTK_MIN_THRESHOLD_M, GPS_THRESHOLD_M)) if rtk else GPS_THRESHOLD_M


def rtk_summary(metas: dict[str, PhotoMeta], residuals_m: dict[str, float], threshold_m: float | None,
                before: dict | None = None) -> dict | None:
    """An RTK drone's fixes in the model (report.json "gps_rtk"): how many photos of ``metas``
    (name → meta) had each solution (DJI XMP RtkFlag: fixed, float, single, none), and the fixed
    or float ones lying farther than ``threshold_m`` (the GPS fit's inlier distance; None: not
    checked, as on control points) from their aligned camera (``residuals_m``, m) as
    ``suspect_fixes`` (image, solution, distance m, stated σ m): a false fix (multipath near
    structures) or a bad registration; they took no part in the fit. ``before``: the model's
    summary so far (add-photos), which these photos are added to. None when no photo states an
    RTK solution."""
    solutions = Counter((before or {}).get("solutions") or {})
    solutions.update(m.gps_rtk for m in metas.values() if m.has_gps and m.gps_rtk)
    if not solutions:
        return None
    suspect = list((before or {}).get("suspect_fixes") or [])
    new = []
    if threshold_m is not None:
        for n, r in sorted(residuals_m.items()):
            m = metas.get(n)
            if m is not None and m.gps_rtk in ("fixed", "float") and r is not None and r > threshold_m:
                new.append({"image": n, "solution": m.gps_rtk, "distance_m": round(float(r), 3),
                            "stated_sigma_m": m.gps_accuracy_m})
    if new:
        logger.warning("%d RTK %s fixes lie more than %.2f m from their camera (false fixes?): %s", len(new),
                       "/".join(sorted({x["solution"] for x in new})), threshold_m,
                       ", ".join(f"{x['image']} {x['distance_m']:.2f} m" for x in new[:5]))
    return {"solutions": dict(sorted(solutions.items())), "suspect_fixes": suspect + new}


def _georegister(rec: pycolmap.Reconstruction, scan: sfm.PhotoScan, gcp: GcpSet | None,
                 gps_threshold_m: float | None) -> GeoRegistration:
    fixes = {n: (m.lat_deg, m.lon_deg, m.alt_m) for n, m in zip(scan.names, scan.photos) if m.has_gps}
    turns = {n: m.orientation for n, m in zip(scan.names, scan.photos)}
    if gcp is not None:
        geo = register_to_gcp(rec, gcp, known_images=set(scan.names), orientations=turns)
        if geo.method == "none":   # asked for control points: never fall back quietly
            raise InputError(f"{geo.reason}; no model written (without --gcp the photos' GPS would be used)")
        # the photos' GPS, in the control points' ENU frame, still tells a mis-registered photo
        # (``_recheck_gps``); heights missing from EXIF are taken at the site origin's
        lla = [[la, lo, geo.origin.alt_m if al is None else al] for la, lo, al in fixes.values()]
        enu = geo.origin.to_enu(np.array(lla)) if lla else []
        return dataclasses.replace(geo, fixes_enu=dict(zip(fixes, enu)))
    if not fixes:
        return none_registration("no photo carries EXIF GPS and no gcp.json was given")
    stated = [m.gps_accuracy_m for m in scan.photos if m.has_gps and m.gps_accuracy_m is not None]
    rtk = rtk_sigmas_h_m(scan)
    geo = register_to_gps(rec, fixes, threshold_m=gps_threshold_for(rtk) if gps_threshold_m is None else gps_threshold_m,
                          gps_sigma_m=float(np.median(stated)) if stated else sfm.GPS_SIGMA_H_M,
                          orientations=turns)
    return dataclasses.replace(geo, gps_noise_source="rtk" if rtk else "exif" if stated else "assumed")


def _free_guessed_focals(work: Path, db: Path, image_dir: Path, outcome: sfm.MappingOutcome, names: list[str],
                         guessed: set[str], options: pycolmap.IncrementalPipelineOptions) -> sfm.MappingOutcome:
    """A few photos whose focal is a guess (``guessed``: no EXIF focal, 1.2 × the longer side)
    in a set mapped with the focal held: one bundle adjustment of the model with the focal and
    distortion of their cameras free and every other camera's intrinsics constant; then, when
    photos are left unregistered, the mapper continued from it (``options``) to take them in.
    A guess in the initial pair was never corrected, and cost neighbours their registration
    (a PNG without EXIF among 8 phone photos: 768 px held against 622 px, 7/8 registered; freed:
    650 px, 8/8). Intrinsics the adjustment makes implausible (COLMAP's bogus-parameter test, or
    a focal no lens has: ``exif.plausible_focal``, a 35 mm equivalent under 6 mm, as one photo's
    tracks gave a PNG among five Lund photos: 147 → 165 px on 1024 px, the lens ~900, and the
    model folded to fit it) leave the model as it was. The outcome for all ``names``; the
    adjusted model alone when the mapper registers fewer from it."""
    rec = outcome.reconstruction
    cams = {rec.images[i].camera_id for i in rec.reg_image_ids() if rec.images[i].name in guessed}
    if not cams:
        return outcome
    before = {c: float(rec.cameras[c].mean_focal_length()) for c in cams}
    kept = pycolmap.Reconstruction(rec)
    cfg = pycolmap.BundleAdjustmentConfig()
    for i in rec.reg_image_ids():
        cfg.add_image(i)
    for c in rec.cameras:
        if c not in cams:
            cfg.set_constant_cam_intrinsics(c)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    pycolmap.create_default_bundle_adjuster(sfm.ba_options(refine_focal=True), cfg, rec).solve()
    bogus = [c for c in cams if _implausible_intrinsics(rec.cameras[c], options)]
    if bogus:        # too few observations to tell the focal: the guess stands, as COLMAP would keep it
        logger.warning("freeing the guessed focal of camera %s gave implausible intrinsics (%s); the guess is kept",
                       ", ".join(map(str, bogus)),
                       "; ".join(f"{rec.cameras[c].model.name} " + ", ".join(f"{v:.3g}" for v in rec.cameras[c].params)
                                 for c in bogus))
        return dataclasses.replace(outcome, reconstruction=kept)
    logger.info("guessed focals freed: %s", ", ".join(f"camera {c} {before[c]:.0f} → "
                                                    f"{rec.cameras[c].mean_focal_length():.0f} px" for c in sorted(cams)))
    reg = {rec.images[i].name for i in rec.reg_image_ids()}
    if reg >= set(names):
        return dataclasses.replace(outcome, reconstruction=rec)
    # the guess had its tracks filtered out: triangulated again (the intrinsics as they are now)
    # before the photos it cost their pose are tried again
    rec = pycolmap.triangulate_points(rec, db, image_dir, work / "guessed-tri", clear_points=False,
                                      options=options, refine_intrinsics=False)
    shutil.rmtree(work / "guessed-tri", ignore_errors=True)
    src = work / "guessed-in"
    src.mkdir()
    rec.write_binary(str(src))
    options.multiple_models = False
    options.image_names = sorted(reg) + [n for n in names if n not in reg]
    recs = sfm.map_incremental(db, image_dir, work / "guessed-out", options, n_images=len(names) - len(reg),
                               input_path=src)
    shutil.rmtree(src, ignore_errors=True)
    shutil.rmtree(work / "guessed-out", ignore_errors=True)
    got = sfm.keep_largest(db, recs, names) if recs else None
    if got is None or got.reconstruction is None or got.reconstruction.num_reg_images() < len(reg):
        return dataclasses.replace(outcome, reconstruction=rec)
    return got


def _implausible_intrinsics(cam: pycolmap.Camera, options: pycolmap.IncrementalPipelineOptions) -> bool:
    """COLMAP's bogus-parameter test (focal ratio, distortion) of the mapper's options, or a focal
    (px) no lens has on a photo of that size (``exif.plausible_focal``: 35 mm equivalent 6–2000 mm)."""
    m = options.mapper
    return (cam.has_bogus_params(m.min_focal_length_ratio, m.max_focal_length_ratio, m.max_extra_param)
            or not plausible_focal(float(cam.mean_focal_length()), max(int(cam.width), int(cam.height))))


def misregistration_limits_m(geo: GeoRegistration, sigma_h_m: dict[str, float]) -> dict[str, float]:
    """How far (m) each photo's aligned camera may lie from its GPS fix before it is taken for a
    mis-registration (``_recheck_gps``): ``MISREG_THRESHOLD_FACTOR`` × the GPS fit's inlier
    distance (``geo.threshold_m``: 15 m for consumer GPS → 30 m; an RTK set's 0.5 m → 1 m),
    and never below ``MISREG_SIGMAS`` × the photo's own fix σ (``sigma_h_m``, name → m: a phone
    stating 10 m is trusted to 60 m; a consumer fix of an RTK set keeps its 30 m).
    ``MISREG_GCP_M`` where the fit has no GPS threshold (control points)."""
    base = MISREG_THRESHOLD_FACTOR * geo.threshold_m if geo.threshold_m is not None else MISREG_GCP_M
    return {n: max(base, MISREG_SIGMAS * sigma_h_m.get(n, sfm.GPS_SIGMA_H_M)) for n in geo.fixes_enu}


def _recheck_gps(work: Path, db: Path, image_dir: Path, rec: pycolmap.Reconstruction, geo: GeoRegistration,
                 options: sfm.SfmOptions, sigma_h_m: dict[str, float] | None = None
                 ) -> tuple[pycolmap.Reconstruction, GeoRegistration, list[tuple[str, str]]]:
    """Photos whose aligned camera lies farther from their GPS fix than their limit
    (``misregistration_limits_m``; ``sigma_h_m``: name → the fix's horizontal σ, m) are
    mis-registrations, measured in 3-D where the fix's height agrees with the others' (median,
    within the fit's limit: a nadir photo misplaced along its view is caught), else horizontally
    (a GPS height is often wrong alone: 0 from a phone without a vertical fix, a sign lost; that
    photo stays, an outlier of the GPS fit):
    take them out, let the mapper try them once more with every other camera fixed. Then, per
    photo:

    - registered within its limit of the fix: kept (the first registration was the mistake);
    - registered again where it was the first time (within ``REREG_AGREE_M``, or half its limit
      if less: the vision agrees with itself) AND its fix lies farther than its limit from every
      other registered camera (off the site the others show: a stale or wrong GPS tag, as a fix
      left 1.1 km away by a phone that had not updated it): kept, its GPS fix an outlier of the
      fit (not used in it), with a warning and a note in georegistration;
    - otherwise (placed elsewhere the second time, or a fix among the other cameras that the
      vision puts the photo far from: a flipped camera 43 m off on a repeated facade): removed,
      with that reason.

    Model frame is unchanged. With control points (method "gcp") the photos' GPS is checked the
    same way, in the control points' frame; their residuals (``per_item_residual_m``) stay the
    control points'."""
    if geo.alignment is None or not geo.fixes_enu:
        return rec, geo, []
    limit = misregistration_limits_m(geo, sigma_h_m or {})
    base = min(limit.values())
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    flat = _doubtful_heights(geo, base)
    dist = _gps_residuals(rec, geo, [n for n in geo.fixes_enu if n in by_name], horizontal=flat)
    bad = sorted(n for n, r in dist.items() if r > limit[n])
    if not bad:
        return rec, geo, []
    if geo.method == "gcp" and len(bad) > len(dist) / 2:
        # most photos "far off" is the GPS disagreeing with the survey, not mis-registrations
        logger.warning("%d of %d photos lie more than %.0f m (horizontally) from their GPS fix after alignment "
                       "to the control points: the GPS is not checked against them", len(bad), len(dist), base)
        return rec, geo, []
    first = {n: dist[n] for n in bad}
    first_at = {n: _aligned_centre(geo, by_name[n]) for n in bad}
    logger.warning("%d photos registered far from their GPS fix (%s): trying them again", len(bad),
                   ", ".join(f"{n} {first[n]:.0f} m" for n in bad))
    for n in bad:
        rec.deregister_frame(by_name[n].frame_id)
    src = work / "recheck-in"
    src.mkdir()
    rec.write_binary(str(src))
    mopts = sfm.mapper_options(options, refine_focal=False)
    mopts.fix_existing_frames = True
    mopts.mapper.fix_existing_frames = True
    mopts.multiple_models = False
    mopts.image_names = [rec.images[i].name for i in rec.reg_image_ids()] + bad
    recs = sfm.map_incremental(db, image_dir, work / "recheck-out", mopts, n_images=len(bad), input_path=src)
    if recs:
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
    shutil.rmtree(src, ignore_errors=True)
    shutil.rmtree(work / "recheck-out", ignore_errors=True)
    res = dict(geo.per_item_residual_m)
    removed, wrong_fix = [], []
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    again = _gps_residuals(rec, geo, [n for n in bad if n in by_name], horizontal=flat)
    for n in bad:
        if n not in again:
            removed.append((n, f"registered {first[n]:.0f} m from its GPS fix (mis-registration), "
                               "and could not be registered again"))
            res.pop(n, None)
            continue
        if again[n] <= limit[n]:
            res[n] = _gps_residuals(rec, geo, [n])[n]
            logger.info("%s registered again, %.1f m from its GPS fix", n, again[n])
            continue
        moved = float(np.linalg.norm(_aligned_centre(geo, by_name[n]) - first_at[n]))
        dims = 2 if n in flat else 3
        others = np.array([_aligned_centre(geo, im) for m, im in by_name.items() if m != n]).reshape(-1, 3)
        gap = float(np.linalg.norm(others[:, :dims] - geo.fixes_enu[n][:dims], axis=1).min()) if len(others) else 0.0
        if gps_fix_taken_for_wrong(moved, gap, limit[n]):
            res[n] = _gps_residuals(rec, geo, [n])[n]
            wrong_fix.append(n)
            logger.warning("%s: registered twice at the same spot (%.1f m apart), %.0f m from its GPS fix, which "
                           "lies %.0f m or more from every other camera: its GPS fix is taken for wrong (an outlier, not used "
                           "in the GPS fit) and the photo kept", n, moved, again[n], gap)
            continue
        rec.deregister_frame(by_name.pop(n).frame_id)      # no pose now: not among the others of the next
        removed.append((n, f"registered {first[n]:.0f} m and then {again[n]:.0f} m from its GPS fix "
                           "(mis-registration): removed"))
        res.pop(n, None)
    if geo.method != "gps":            # per_item_residual_m holds the control points' residuals
        return rec, geo, removed
    return rec, after_recheck(geo, res, wrong_fix), removed


def after_recheck(geo: GeoRegistration, res: dict[str, float], wrong_fix: list[str]) -> GeoRegistration:
    """The GPS registration as ``_recheck_gps`` leaves the model: ``res`` (name → m) the GPS
    residuals of the photos still registered (those registered again where they are now),
    ``wrong_fix`` the photos whose fix is taken for wrong. The fit's figures (pairs, inliers,
    residual median and largest inlier) are those photos': a photo removed leaves them, one
    registered again within the fit's distance is an inlier, one whose fix is wrong an outlier
    (with a note). Photos of "another place" (more than 5 km off, never a pair) stay outliers.
    The transform is unchanged."""
    a = geo.alignment
    pairs = [n for n in geo.per_item_residual_m if n in res]
    r = np.array([res[n] for n in pairs], float)
    inl = np.array([n not in wrong_fix for n in pairs], bool)
    if geo.threshold_m is not None:
        inl &= r < geo.threshold_m
    outliers = tuple(o for o in geo.outliers if o not in geo.per_item_residual_m)
    outliers += tuple(n for n, i in zip(pairs, inl) if not i)
    notes = tuple(a.notes)
    if wrong_fix:
        notes += (f"GPS fix taken for wrong (photo registered twice at the same spot, the fix away from every other "
                  f"camera; an outlier): {', '.join(f'{n} {res[n]:.0f} m' for n in wrong_fix)}",)
    a = dataclasses.replace(a, residuals_m=r, inliers=inl, notes=notes)
    return dataclasses.replace(geo, per_item_residual_m={n: res[n] for n in pairs}, outliers=outliers, alignment=a)


def gps_fix_taken_for_wrong(moved_m: float, fix_gap_m: float, limit_m: float) -> bool:
    """Whether a photo registered twice far (> ``limit_m``) from its GPS fix keeps its place and
    loses its fix (``_recheck_gps``): its second registration within ``REREG_AGREE_M`` (or half
    the limit if less) of the first (``moved_m``), and its fix farther than the limit from
    every other registered camera (``fix_gap_m``: off the site). A photo the vision places
    alike twice but whose fix lies among the other cameras is a mis-registration all the same
    (repeated structure fools the mapper the same way each time)."""
    return moved_m <= min(REREG_AGREE_M, limit_m / 2) and fix_gap_m > limit_m


def _aligned_centre(geo: GeoRegistration, image: pycolmap.Image) -> np.ndarray:
    """An image's camera centre in the GPS fit's ENU frame (m), (3,)."""
    return geo.alignment.apply(image.projection_center()[None])[0]


def _doubtful_heights(geo: GeoRegistration, tol_m: float) -> set[str]:
    """Photos whose GPS height lies more than tol_m from the median of all the fixes' heights;
    every photo on control points (whose heights the GPS's need not share)."""
    if geo.method != "gps":
        return set(geo.fixes_enu)
    med = float(np.median([f[2] for f in geo.fixes_enu.values()]))
    return {n for n, f in geo.fixes_enu.items() if abs(f[2] - med) > tol_m}


def _gps_residuals(rec: pycolmap.Reconstruction, geo: GeoRegistration, names: list[str],
                   horizontal: set[str] | None = None) -> dict[str, float]:
    """Distance (m) of each aligned camera from its GPS fix: 3-D when the model was aligned to
    the GPS itself, horizontal when aligned to control points (GPS heights and the survey's
    need not share a datum: orthometric heights, a drone's take-off altitude); given
    ``horizontal``, horizontal for the photos in it and 3-D for the others."""
    fixes = geo.fixes_enu
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    out = {}
    for n in names:
        flat = n in horizontal if horizontal is not None else geo.method != "gps"
        c = geo.alignment.apply(by_name[n].projection_center()[None])[0]
        out[n] = float(np.linalg.norm((c - fixes[n])[:2 if flat else 3]))
    return out


def _gcp_bundle_adjust(rec: pycolmap.Reconstruction, gcp: GcpSet | None, geo: GeoRegistration, geo_doc: dict,
                       refine_focal: bool, in_ba: bool = True) -> tuple[pycolmap.Reconstruction, dict]:
    """rec in ENU after the similarity → (model to write, georegistration dict). With control
    points, their bundle adjustment replaces rec when it is used (``gcp_in_ba``), and
    ``residual_median_m``/``per_item_residual_m`` become the after-adjustment residuals;
    otherwise rec and the similarity's residuals stay, with the reason. Check points
    (``"check": true``) are triangulated in the model that is written: ``check_points``."""
    if geo.method != "gcp" or gcp is None:
        return rec, geo_doc
    if not in_ba:
        return rec, geo_doc | {"gcp_in_ba": False, "gcp_ba": {"used": False, "reason": "not asked (gcp_in_ba=False)"},
                               "check_points": check_point_residuals(rec, gcp)}
    adj = adjust_to_gcps(rec, gcp, geo, refine_focal=refine_focal)
    doc = geo_doc | {"gcp_in_ba": adj.used, "gcp_ba": adj.to_dict()}
    if not adj.used:
        return rec, doc | {"check_points": check_point_residuals(rec, gcp)}
    doc["check_points"] = check_point_residuals(adj.reconstruction, gcp) | {
        "median_similarity_m": check_point_residuals(rec, gcp)["median_m"]}
    after = adj.residual_after_m
    doc |= {"residual_median_m": adj.residual_median_after_m, "residual_max_inlier_m": max(after.values()),
            "per_item_residual_m": after, "per_item_residual_similarity_m": geo_doc["per_item_residual_m"],
            "residual_median_similarity_m": geo_doc["residual_median_m"],
            "notes": list(geo_doc.get("notes", [])) + [
                "control points in the bundle adjustment: the model was adjusted onto them after the "
                "similarity enu_from_sfm, which maps the SfM frame only approximately"]}
    return adj.reconstruction, doc


def write_model(work: Path, rec: pycolmap.Reconstruction, scan: sfm.PhotoScan, geo: GeoRegistration,
                report: dict, *, gcp: GcpSet | None = None, refine_focal: bool = False, gcp_in_ba: bool = True) -> None:
    """Apply the georeference to rec (in place) — with control points (``gcp``), then their bundle
    adjustment on a copy, which is written instead when used — and write sparse/, PLY, LAS,
    cameras.json, georef.json; report["georegistration"] is set to georef.json's content."""
    if geo.alignment is not None:
        rec.transform(geo.alignment.as_sim3d())
    rec, geo_doc = _gcp_bundle_adjust(rec, gcp, geo, geo.to_dict(), refine_focal, gcp_in_ba)
    if gcp is not None:
        geo_doc["gcp_crs"] = gcp.crs
        geo_doc["gcp_skipped_photos"] = list(gcp.skipped_photos)   # named by the file, not in the folder
    report["georegistration"] = geo_doc
    sparse = work / "sparse"
    sparse.mkdir(exist_ok=True)
    rec.write_binary(str(sparse))
    xyz, rgb, _ = export.point_arrays(rec)
    export.write_ply(work / "points.ply", xyz, rgb)
    if geo.method != "none":
        survey = gcp.survey_srs if gcp is not None and geo.method == "gcp" else None
        report["las_crs"] = export.write_las(work / "points.las", xyz, rgb, geo.origin,
                                             export.GCP_HEIGHT if geo.method == "gcp" else
                                             export.RELATIVE_HEIGHT if geo.heights_relative else export.GPS_HEIGHT,
                                             export.las_crs_for(geo.origin, survey))
    metas = dict(zip(scan.names, scan.photos))
    frame = "enu" if geo.method != "none" else "sfm"
    horizontal = geo.method == "gcp"
    res = export.gps_residuals_m(rec, metas, geo.origin, horizontal=horizontal) if geo.method != "none" else {}
    cams = export.camera_entries(rec, metas, frame=frame, thumbs_dir=work / "thumbs", model_dir=work,
                                 gps_residual_m=res)
    export.write_json(work / "cameras.json", {"frame": frame, "origin": geo.origin.to_dict() if geo.origin else None,
                                             "gps_residual": ("horizontal" if horizontal else "3d") if res else None,
                                             "images": cams})
    export.write_json(work / "georef.json", geo_doc)
    report.update(export.model_stats(rec))


def _map_with_retries(work: Path, db: Path, image_dir: Path, names: list[str], guessed: set[str],
                      options: sfm.SfmOptions, refine: bool, gps_prior: bool) -> tuple[sfm.MappingOutcome, list[dict], int]:
    """Incremental mapping, retried with looser initial pairs while under half the photos
    register; then the guessed focals freed (``_free_guessed_focals``). Returns the best
    outcome, the attempts (for report.json) and the best attempt's registered count."""
    # forward-moving or low-resolution sets may offer no good initial pair: a street walked
    # along, photographed ahead, has only pairs that COLMAP's forward-motion limit (0.95)
    # turns away, and a poor pair it does take registers 2–4 of 12 (Lund 01–12, 3 of 5
    # seeds). Let such pairs start the model, then relax the initial pair step by step
    # until (nearly) every photo is in one model
    outcome, attempts, best_reg = None, [], 0
    # two photos, or two that overlap among others that overlap nothing (a stray photo of
    # another place): a two-view model, of two-view tracks only (with min_model_size 3 the
    # stray photo made the pair fail, said to have "too little parallax")
    two_view = len(names) == 2 or sfm.largest_linked_group(db, options.abs_pose_min_num_inliers) == 2
    tri0, inl0 = options.init_min_tri_angle_deg, options.init_min_num_inliers
    tries = dict.fromkeys([(tri0, inl0, options.init_max_forward_motion), (tri0, inl0, 1.0),
                           (min(2.0, tri0), min(30, inl0), 1.0), (min(1.0, tri0), min(15, inl0), 1.0)])
    for tri, inl, fwd in tries:
        o = sfm.mapper_options(dataclasses.replace(options, init_min_tri_angle_deg=tri, init_min_num_inliers=inl,
                                                   init_max_forward_motion=fwd), refine, gps_prior)
        if two_view:
            o.min_model_size = 2
            o.triangulation.ignore_two_view_tracks = False
        recs = sfm.map_incremental(db, image_dir, work / "mapper", o, n_images=len(names))
        shutil.rmtree(work / "mapper", ignore_errors=True)
        got = sfm.keep_largest(db, recs, names)
        # a model of a few cameras and a handful of points is a failed start, not a model
        n_reg = (got.reconstruction.num_reg_images() if got.reconstruction
                 and got.reconstruction.num_points3D() >= MIN_MODEL_POINTS else 0)
        attempts.append({"init_min_tri_angle_deg": o.mapper.init_min_tri_angle,
                         "init_min_num_inliers": o.mapper.init_min_num_inliers,
                         "init_max_forward_motion": o.mapper.init_max_forward_motion, "images_registered": n_reg})
        if outcome is None or n_reg > best_reg:
            outcome, best_reg = got, n_reg
        # photos left out though strongly linked to the model: it too may have started from a
        # poor pair (Lund 01–08: 5/8 at 1.01 px, 04.jpg out with 665 verified matches to 05.jpg;
        # with forward motion allowed 8/8 at 0.64 px)
        enough = n_reg >= 0.5 * len(names)
        linked_out = (sfm.strongly_linked_out(db, got.reconstruction, STRONG_LINK_INLIERS)
                      if enough and n_reg < len(names) else [])
        if enough and not linked_out:   # the initial pair was not the problem
            break
        if len(attempts) == len(tries):
            break
        if linked_out:
            logger.warning("mapping registered %d/%d photos, leaving out %s though they have %d or more verified "
                           "matches with it; retrying with a looser initial pair", n_reg, len(names),
                           ", ".join(linked_out[:3]) + (" …" if len(linked_out) > 3 else ""), STRONG_LINK_INLIERS)
        else:
            logger.warning("mapping registered %d/%d photos; retrying with a looser initial pair (forward motion "
                           "allowed)", n_reg, len(names))
    if not refine and guessed and outcome.reconstruction is not None and best_reg >= 3:
        outcome = _free_guessed_focals(work, db, image_dir, outcome, names, guessed,
                                       sfm.mapper_options(options, False, gps_prior))
    return outcome, attempts, best_reg


@writes_folder("model_dir")
def reconstruct(photos_dir: Path, model_dir: Path, options: sfm.SfmOptions = sfm.SfmOptions(), *,
                gcp_path: Path | None = None, gps_threshold_m: float | None = None, gcp_in_ba: bool = True,
                mask_dir: Path | None = None) -> ReconstructResult:
    """Run SfM on every photo under photos_dir and write MODEL (see module docstring).

    Built in a sibling temp folder and renamed into place at the end: a failed run leaves an
    existing model_dir untouched. Raises InputError for an unusable folder; a run that
    registers fewer than 2 photos raises InputError naming why, with nothing written; so does
    one registering fewer than half of them where model_dir holds a model that registered more
    (``check_better_than_nothing``), and a model_dir holding files sitelens did not write, or
    the gcp or mask files given (``check_replaceable_model``), is not replaced.
    gcp_in_ba: with gcp_path, put the control points in a bundle adjustment after the
    similarity (False: similarity only, for comparison). mask_dir: COLMAP-style masks
    (``mask_dir/FILE.png``); without it, ODM-style ``NAME_mask.EXT`` beside the photos are used
    (``sfm.scan_photos``).
    """
    photos_dir, model_dir = Path(photos_dir), Path(model_dir)
    if gps_threshold_m is not None and not (np.isfinite(gps_threshold_m) and gps_threshold_m > 0):
        raise InputError(f"--gps-threshold-m: a distance above 0 m, got {gps_threshold_m}")
    if model_dir.name in ("", ".", ".."):     # name the folder itself
        model_dir = model_dir.resolve()
    if model_dir.resolve() == photos_dir.resolve() or photos_dir.resolve() in model_dir.resolve().parents:
        raise InputError(f"{model_dir}: the model folder must not lie inside the photo folder {photos_dir}")
    if model_dir.resolve() in photos_dir.resolve().parents:
        raise InputError(f"{photos_dir}: the photo folder lies inside the model folder {model_dir}, "
                         "which a new model replaces: move the photos out first")
    check_out_dir(model_dir, sfm.is_model_dir, "sitelens model")
    check_replaceable_model(model_dir, {"--gcp": gcp_path, "--masks": mask_dir})
    elsewhere = added_elsewhere(model_dir, photos_dir)
    if elsewhere:              # said before the long stages, so that the run can be stopped
        logger.warning("%s: %s that add-photos added to it %s not in %s (%s%s); the new model leaves "
                       "%s out: add %s again with add-photos, or put %s in the photo folder", model_dir,
                       f"{len(elsewhere)} photos" if len(elsewhere) > 1 else "1 photo",
                       "are" if len(elsewhere) > 1 else "is", photos_dir, elsewhere[0],
                       " …" if len(elsewhere) > 1 else "", *(("them",) * 3 if len(elsewhere) > 1 else ("it",) * 3))
    stages = Stages(["scan", "extract", "match", "map", "georegister", "verify", "export"])
    work = work_dir(model_dir)
    t_all = time.perf_counter()
    try:
        stages.start("scan")
        scan = sfm.scan_photos(photos_dir, mask_dir=mask_dir, out_dir=model_dir)
        names = sfm.capture_order(scan)
        if options.matcher == "spatial" and sfm.gps_spread_m(scan) <= 1.0:
            raise InputError(f"{photos_dir}: --matcher spatial needs GPS fixes that differ; "
                             "the photos carry none or all share one fix")
        gcp = None
        if gcp_path is not None:   # checked before the long stages
            gcp = with_folder_spelling(load_gcp(gcp_path), list(scan.files))
            gcp = resolve_photos(gcp, list(scan.files), dict(scan.rejected))   # photos of other days: skipped
            check_near_photos(gcp, {f: (m.lat_deg, m.lon_deg) for f, m in zip(scan.files, scan.photos) if m.has_gps})
            check_images(gcp, set(scan.name_of_file), None,
                         {f: (m.width, m.height) for f, m in zip(scan.files, scan.photos)})
            check_enough_seen(gcp)
            gcp = with_image_names(gcp, scan.name_of_file)
        n_photos = len(names)
        pairs = n_photos * (n_photos - 1) // 2 if sfm.choose_matcher(scan, options) == "exhaustive" else n_photos * 30
        check_free_space(work.parent, sfm.database_bytes(n_photos, pairs, options.max_num_features),
                         f"a model of {n_photos} photos")
        image_dir = work / "images"
        sfm.link_images(scan, image_dir, names)
        stages.done()

        db = work / "database.db"
        stages.start("extract")
        prior_origin = sfm.extract(db, image_dir, scan, names, options)
        stages.done()

        stages.start("match")
        matcher = sfm.match(db, scan, options)
        stages.done()

        stages.start("map")
        guessed = {n for n in names if scan.meta(n).focal_px is None}     # no focal prior: 1.2 × the longer side
        refine = options.refine_focal
        if refine is None:
            # COLMAP refines every camera's focal or none: refined when half or more have no EXIF
            # focal; a few without one (a stray screenshot) keep their guess rather than free
            # the focal of all (one featureless photo without EXIF broke an 8-photo set so), and
            # have their own cameras' focal freed after mapping (``_free_guessed_focals``)
            refine = len(guessed) >= 0.5 * len(names)
        # the photos' GPS holds the mapping together with control points too (as in OpenSfM and
        # ODM); without it a photo can register tens of metres off and the control points,
        # aligned afterwards, would not tell
        gps_prior = options.use_gps_prior if options.use_gps_prior is not None else sfm.gps_prior_usable(scan)
        # focals held: the guesses are priors until export (else COLMAP estimates one from the
        # first photo it registers of such a camera, and holds that: ``sfm.hold_guessed_focals``)
        sfm.hold_guessed_focals(db, guessed, not refine)
        outcome, attempts, best_reg = _map_with_retries(work, db, image_dir, names, guessed, options, refine, gps_prior)
        stages.done()
        rec = outcome.reconstruction
        if rec is not None and rec.num_points3D() < MIN_MODEL_POINTS:
            raise InputError(f"{photos_dir}: no usable model from {len(names)} photos: the best attempt registered "
                             f"{rec.num_reg_images()} with only {rec.num_points3D()} 3-D points (too little overlap "
                             "or parallax between the photos)")
        if rec is None or rec.num_reg_images() < 2:
            reasons = "; ".join(f"{n}: {r}" for n, r in outcome.unregistered[:4])
            raise InputError(f"{photos_dir}: no model could be built from {len(names)} photos ({reasons})")

        stages.start("georegister")
        geo = _georegister(rec, scan, gcp, gps_threshold_m)
        if geo.upside_down is not None and options.refine_focal is None and not refine:
            # a folded model: most photos upside down after the GPS fit (8 Lund
            # photos, half of them zoomed, with their focals held). Mapped again with every focal
            # refined, as COLMAP does by default, and kept if it is not folded and registers as
            # many (this mapping's seconds count to this stage)
            logger.warning("%d of %d photos came out upside down: mapping again with the focal lengths refined",
                           *geo.upside_down)
            sfm.hold_guessed_focals(db, guessed, False)      # every focal refined, as COLMAP does
            again, tries, reg = _map_with_retries(work, db, image_dir, names, guessed, options, True, gps_prior)
            attempts += [dict(a, refine_focal=True) for a in tries]
            r2 = again.reconstruction
            if r2 is not None and r2.num_points3D() >= MIN_MODEL_POINTS and reg >= best_reg:
                geo2 = _georegister(r2, scan, gcp, gps_threshold_m)
                if geo2.upside_down is None:
                    outcome, rec, geo, refine, best_reg = again, r2, geo2, True, reg
            sfm.hold_guessed_focals(db, guessed, not refine)
        if geo.upside_down is not None:
            logger.warning("%s", folded_note(geo.upside_down))
        stages.done()

        stages.start("verify")
        rec, geo, removed = _recheck_gps(work, db, image_dir, rec, geo, options,
                                         {n: sfm.gps_sigmas_m(m)[0] for n, m in zip(scan.names, scan.photos) if m.has_gps})
        if removed and (rec.num_reg_images() < 2 or rec.num_points3D() < MIN_MODEL_POINTS):
            raise InputError(f"{photos_dir}: no usable model is left after taking out {len(removed)} photos "
                             f"registered far from their GPS fix ({removed[0][0]}: {removed[0][1]})")
        stages.done()

        stages.start("export")
        sfm.hold_guessed_focals(db, guessed, False)          # the database as extraction wrote it
        # each with its file (relative to the photo folder): a name with a space is another name
        # in the model ("IMG 1.jpg" is IMG_1.jpg), which names no file the user has
        file_of = dict(zip(scan.names, scan.files))
        unregistered = [{"image": n, "file": file_of.get(n, n), "reason": r} for n, r in outcome.unregistered]
        unregistered += [{"image": n, "file": file_of.get(n, n), "reason": r} for n, r in removed]
        unregistered += [{"image": n, "file": n, "reason": r, **({"sha1": d} if d else {})}
                         for (n, r), d in zip(scan.rejected, scan.rejected_sha1 or [None] * len(scan.rejected))]
        report = {
            "photos_dir": str(photos_dir.resolve()),
            "images_total": len(names) + len(scan.rejected),
            "matcher": matcher,
            "camera_model": options.camera_model,
            "pose_prior_origin": prior_origin.to_dict() if prior_origin else None,
            "extraction": {"max_num_features": options.max_num_features, "max_image_size": options.max_image_size,
                           "first_octave": options.first_octave},
            "masked_photos": sorted(scan.mask_of),
            "photo_sha1": dict(zip(scan.names, scan.sha1)),    # add-photos tells copies of these
            # and copies with their EXIF edited (re-dated, re-geotagged), by the picture alone
            "photo_picture_sha1": {n: d for n, d in zip(scan.names, scan.picture_sha1) if d},
            "refine_focal": refine,
            "gps_prior_in_ba": gps_prior,
            "mapping_attempts": attempts,
            "other_models_sizes": list(outcome.other_models),
            "unregistered": unregistered,
            "ignored_files": [{"file": n, "reason": r} for n, r in scan.ignored],
            "photos_without_exif": [n for n, m in zip(scan.names, scan.photos) if not m.has_exif],
            "photos_without_gps": [n for n, m in zip(scan.names, scan.photos) if not m.has_gps],
            "georegistration": geo.to_dict(),
            "gps_rtk": rtk_summary(dict(zip(scan.names, scan.photos)), geo.per_item_residual_m,
                                   geo.threshold_m if geo.method == "gps" else None),
        }
        write_model(work, rec, scan, geo, report, gcp=gcp, refine_focal=refine, gcp_in_ba=gcp_in_ba)
        stages.done()
        report["seconds_per_stage"] = stages.seconds
        report["seconds_total"] = round(time.perf_counter() - t_all, 3)
        n = max(len(names), 1)
        report["seconds_per_image_per_stage"] = {k: round(v / n, 4) for k, v in stages.seconds.items()}
        report["peak_memory_mb"] = round(peak_memory_mb(), 1)
        export.write_json(work / "report.json", report)
        check_better_than_nothing(report, model_dir, len(names))
        check_replaceable_model(model_dir, {}, warn=False)     # again: files put there while this ran
        replace_dir(work, model_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    finally:
        stages.close()
    return ReconstructResult(model_dir, report, stages.seconds)
