"""Benchmark of as-built reconstruction (issue 4). Prints figures; ``--json`` prints one JSON document.

Sections (``--only`` picks some):
  lund   pycolmap 4.2.1 with its defaults (extract_features, match_exhaustive, incremental_mapping)
         beside ``sitelens reconstruct`` on the 29 Lund photos (../shared/data/opensfm_lund)
  add    ``add-photos`` of Lund 20–29 into a model of 01–19, beside a full rebuild of all 29
         (``--add-variants``: also with fewer pairs matched, 2/2 and 2/1 neighbours)
  add_synth  ``add-photos`` of a day's 10 photos into a 60-photo synthetic model (a daily
         addition to a larger log), beside a full rebuild of all 70
  drone  the 12 nadir DJI photos of Brighton Beach (../shared/data/drone_brighton_beach): registered,
         reprojection error, and the geo-registered points against OpenDroneMap's model.laz of
         the same flight (UTM 15N; itself georeferenced from the same camera GPS, so this checks
         agreement with ODM, not absolute accuracy)
  berlin the 3 Berliner Dom photos of ../shared/data/opensfm_berlin (3264x2448, read at sitelens'
         defaults: up to 3200 px; with the set's masks of the people in front): registered, reprojection error, and each pair's relative rotation
         and baseline direction against OpenSfM's reconstruction of them (reconstruction_example.json)
  synth  a synthetic site (``synth photos``): camera-centre error after GPS alignment and with
         control points, in metres and as a fraction of the scene extent
  synth_rtk  the same sites photographed by an RTK drone (σ 2 cm / 3 cm, stated in DJI's XMP):
         camera-centre error after GPS alignment, beside what exact SfM would give; and again
         with 6 photos that lost the fix and 2 with a false fix 1–3 m off (how many of those
         report.json names as suspect, and how many good fixes it names wrongly)
  gps_limit  GPS alignment with exact SfM over 200 synthetic sites per view count (36, 48, 60):
         sitelens' fit beside the maximum-likelihood fit that knows the true noise, mean and
         share of sites over 1 % of the extent (what the statistically efficient fit reaches at this noise)

Data: ``$SITELENS_DATA`` or the repository's sibling ``../shared/data``; sections whose data is
missing are reported as skipped. Times are wall seconds on this machine (shared 2-core CPU).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sitelens.reconstruct.extend import add_photos  # noqa: E402
from sitelens.reconstruct.georegister import EnuOrigin  # noqa: E402
from sitelens.reconstruct.pipeline import peak_memory_mb, reconstruct  # noqa: E402
from sitelens.reconstruct.sfm import SfmOptions  # noqa: E402

DATA = Path(os.environ.get("SITELENS_DATA", REPO.parent / "shared" / "data"))
LUND = DATA / "opensfm_lund" / "images"
BRIGHTON = DATA / "drone_brighton_beach"
BERLIN = DATA / "opensfm_berlin"


def pycolmap_defaults(images: Path, work: Path) -> dict:
    """pycolmap's own defaults, as the issue ran them."""
    import pycolmap
    db = work / "default.db"
    out = work / "default-sparse"
    out.mkdir()
    t0 = time.perf_counter()
    pycolmap.extract_features(db, images)
    pycolmap.match_exhaustive(db)
    recs = pycolmap.incremental_mapping(db, images, out)
    secs = time.perf_counter() - t0
    sizes = sorted((r.num_reg_images() for r in recs.values()), reverse=True)
    best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
    return {"models": len(recs), "model_sizes": sizes,
            "images_registered_largest": best.num_reg_images() if best else 0,
            "points": best.num_points3D() if best else 0,
            "mean_reprojection_error_px": best.compute_mean_reprojection_error() if best else None,
            "seconds_total": round(secs, 1)}


def sitelens_summary(rep: dict) -> dict:
    g = rep["georegistration"]
    return {"images_total": rep["images_total"], "images_registered": rep["images_registered"],
            "points": rep["points"], "mean_track_length": rep["mean_track_length"],
            "mean_reprojection_error_px": rep["mean_reprojection_error_px"],
            "georegistration": g["method"], "gps_residual_median_m": g["residual_median_m"],
            "gps_inliers": g["inliers"], "gps_sigma_m": g.get("gps_sigma_m"), "gps_sigma_source": g.get("gps_sigma_source"),
            "matcher": rep["matcher"], "other_models_sizes": rep["other_models_sizes"],
            "unregistered": rep["unregistered"], "seconds_per_stage": rep["seconds_per_stage"],
            "seconds_per_image_per_stage": rep["seconds_per_image_per_stage"],
            "seconds_total": rep["seconds_total"],
            # report.json's peak_memory_mb is this process's high-water mark (MiB) so far, not the run's own
            "process_peak_memory_mib_so_far": rep["peak_memory_mb"]}


def bench_lund(work: Path, with_default: bool) -> dict:
    out: dict = {}
    if with_default:
        out["pycolmap_defaults"] = pycolmap_defaults(LUND, work)
    res = reconstruct(LUND, work / "lund-model", SfmOptions())
    out["sitelens"] = sitelens_summary(res.report)
    out["sitelens"]["process_peak_memory_note"] = (
        "high-water mark of this benchmark process at the end of the run, "
        + ("including the pycolmap-defaults run before it" if with_default else "the first run in it"))
    out["target_images_registered"] = 28
    return out


