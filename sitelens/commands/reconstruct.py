"""CLI verbs ``reconstruct``, ``add-photos`` and ``synth photos``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sitelens.commands import seed


def _print(report: dict, as_json: bool, lines: list[str]) -> None:
    if as_json:
        json.dump(report, sys.stdout, indent=1, default=str)
        sys.stdout.write("\n")
    else:
        print("\n".join(lines))


def _path_arg(flag: str, value: str | None) -> Path | None:
    """An optional path option: None when not given; an empty one (an unset shell variable) is
    an error, not a silent "not given"."""
    if value is None:
        return None
    if not value.strip():
        from sitelens.errors import InputError
        raise InputError(f"{flag}: an empty path (an unset variable?)")
    return Path(value)


def _reconstruct(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises

    with sigterm_raises():   # before the heavy imports (see sigterm_raises)
        from sitelens.reconstruct.pipeline import reconstruct
        from sitelens.reconstruct.sfm import SfmOptions

        opts = SfmOptions(matcher=args.matcher, max_num_features=args.max_features, max_image_size=args.max_image_size,
                          camera_model=args.camera_model, num_threads=args.threads)
        res = reconstruct(_path_arg("PHOTOS_DIR", args.photos), _path_arg("--out", args.out), opts,
                          gcp_path=_path_arg("--gcp", args.gcp),
                          gps_threshold_m=args.gps_threshold_m, mask_dir=_path_arg("--masks", args.masks))
    r = res.report
    g = r["georegistration"]
    lines = [f"model: {res.model_dir}",
             f"registered {r['images_registered']}/{r['images_total']} photos, {r['points']} points, "
             f"mean reprojection error {r['mean_reprojection_error_px']:.2f} px, track length {r['mean_track_length']:.2f}",
             f"georegistration: {g['method']}" + (f", residual median {g['residual_median_m']:.2f} m "
                                                  f"({g['inliers']}/{g['pairs']} inliers)" if g['method'] != 'none'
                                                  else f" ({g['reason']})"),
             "seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in r["seconds_per_stage"].items())]
    if g.get("gcp_in_ba") is not None:
        lines.insert(3, "control points in the bundle adjustment" if g["gcp_in_ba"]
                     else f"control points not in the bundle adjustment: {g['gcp_ba'].get('reason')}")
    cp = g.get("check_points")
    if cp and cp.get("median_m") is not None:
        lines.insert(4, f"check points: {len(cp['residual_m'])}, residual median {cp['median_m']:.3f} m, "
                        f"RMSE {cp['rmse_m']:.3f} m")
    if r.get("masked_photos"):         # after the control-point lines' inserts: their places hold
        lines.insert(2, f"masks: {len(r['masked_photos'])} photos masked")
    res_m = g.get("per_item_residual_m") or {}
    what = "control point" if g["method"] == "gcp" else "GPS fix"
    lines += [f"{what} left out of the georegistration: {n}"
              + (f" ({res_m[n]:.1f} m off the fit)" if isinstance(res_m.get(n), (int, float)) else "")
              for n in g.get("outliers") or []]
    lines += [f"georegistration note: {n}" for n in g.get("notes") or []]
    lines += [f"not registered: {u['image']}" + (f" (file {u['file']})" if u.get("file", u["image"]) != u["image"] else "")
              + f": {u['reason']}" for u in r["unregistered"]]
    _print(r, args.json, lines)
    return 0


def _add_photos(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises

    with sigterm_raises():   # before the heavy imports (see sigterm_raises)
        from sitelens.reconstruct.extend import add_photos

        res = add_photos(_path_arg("MODEL", args.model), [_path_arg("NEW_PHOTO", p) for p in args.photos],
                         neighbors=args.neighbors, new_neighbors=args.new_neighbors,
                         mask_dir=_path_arg("--masks", args.masks), num_threads=args.threads)
    r = res.report
    lines = [f"added {len(r['added'])}/{len(r['added']) + len(r['not_added'])} photos in {r['seconds_total']:.1f} s"]
    lines += [f"added: {a['image']}" for a in r["added"]]
    lines += [f"not added: {a.get('file', a['image'])}: {a['reason']}" for a in r["not_added"]]
    _print(r, args.json, lines)
    return 0 if r["added"] else 1        # the model is unchanged but for the tries listed


def _synth_photos(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises

    with sigterm_raises():   # before the heavy imports (see sigterm_raises)
        from sitelens.synth.photos import write_photo_site

        summary = write_photo_site(_path_arg("OUT", args.out), seed=args.seed, n_views=args.views, width=args.width,
                                   height=args.height, rtk=args.rtk, rtk_single=args.rtk_single,
                                   rtk_false_fix=args.rtk_false_fix,
                                   gps_sigma_m=args.gps_sigma_m if args.gps_sigma_m is not None
                                   else 0.02 if args.rtk else 2.0)
    _print(summary, args.json, [f"wrote {summary['views']} photos of a synthetic site to {args.out}",
                                f"scene extent {summary['scene_extent_m']:.1f} m, truth in {summary['truth']}",
                                f"as-planned IFC {summary['plan']}, schedule {summary['schedule']}"])
    return 0


def add_commands(sub, synth_sub) -> None:
    p = sub.add_parser("reconstruct", help="structure from motion: a folder of photos → geo-registered 3D model")
    p.add_argument("photos", metavar="PHOTOS_DIR",
                   help="folder of photos (searched recursively: several days' folders may be mixed)")
    p.add_argument("--out", required=True, metavar="MODEL", help="model folder (replaced only when the run succeeds)")
    p.add_argument("--matcher", default="auto", choices=["auto", "exhaustive", "sequential", "spatial"],
                   help="which photo pairs are matched: auto (default) is exhaustive up to 60 photos, then "
                        "spatial (nearest by GPS) when the photos carry GPS, else sequential (capture order)")
    p.add_argument("--gcp", metavar="GCP_FILE",
                   help="control points (gcp.json, or OpenDroneMap's gcp_list.txt in any CRS PROJ knows): "
                        "the model is aligned to them instead of to the GPS (which still steadies the "
                        "mapping and tells mis-registered photos)")
    p.add_argument("--max-features", type=int, default=8192, help="SIFT features per photo at most (default 8192)")
    p.add_argument("--masks", metavar="DIR",
                   help="masks as COLMAP and OpenSfM read them: DIR/PHOTO.png (e.g. DIR/day1/IMG_1.JPG.png), "
                        "black where no features are to be taken (sky, people, machines); without it, "
                        "OpenDroneMap's NAME_mask.EXT beside a photo NAME.EXT is used")
    p.add_argument("--max-image-size", type=int, default=3200, metavar="PX",
                   help="photos are read at most this many pixels on their longer side (default 3200, "
                        "COLMAP's); 2000 on 12 MP photos: SIFT about 2.4× faster in under half the memory")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=["SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"],
                   help="COLMAP camera model of each device (default SIMPLE_RADIAL)")
    p.add_argument("--gps-threshold-m", type=float, default=None,
                   help="RANSAC inlier distance for GPS alignment (default 15 m; for an RTK drone's photos "
                        "ten times their stated accuracy, at least 0.5 m)")
    p.add_argument("--threads", type=int, default=-1, help="CPU threads (default -1: all cores)")
    p.add_argument("--json", action="store_true", help="print report.json on stdout")
    p.set_defaults(func=_reconstruct)

    a = sub.add_parser("add-photos", help="register new photos into an existing model without rebuilding it")
    a.add_argument("model", metavar="MODEL", help="model folder written by `sitelens reconstruct`")
    a.add_argument("photos", metavar="NEW_PHOTO", nargs="+", help="the new photos (files)")
    a.add_argument("--neighbors", type=int, default=6,
                   help="registered photos each new one is matched against at most (default 6): the nearest half first, "
                        "the rest only where all of those overlap (a photo without GPS, or one added to a "
                        "model without a georeference, is matched against all of a model of at most 3× "
                        "this many photos)")
    a.add_argument("--new-neighbors", type=int, default=3,
                   help="other new photos each new one is matched against (default 3; nearest by GPS, and next by name)")
    a.add_argument("--masks", metavar="DIR", help="masks of the new photos: DIR/PHOTO.png (PHOTO its file name); "
                                                  "without it, NAME_mask.EXT beside a photo NAME.EXT")
    a.add_argument("--threads", type=int, default=-1, help="CPU threads (default -1: all cores)")
    a.add_argument("--json", action="store_true", help="print the addition's report on stdout")
    a.set_defaults(func=_add_photos)

    s = synth_sub.add_parser("photos", help="a textured synthetic site seen from many camera poses (JPEG + EXIF)")
    s.add_argument("out", metavar="OUT", help="output folder: images/, truth.json, gcp.json, plan.ifc, schedule.csv")
    s.add_argument("--seed", type=seed, default=0, help="random seed; the same seed writes the same site (default 0)")
    s.add_argument("--views", type=int, default=36, help="camera poses, one photo each (default 36, 3 to 5000)")
    s.add_argument("--width", type=int, default=1024, help="photo width in pixels (default 1024, 64 to 8192)")
    s.add_argument("--height", type=int, default=768, help="photo height in pixels (default 768, 64 to 8192; sides at most 20:1)")
    s.add_argument("--gps-sigma-m", type=float, default=None,
                   help="GPS noise σ per horizontal axis (m, at most 100; vertical 1.5×): default 2 m, 0.02 m with --rtk")
    s.add_argument("--rtk", action="store_true",
                   help="fixes of an RTK drone: DJI's XMP RtkFlag and RtkStd* written with the σ's")
    s.add_argument("--rtk-single", type=int, default=0, metavar="N",
                   help="with --rtk: N photos lose the fix (single solution, metre noise, stated so)")
    s.add_argument("--rtk-false-fix", type=int, default=0, metavar="N",
                   help="with --rtk: N photos state a fixed solution but lie 1–3 m off (a wrong fix)")
    s.add_argument("--json", action="store_true", help="print the written paths and figures as one JSON document")
    s.set_defaults(func=_synth_photos)