def bench_add(work: Path, full_rebuild_s: float | None,
              variants: tuple[tuple[int, int], ...] = (), full_stages: dict | None = None) -> dict:
    """add-photos of Lund 20–29 into a model of 01–19, beside a full rebuild; ``variants``:
    (neighbors, new_neighbors) settings also timed, each on a fresh copy of the 19-photo model
    (fewer pairs: how far matching can shrink before photos stop being added)."""
    photos = sorted(LUND.glob("*.jpg"))
    base, new = photos[:19], photos[19:]
    d = work / "lund19"
    d.mkdir()
    for p in base:
        (d / p.name).symlink_to(p)
    t = time.perf_counter()
    reconstruct(d, work / "lund19-model", SfmOptions())
    base_s = time.perf_counter() - t
    if full_rebuild_s is None:
        t = time.perf_counter()
        full_stages = reconstruct(LUND, work / "lund29-model", SfmOptions()).report["seconds_per_stage"]
        full_rebuild_s = time.perf_counter() - t
    shutil.copytree(work / "lund19-model", work / "lund19-pristine", symlinks=True)
    t = time.perf_counter()
    a = add_photos(work / "lund19-model", new)
    add_s = time.perf_counter() - t
    r = a.report
    tried = []
    for nb, nn in variants:
        m = work / f"lund19-n{nb}-{nn}"
        shutil.copytree(work / "lund19-pristine", m, symlinks=True)
        t = time.perf_counter()
        v = add_photos(m, new, neighbors=nb, new_neighbors=nn).report
        secs = time.perf_counter() - t
        tried.append({"neighbors": nb, "new_neighbors": nn, "added": len(v["added"]), "add_seconds": round(secs, 1),
                      "add_over_rebuild": round(secs / full_rebuild_s, 3), "pairs_matched": v["pairs_matched"],
                      "points_observed_by_new": sum(x["points_observed"] for x in v["added"])})
        shutil.rmtree(m)
    no_gps = _add_without_gps(work, new, full_rebuild_s)
    return {"base_images": len(base), "new_images": len(new), "added": len(r["added"]), "without_gps": no_gps,
            "points_observed_by_new": sum(x["points_observed"] for x in r["added"]), "variants": tried,
            "registered_fraction": len(r["added"]) / len(new), "not_added": r["not_added"],
            "add_seconds": round(add_s, 1), "add_seconds_per_stage": r["seconds_per_stage"],
            "pairs_matched": r["pairs_matched"], "full_rebuild_seconds": round(full_rebuild_s, 1),
            "full_rebuild_seconds_per_stage": full_stages, "base_model_seconds": round(base_s, 1),
            "add_over_rebuild": round(add_s / full_rebuild_s, 3),
            "new_extraction_over_rebuild": round(r["seconds_per_stage"]["extract"] / full_rebuild_s, 3),
            "targets": {"registered_fraction": 0.9, "add_over_rebuild": 0.15}}


def _add_without_gps(work: Path, new: list[Path], full_rebuild_s: float) -> dict:
    """The same 10 photos with their EXIF GPS removed, into a fresh copy of the 19-photo model:
    19 photos are more than 3 × --neighbors, so their neighbours come from image retrieval."""
    import piexif
    d = work / "new-without-gps"
    d.mkdir()
    for p in new:
        ex = piexif.load(str(p))
        ex["GPS"] = {}
        piexif.insert(piexif.dump(ex), p.read_bytes(), str(d / p.name))
    m = work / "lund19-nogps"
    shutil.copytree(work / "lund19-pristine", m, symlinks=True)
    t = time.perf_counter()
    v = add_photos(m, sorted(d.glob("*.jpg"))).report
    secs = time.perf_counter() - t
    shutil.rmtree(m)
    return {"added": len(v["added"]), "neighbours_by": sorted({a["neighbours_by"] for a in v["added"]}),
            "not_added": v["not_added"], "add_seconds": round(secs, 1),
            "add_over_rebuild": round(secs / full_rebuild_s, 3), "pairs_matched": v["pairs_matched"]}


def bench_drone(work: Path) -> dict:
    """Reconstruct Brighton Beach (4000x2250 photos read at 2000 px) and compare with ODM's cloud."""
    import laspy
    from pyproj import Transformer
    from scipy.spatial import cKDTree

    res = reconstruct(BRIGHTON / "images", work / "brighton-model", SfmOptions(max_image_size=2000))
    rep = res.report
    out = {"images_total": rep["images_total"], "images_registered": rep["images_registered"],
           "points": rep["points"], "mean_reprojection_error_px": rep["mean_reprojection_error_px"],
           "georegistration": rep["georegistration"]["method"], "fit": rep["georegistration"].get("fit"),
           "gps_residual_median_m": rep["georegistration"]["residual_median_m"],
           "seconds_total": rep["seconds_total"], "max_image_size": 2000}
    if rep["georegistration"]["method"] != "gps":
        return out
    # both clouds are georeferenced LAS: ours in the site's UTM zone, ODM's in its header's CRS
    ours = laspy.read(work / "brighton-model" / "points.las")
    odm = laspy.read(BRIGHTON / "model.laz")
    ours_crs, odm_crs = ours.header.parse_crs(), odm.header.parse_crs() or "EPSG:32615"
    e, n = Transformer.from_crs(ours_crs, odm_crs, always_xy=True).transform(np.asarray(ours.x), np.asarray(ours.y))
    xyz = np.column_stack([e, n, np.asarray(ours.z)])
    out["las_crs"] = ours_crs.name
    ref = np.column_stack([odm.x, odm.y, odm.z])
    inside = ((xyz[:, 0] >= ref[:, 0].min()) & (xyz[:, 0] <= ref[:, 0].max()) &
              (xyz[:, 1] >= ref[:, 1].min()) & (xyz[:, 1] <= ref[:, 1].max()))
    d3, _ = cKDTree(ref).query(xyz[inside])
    _, j = cKDTree(ref[:, :2]).query(xyz[inside, :2])
    dz = xyz[inside, 2] - ref[j, 2]
    out |= {"points_inside_odm_extent": int(inside.sum()),
            "odm_nearest_distance_median_m": float(np.median(d3)),
            "odm_nearest_distance_p90_m": float(np.percentile(d3, 90)),
            "odm_fraction_within_0_5_m": float((d3 < 0.5).mean()),
            "odm_height_offset_median_m": float(np.median(dz))}
    return out


def bench_berlin(work: Path) -> dict:
    """Reconstruct the 3 Berliner Dom photos (3264x2448, sitelens' defaults) and compare the
    cameras with OpenSfM's own reconstruction shipped with them (reconstruction_example.json):
    relative rotation and baseline direction of each pair, which no similarity changes."""
    import cv2
    import pycolmap
    masks = BERLIN / "masks" if (BERLIN / "masks").is_dir() else None    # people on the steps, as OpenSfM ran it
    res = reconstruct(BERLIN / "images", work / "berlin-model", SfmOptions(), mask_dir=masks)
    rep = res.report
    out = {"images_total": rep["images_total"], "images_registered": rep["images_registered"],
           "points": rep["points"], "mean_reprojection_error_px": rep["mean_reprojection_error_px"],
           "georegistration": rep["georegistration"]["method"],
           "gps_residual_median_m": rep["georegistration"]["residual_median_m"],
           "seconds_total": rep["seconds_total"], "seconds_per_stage": rep["seconds_per_stage"],
           "masked_photos": len(rep["masked_photos"])}
    ref = json.loads((BERLIN / "reconstruction_example.json").read_text())[0]["shots"]
    rec = pycolmap.Reconstruction(str(work / "berlin-model" / "sparse"))
    ours = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    theirs = {}
    for n, shot in ref.items():
        R = cv2.Rodrigues(np.array(shot["rotation"], float))[0]
        theirs[n] = (R, -R.T @ np.array(shot["translation"], float))
    pairs = []
    names = sorted(set(ours) & set(theirs))
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            Ra, Rb = ours[a].cam_from_world().rotation.matrix(), ours[b].cam_from_world().rotation.matrix()
            d = (Ra @ Rb.T) @ (theirs[a][0] @ theirs[b][0].T).T
            rot = np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1)))
            bo = Ra @ (ours[b].projection_center() - ours[a].projection_center())
            bt = theirs[a][0] @ (theirs[b][1] - theirs[a][1])
            cosb = bo @ bt / (np.linalg.norm(bo) * np.linalg.norm(bt))
            pairs.append({"pair": [a, b], "relative_rotation_error_deg": round(float(rot), 3),
                          "baseline_direction_error_deg": round(float(np.degrees(np.arccos(np.clip(cosb, -1, 1)))), 3)})
    out["against_opensfm"] = pairs
    return out


def bench_add_synth(work: Path, base_views: int, new_views: int, seed: int) -> dict:
    """A synthetic log of base+new photos round the site; the last ``new_views`` (one arc of the
    loop, 'today') are added to a model of the others, beside a full rebuild of all."""
    from sitelens.synth.photos import write_photo_site
    n = base_views + new_views
    s = write_photo_site(work / "synth-log", seed=seed, n_views=n, width=1024, height=768)
    photos = sorted(Path(s["images"]).glob("*.jpg"))
    base, new = photos[:base_views], photos[base_views:]
    d = work / "synth-base"
    d.mkdir()
    for p in base:
        (d / p.name).symlink_to(p)
    t = time.perf_counter()
    b = reconstruct(d, work / "synth-base-model", SfmOptions())
    base_s = time.perf_counter() - t
    t = time.perf_counter()
    full = reconstruct(Path(s["images"]), work / "synth-full-model", SfmOptions())
    full_s = time.perf_counter() - t
    t = time.perf_counter()
    a = add_photos(work / "synth-base-model", new)
    add_s = time.perf_counter() - t
    r = a.report
    truth = json.loads(Path(s["truth"]).read_text())
    new_names = [p.name for p in new]
    # where the added photos landed, against truth, beside where the full rebuild put them
    placed = {"added": _centre_errors(work / "synth-base-model", truth, only=new_names),
              "full_rebuild": _centre_errors(work / "synth-full-model", truth, only=new_names)}
    return {"base_images": len(base), "new_images": len(new), "base_registered": b.images_registered,
            "new_photos_centre_error": placed,
            "full_rebuild_registered": full.images_registered, "full_rebuild_matcher": full.report["matcher"],
            "added": len(r["added"]), "registered_fraction": len(r["added"]) / len(new), "not_added": r["not_added"],
            "add_seconds": round(add_s, 1), "add_seconds_per_stage": r["seconds_per_stage"],
            "pairs_matched": r["pairs_matched"], "full_rebuild_seconds": round(full_s, 1), "full_rebuild_seconds_per_stage": full.report["seconds_per_stage"],
            "base_model_seconds": round(base_s, 1), "add_over_rebuild": round(add_s / full_s, 3),
            "new_extraction_over_rebuild": round(r["seconds_per_stage"]["extract"] / full_s, 3),
            "targets": {"registered_fraction": 0.9, "add_over_rebuild": 0.15}}


def _centre_errors(model: Path, truth: dict, only: list[str] | None = None) -> dict:
    """Camera-centre error of the model's cameras against truth.json's, after the model's own
    georegistration (metres; and as fractions of the scene extent and of the structures' extent);
    ``only``: of those photos alone."""
    cams = json.loads((model / "cameras.json").read_text())
    if cams["frame"] != "enu":
        return {"error": "model not geo-registered"}
    mo, to = EnuOrigin(**cams["origin"]), EnuOrigin(**truth["origin"])
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in truth["views"]}
    names = [e["image"] for e in cams["images"]]
    c = np.array([e["center_m"] for e in cams["images"]])
    c_truth_frame = to.to_enu(mo.to_wgs84(c))
    err = np.linalg.norm(c_truth_frame - np.array([tc[n] for n in names]), axis=1)
    by_name = dict(zip(names, err))
    if only is not None:                 # the error of these photos alone (those added to a model)
        err = np.array([by_name[n] for n in only if n in by_name])
        if not len(err):
            return {"images_registered": 0, "images_total": len(only)}
    ext = truth["scene_extent_m"]
    out = {"images_registered": len(err), "images_total": len(truth["views"]) if only is None else len(only),
           "centre_error_mean_m": float(err.mean()), "centre_error_median_m": float(np.median(err)),
           "centre_error_p95_m": float(np.percentile(err, 95)),
           "centre_error_max_m": float(err.max()), "centre_error_mean_fraction_of_extent": float(err.mean() / ext),
           "centre_error_p95_fraction_of_extent": float(np.percentile(err, 95) / ext),
           "centre_error_max_fraction_of_extent": float(err.max() / ext)}
    if "structures_extent_m" in truth:   # the buildings and scaffold alone (about half the extent)
        se = truth["structures_extent_m"]
        out |= {"structures_extent_m": se, "centre_error_mean_fraction_of_structures": float(err.mean() / se),
                "centre_error_max_fraction_of_structures": float(err.max() / se)}
    return out


def _ml_known_sigma(c: np.ndarray, g: np.ndarray, x: np.ndarray, truth: dict):
    """The Gaussian maximum-likelihood similarity of true centres c to GPS fixes g with the
    horizon prior of the true x-axes x, knowing the true noise: σ_h, σ_v of the synthetic GPS
    and the spread of the true horizon tilts (Gaussian models of both; the synthetic tilts are
    uniform within ±3°): the statistically efficient fit on average, where sitelens must
    estimate those σ's from the residuals."""
    from scipy.optimize import least_squares

    from sitelens.geo.similarity import umeyama
    from sitelens.reconstruct.georegister import Alignment, _matrix_from, _params_from
    w = 1 / np.array([truth["gps_sigma_m"], truth["gps_sigma_m"], truth["gps_sigma_v_m"]])
    k = 1 / float(np.std(x[:, 2]))                   # x[:, 2] ≈ sin(tilt): the tilts' σ in radians

    def res(p: np.ndarray) -> np.ndarray:
        M = _matrix_from(p)
        return np.r_[((c @ M[:3, :3].T + M[:3, 3] - g) * w).ravel(), k * (x @ (M[:3, :3] / np.exp(p[3])).T)[:, 2]]

    T = _matrix_from(least_squares(res, _params_from(umeyama(c, g))).x)
    return Alignment(enu_from_model=T, residuals_m=np.linalg.norm(c @ T[:3, :3].T + T[:3, 3] - g, axis=1),
                     inliers=np.ones(len(c), bool), method="ml_known_sigma", notes=())


def exact_sfm_floor(truth: dict, threshold_m: float = 15.0) -> dict:
    """What GPS alignment gives when the SfM is exact: the true centres (and x-axes) aligned to
    the same noisy fixes, with the RANSAC inlier distance ``threshold_m`` (the model's: an RTK
    flight's false fixes stay out). Mean centre error as a fraction of extent; the statistical limit of
    GPS alignment for this draw of GPS noise (its mean alone cannot be removed by any fit);
    ``ml_known_sigma_fraction``: the same with the maximum-likelihood fit that knows the true
    noise σ's (``_ml_known_sigma``): what the efficient fit gives on this draw."""
    from sitelens.reconstruct.georegister import align_similarity
    o = EnuOrigin(**truth["origin"])
    c = np.array([v["center_enu_m"] for v in truth["views"]])
    g = o.to_enu(np.array([[v["gps_lat"], v["gps_lon"], v["gps_alt"]] for v in truth["views"]]))
    x = np.array([np.array(v["R_cam_from_world"])[0] for v in truth["views"]])
    ext = truth["scene_extent_m"]
    out = {}
    for k, xa in (("similarity", None), ("upright", x)):
        a = align_similarity(c, g, threshold_m=threshold_m, x_axes_model=xa)
        out[f"{k}_fraction"] = float(np.linalg.norm(a.apply(c) - c, axis=1).mean() / ext)
    out["ml_known_sigma_fraction"] = float(np.linalg.norm(_ml_known_sigma(c, g, x, truth).apply(c) - c, axis=1).mean() / ext)
    out["gps_noise_mean_m"] = float(np.linalg.norm((g - c).mean(0)))
    out["gps_noise_mean_fraction"] = out["gps_noise_mean_m"] / ext
    return out


def bench_synth_seeds(work: Path, views: int, width: int, height: int, seeds: list[int]) -> dict:
    """``bench_synth`` for each seed (each its own site and GPS noise), and the means over seeds."""
    runs = [bench_synth(work / f"seed{sd}", views, width, height, sd) for sd in seeds]
    out: dict = {"seeds": seeds, "runs": runs, "targets": runs[0]["targets"]}
    for k in ("gps", "gcp"):
        fr = [r[k].get("centre_error_mean_fraction_of_extent") for r in runs]
        if all(f is not None for f in fr):
            out[f"{k}_centre_error_fraction_mean_over_seeds"] = float(np.mean(fr))
            out[f"{k}_centre_error_fraction_worst_seed"] = float(np.max(fr))
            out[f"{k}_centre_error_max_fraction_worst_seed"] = float(max(r[k]["centre_error_max_fraction_of_extent"]
                                                                         for r in runs))
    return out


def bench_synth(work: Path, views: int, width: int, height: int, seed: int) -> dict:
    from sitelens.synth.photos import write_photo_site
    work.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    s = write_photo_site(work / "synth", seed=seed, n_views=views, width=width, height=height)
    render_s = time.perf_counter() - t
    truth = json.loads(Path(s["truth"]).read_text())
    opts = SfmOptions(max_num_features=4000)
    g = reconstruct(Path(s["images"]), work / "synth-gps", opts)
    gps = _centre_errors(work / "synth-gps", truth) | {"gps_residual_median_m": g.report["georegistration"]["residual_median_m"],
                                                     "mean_reprojection_error_px": g.report["mean_reprojection_error_px"],
                                                     "seconds_total": g.report["seconds_total"],
                                                     "seconds_per_image_per_stage": g.report.get("seconds_per_image_per_stage")}
    c = reconstruct(Path(s["images"]), work / "synth-gcp", opts, gcp_path=Path(s["gcp"]))
    gcp = _centre_errors(work / "synth-gcp", truth) | {"gcp_residual_median_m": c.report["georegistration"]["residual_median_m"],
                                                     "control_points": s["control_points"],
                                                     "seconds_total": c.report["seconds_total"],
                                                     "seconds_per_image_per_stage": c.report.get("seconds_per_image_per_stage")}
    gps["exact_sfm_floor"] = exact_sfm_floor(truth)
    return {"views": views, "size_px": [width, height], "seed": seed, "scene_extent_m": s["scene_extent_m"],
            "gps_sigma_m": truth["gps_sigma_m"], "gps_sigma_v_m": truth["gps_sigma_v_m"], "render_seconds": round(render_s, 1),
            "gps": gps, "gcp": gcp, "targets": {"gps_fraction": 0.01, "gcp_fraction": 0.002, "registered": 0.95}}


def bench_synth_rtk(work: Path, views: int, width: int, height: int, seeds: list[int],
                    sigma_h_m: float = 0.02, sigma_v_m: float = 0.03, faults: tuple[int, int] = (6, 2)) -> dict:
    """The synthetic site photographed by an RTK drone: fixes with σ 2 cm / 3 cm, stated in
    DJI's XMP (RtkFlag 50, RtkStd*): camera-centre error after GPS alignment per seed; then the
    same flights with ``faults`` = (photos that lost the fix, photos with a false fix 1–3 m off)
    (``synth photos --rtk-single/--rtk-false-fix``): centre error, and which false fixes
    report.json names as suspect."""
    from sitelens.synth.photos import write_photo_site
    runs = []
    for sd in seeds:
        for single, false in ((0, 0), faults):
            w = work / f"rtk{sd}-{single}-{false}"
            w.mkdir(parents=True, exist_ok=True)
            s = write_photo_site(w / "synth", seed=sd, n_views=views, width=width, height=height,
                                 gps_sigma_m=sigma_h_m, gps_sigma_v_m=sigma_v_m, rtk=True,
                                 rtk_single=single, rtk_false_fix=false)
            truth = json.loads(Path(s["truth"]).read_text())
            r = reconstruct(Path(s["images"]), w / "model", SfmOptions(max_num_features=4000))
            g = r.report["georegistration"]
            run = {"seed": sd, "lost_fixes": single, "false_fixes": false, "scene_extent_m": s["scene_extent_m"],
                   **_centre_errors(w / "model", truth),
                   "gps_sigma_source": g.get("gps_sigma_source"), "gps_threshold_m": g.get("gps_threshold_m"),
                   "gps_residual_median_m": g["residual_median_m"],
                   "exact_sfm_floor_fraction": exact_sfm_floor(truth, g.get("gps_threshold_m") or 15.0)["upright_fraction"]}
            if false or single:
                named = {x["image"] for x in (r.report.get("gps_rtk") or {}).get("suspect_fixes", [])}
                bad = {v["image"] for v in truth["views"] if v.get("gps_fault") == "false_fix"}
                run |= {"false_fixes_named": len(named & bad), "good_fixes_named": len(named - bad)}
            runs.append(run)
            shutil.rmtree(w)
    out = {"views": views, "size_px": [width, height], "gps_sigma_m": sigma_h_m, "gps_sigma_v_m": sigma_v_m,
           "runs": runs}
    for key, pick in (("", lambda r: not r["false_fixes"] and not r["lost_fixes"]),
                      ("_with_faults", lambda r: r["false_fixes"] or r["lost_fixes"])):
        fr = [r["centre_error_mean_fraction_of_extent"] for r in runs if pick(r) and "centre_error_mean_fraction_of_extent" in r]
        out[f"centre_error_fraction_mean_over_seeds{key}"] = float(np.mean(fr)) if fr else None
    return out


def bench_gps_limit(n_seeds: int, views: tuple[int, ...], sigma_h_m: float = 2.0, sigma_v_m: float = 3.0) -> dict:
    """How close GPS alignment can come at all: for ``n_seeds`` synthetic sites per view count,
    drawn as ``synth photos`` draws them (``draw_site``, no rendering), the true cameras (exact
    SfM) aligned to their noisy fixes by sitelens' fit and by the known-σ maximum-likelihood fit.
    Mean centre error (% of extent) over the seeds, and the share of seeds above the 1 % target."""
    from sitelens.reconstruct.georegister import align_similarity
    from sitelens.synth.photos import draw_site
    out: dict = {"seeds": n_seeds, "gps_sigma_m": sigma_h_m, "gps_sigma_v_m": sigma_v_m, "by_views": []}
    for n in views:
        fits: dict[str, list[float]] = {"sitelens": [], "ml_known_sigma": []}
        for seed in range(1, n_seeds + 1):
            site = draw_site(np.random.default_rng(seed), n, sigma_h_m, sigma_v_m)
            c = np.array([ci for ci, _ in site.poses])
            x = np.array([R[0] for _, R in site.poses])
            g = c + site.gps_noise_m
            a = align_similarity(c, g, threshold_m=15.0, x_axes_model=x)
            ml = _ml_known_sigma(c, g, x, {"gps_sigma_m": sigma_h_m, "gps_sigma_v_m": sigma_v_m})
            for k, al in (("sitelens", a), ("ml_known_sigma", ml)):
                fits[k].append(100 * float(np.linalg.norm(al.apply(c) - c, axis=1).mean()) / site.extent_m)
        row: dict = {"views": n}
        for k, v in fits.items():
            row[f"{k}_mean_pct"] = round(float(np.mean(v)), 3)
            row[f"{k}_p90_pct"] = round(float(np.percentile(v, 90)), 3)
            row[f"{k}_share_over_1pct"] = round(float(np.mean(np.array(v) > 1.0)), 3)
        out["by_views"].append(row)
    return out


def _model_line(d: dict) -> str:
    """A real set's result in one line: registered, points, reprojection error, GPS residual, seconds."""
    gps = d.get("gps_residual_median_m")
    return (f"{d['images_registered']}/{d['images_total']} registered, {d['points']} points, "
            f"{d['mean_reprojection_error_px']:.2f} px, "
            + (f"GPS residual median {gps:.2f} m, " if gps is not None else "not geo-registered, ")
            + f"{d['seconds_total']:.0f} s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sections = ["lund", "add", "add_synth", "drone", "berlin", "synth", "synth_rtk", "gps_limit"]
    ap.add_argument("--only", nargs="+", choices=sections, default=sections)
    ap.add_argument("--no-default", action="store_true", help="skip the pycolmap-defaults run (≈ 2 min)")
    ap.add_argument("--synth-views", type=int, default=36)
    ap.add_argument("--synth-size", type=int, nargs=2, default=[800, 600])
    ap.add_argument("--seed", type=int, default=1, help="seed of the synthetic log (add_synth)")
    ap.add_argument("--synth-seeds", type=int, nargs="+", default=[1, 2, 3],
                    help="seeds of the synthetic accuracy runs (synth): figures per seed and their mean")
    ap.add_argument("--add-variants", action="store_true",
                    help="add: also time add-photos with fewer pairs (neighbors/new-neighbors 2/2 and 2/1)")
    ap.add_argument("--gps-limit-seeds", type=int, default=200, help="gps_limit: synthetic sites per view count")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.synth_views < 3:
        ap.error(f"--synth-views: 3 or more, got {args.synth_views}")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    out: dict = {"machine_cpus": os.cpu_count()}
    work = Path(tempfile.mkdtemp(prefix="sitelens-bench-reconstruct-"))
    try:
        have_lund = LUND.is_dir() and len(list(LUND.glob("*.jpg"))) == 29
        full_s = None
        if "lund" in args.only:
            if have_lund:
                out["lund"] = bench_lund(work, not args.no_default)
                full_s = out["lund"]["sitelens"]["seconds_total"]
            else:
                out["lund"] = {"skipped": f"{LUND} not found"}
        if "add" in args.only:
            variants = ((2, 2), (2, 1)) if args.add_variants else ()
            full_stages = out.get("lund", {}).get("sitelens", {}).get("seconds_per_stage")
            out["add_photos"] = (bench_add(work, full_s, variants, full_stages) if have_lund
                                 else {"skipped": f"{LUND} not found"})
        if "drone" in args.only:
            have = (BRIGHTON / "model.laz").is_file() and len(list((BRIGHTON / "images").glob("*.JPG"))) >= 12
            out["drone"] = bench_drone(work) if have else {"skipped": f"{BRIGHTON} not found"}
        if "berlin" in args.only:
            have = (BERLIN / "reconstruction_example.json").is_file() and len(list((BERLIN / "images").glob("*.jpg"))) == 3
            out["berlin"] = bench_berlin(work) if have else {"skipped": f"{BERLIN} not found"}
        if "add_synth" in args.only:
            out["add_photos_synthetic"] = bench_add_synth(work, 60, 10, args.seed)
        if "synth" in args.only:
            out["synth"] = bench_synth_seeds(work, args.synth_views, *args.synth_size, args.synth_seeds)
        if "synth_rtk" in args.only:
            out["synth_rtk"] = bench_synth_rtk(work, args.synth_views, *args.synth_size, args.synth_seeds)
        if "gps_limit" in args.only:
            out["gps_limit"] = bench_gps_limit(args.gps_limit_seeds, (36, 48, 60))
        out["peak_memory_mb"] = round(peak_memory_mb(), 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=1, default=str))
        return 0
    for key, section in (("lund", "lund"), ("add_photos", "add"), ("drone", "drone"), ("berlin", "berlin")):
        if isinstance(out.get(key), dict) and "skipped" in out[key]:
            print(f"{section}: skipped ({out[key]['skipped']})")
    if "lund" in out and "sitelens" in out["lund"]:
        d, s = out["lund"].get("pycolmap_defaults"), out["lund"]["sitelens"]
        print("Lund, 29 iPhone photos (1024x768)")
        if d:
            print(f"  pycolmap defaults: {d['models']} models {d['model_sizes']}, largest {d['images_registered_largest']}/29, "
                  f"{d['points']} points, {d['mean_reprojection_error_px']:.2f} px, {d['seconds_total']:.0f} s")
        print(f"  sitelens:          {s['images_registered']}/29 in one model, {s['points']} points, "
              f"{s['mean_reprojection_error_px']:.2f} px, GPS residual median {s['gps_residual_median_m']:.1f} m "
              f"(GPS sigma {s['gps_sigma_m']} m, {s['gps_sigma_source']}), {s['seconds_total']:.0f} s")
        print("  seconds per image per stage: " + ", ".join(f"{k} {v:.2f}" for k, v in s["seconds_per_image_per_stage"].items()))
        print(f"  process peak memory so far {s['process_peak_memory_mib_so_far']:.0f} MiB "
              f"({s['process_peak_memory_note']})")
    if "add_photos" in out and "added" in out["add_photos"]:
        a = out["add_photos"]
        print(f"add-photos: {a['added']}/{a['new_images']} added in {a['add_seconds']:.1f} s; full rebuild "
              f"{a['full_rebuild_seconds']:.1f} s; ratio {a['add_over_rebuild']:.2f} (target <= 0.15); SIFT of the "
              f"new photos alone {a['new_extraction_over_rebuild']:.2f} of the rebuild; pairs matched "
              f"{a['pairs_matched']['first']} + {a['pairs_matched']['widened']} widened")
        for what, key in (("add-photos", "add_seconds_per_stage"), ("full rebuild", "full_rebuild_seconds_per_stage")):
            if a.get(key):
                print(f"  {what} seconds per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in a[key].items()))
        g = a["without_gps"]
        print(f"  the same photos without GPS (neighbours by {', '.join(g['neighbours_by']) or '-'}): "
              f"{g['added']}/{a['new_images']} added in {g['add_seconds']:.1f} s, ratio {g['add_over_rebuild']:.2f}")
        for v in a.get("variants", []):
            print(f"  with --neighbors {v['neighbors']} --new-neighbors {v['new_neighbors']}: {v['added']}/{a['new_images']} "
                  f"added in {v['add_seconds']:.1f} s, ratio {v['add_over_rebuild']:.2f}; pairs "
                  f"{v['pairs_matched']['first']} + {v['pairs_matched']['widened']}; points observed by the new photos "
                  f"{v['points_observed_by_new']} (default {a['points_observed_by_new']})")
    if "drone" in out and "images_registered" in out["drone"]:
        d = out["drone"]
        print(f"Brighton Beach drone, 12 nadir photos: {_model_line(d)}")
        if "odm_nearest_distance_median_m" in d:
            print(f"  against ODM's model.laz: nearest-point distance median {d['odm_nearest_distance_median_m']:.2f} m, "
                  f"p90 {d['odm_nearest_distance_p90_m']:.2f} m, {100 * d['odm_fraction_within_0_5_m']:.0f}% within "
                  f"0.5 m, height offset median {d['odm_height_offset_median_m']:+.2f} m")
    if "berlin" in out and "images_registered" in out["berlin"]:
        b = out["berlin"]
        print(f"Berliner Dom, 3 iPhone photos (3264x2448, {b['masked_photos']} masked): {_model_line(b)}")
        for p in b["against_opensfm"]:
            print(f"  {p['pair'][0]}-{p['pair'][1]} against OpenSfM's reconstruction: relative rotation "
                  f"{p['relative_rotation_error_deg']:.2f} deg, baseline direction {p['baseline_direction_error_deg']:.2f} deg")
    if "add_photos_synthetic" in out:
        a = out["add_photos_synthetic"]
        print(f"add-photos, synthetic log: {a['added']}/{a['new_images']} added to {a['base_registered']}/"
              f"{a['base_images']} in {a['add_seconds']:.1f} s; full rebuild ({a['full_rebuild_registered']}/"
              f"{a['base_images'] + a['new_images']}, {a['full_rebuild_matcher']}) {a['full_rebuild_seconds']:.1f} s; "
              f"ratio {a['add_over_rebuild']:.2f} (target <= 0.15); SIFT of the new photos alone "
              f"{a['new_extraction_over_rebuild']:.2f} of the rebuild")
        for how, e in a["new_photos_centre_error"].items():
            if "centre_error_mean_m" in e:
                print(f"  the new photos' centres ({how.replace('_', ' ')}): {e['images_registered']}/{e['images_total']}, "
                      f"error mean {e['centre_error_mean_m']:.3f} m, max {e['centre_error_max_m']:.3f} m = "
                      f"{100 * e['centre_error_max_fraction_of_extent']:.2f}% of extent")
    if "synth" in out:
        for s in out["synth"]["runs"]:
            for k in ("gps", "gcp"):
                e = s[k]
                if "centre_error_mean_m" in e:
                    print(f"synthetic seed {s['seed']} ({s['views']} views, extent {s['scene_extent_m']:.1f} m) {k}: "
                          f"{e['images_registered']}/{e['images_total']} registered, centre error mean "
                          f"{e['centre_error_mean_m']:.3f} m = {100 * e['centre_error_mean_fraction_of_extent']:.2f}% "
                          f"of extent (p95 {100 * e['centre_error_p95_fraction_of_extent']:.2f}%, max "
                          f"{100 * e['centre_error_max_fraction_of_extent']:.2f}%; of the structures' "
                          f"{e['structures_extent_m']:.1f} m alone: mean {100 * e['centre_error_mean_fraction_of_structures']:.2f}%)"
                          + (f"; exact SfM would give {100 * e['exact_sfm_floor']['upright_fraction']:.2f}% (mean GPS "
                             f"error alone {100 * e['exact_sfm_floor']['gps_noise_mean_fraction']:.2f}%)"
                             if "exact_sfm_floor" in e else ""))
                else:
                    print(f"synthetic seed {s['seed']} {k}: {e}")
        for k, target in (("gps", 1.0), ("gcp", 0.2)):
            m = out["synth"].get(f"{k}_centre_error_fraction_mean_over_seeds")
            if m is not None:
                print(f"synthetic {k}: mean over seeds {100 * m:.2f}% of extent, worst seed "
                      f"{100 * out['synth'][f'{k}_centre_error_fraction_worst_seed']:.2f}% (target {target}%, "
                      f"taken as the mean centre error; the worst camera of the worst seed "
                      f"{100 * out['synth'][f'{k}_centre_error_max_fraction_worst_seed']:.2f}%)")
        for k in ("gps", "gcp"):
            for s in out["synth"]["runs"]:
                per = s[k].get("seconds_per_image_per_stage")
                if per:
                    print(f"synthetic seed {s['seed']} {k}: seconds per image per stage: "
                          + ", ".join(f"{st} {v:.2f}" for st, v in per.items()))
    if "synth_rtk" in out:
        for r in out["synth_rtk"]["runs"]:
            faults = (f", {r['lost_fixes']} fixes lost and {r['false_fixes']} false ({r.get('false_fixes_named')} "
                      f"named suspect, {r.get('good_fixes_named')} good ones wrongly)"
                      if r["lost_fixes"] or r["false_fixes"] else "")
            if "centre_error_mean_m" in r:
                print(f"synthetic seed {r['seed']}{faults}, RTK drone fixes (sigma {out['synth_rtk']['gps_sigma_m']} m / "
                      f"{out['synth_rtk']['gps_sigma_v_m']} m, {r['gps_sigma_source']}, inlier distance "
                      f"{r['gps_threshold_m']} m): {r['images_registered']}/{r['images_total']} registered, centre error "
                      f"mean {100 * r['centre_error_mean_m']:.1f} cm = {100 * r['centre_error_mean_fraction_of_extent']:.3f}% "
                      f"of extent (exact SfM would give {100 * r['exact_sfm_floor_fraction']:.3f}%)")
            else:
                print(f"synthetic seed {r['seed']}, RTK: {r}")
    if "gps_limit" in out:
        g = out["gps_limit"]
        print(f"GPS alignment with exact SfM, {g['seeds']} synthetic sites per row (GPS sigma {g['gps_sigma_m']} m "
              f"horizontal, {g['gps_sigma_v_m']} m vertical): mean / p90 centre error, share of sites over 1%")
        for r in g["by_views"]:
            print(f"  {r['views']} views: sitelens {r['sitelens_mean_pct']:.2f}% / {r['sitelens_p90_pct']:.2f}% / "
                  f"{100 * r['sitelens_share_over_1pct']:.0f}%; known-sigma maximum likelihood "
                  f"{r['ml_known_sigma_mean_pct']:.2f}% / {r['ml_known_sigma_p90_pct']:.2f}% / "
                  f"{100 * r['ml_known_sigma_share_over_1pct']:.0f}%")
    print(f"peak memory of the whole benchmark process {out['peak_memory_mb']:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
