"""CLI verbs ``sitelens volume SCAN`` and ``sitelens synth scan OUT``."""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from sitelens.commands import seed
from sitelens.errors import InputError, SitelensError

if TYPE_CHECKING:
    from sitelens.volume.pipeline import VolumeResult

logger = logging.getLogger(__name__)

POINT_CLOUD_SUFFIXES = (".las", ".laz", ".ply")
BAG_SUFFIXES = (".bag", ".db3")


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {s!r}") from None
    return w, h


def add_commands(sub, synth_sub) -> None:
    p = sub.add_parser("volume", help="stockpile/object volumes from a depth scan folder, RealSense bag or point cloud")
    p.add_argument("scan", type=Path, help="scan folder, .bag/.db3 recording, or .las/.laz/.ply point cloud")
    p.add_argument("--grid", type=float, default=None,
                   help="grid cell size in metres (default: 0.10 for a depth scan; for a point cloud, "
                        "from its density: about 4 points a cell, 0.10 to 5)")
    p.add_argument("--fuse", action="store_true", help="poses from imu/gnss/tracking by the EKF instead of poses.txt")
    p.add_argument("--no-icp", action="store_true", help="do not refine neighbouring frames by ICP")
    p.add_argument("--ground", choices=("mlesac", "ransac"), default="mlesac", help="ground plane estimator (default mlesac)")
    p.add_argument("--keep-partial", action="store_true", help="also report objects cut by the scan's edge")
    p.add_argument("--max-pose-gap", type=float, default=None, metavar="S",
                   help="depth frames in a gap of the poses (or, with --fuse, of tracking.csv) longer than S seconds "
                        "(or 3 median pose intervals) are left out: tracking was lost there; in a keyframe trajectory "
                        "only where the camera moved over 5 cm or 2° across it (default 0.5)")
    p.add_argument("--out", type=Path, help="write volume.json, height_map.png, segmented.ply here")
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    p.set_defaults(func=cmd_volume)

    s = synth_sub.add_parser("scan", help="synthetic depth scan of piles with exact volumes")
    s.add_argument("out", type=Path, help="folder to write the scan in (a new or empty one)")
    s.add_argument("--seed", type=seed, default=0, help="random seed; the same seed writes the same scan (default 0)")
    s.add_argument("--frames", type=int, default=300, help="depth frames of the flight (default 300)")
    s.add_argument("--size", type=_size, default=(848, 480), help="WIDTHxHEIGHT (default 848x480)")
    s.add_argument("--site", type=_size, default=None, help="site size in metres WxH (default 20x14)")
    s.add_argument("--kinds", default=None,
                   help="comma-separated pile kinds (default: cone,gaussian,irregular,frustum,box,cylinder; "
                        "also spread, a low wide heap)")
    s.add_argument("--json", action="store_true", help="print the scan's folder, frames and exact piles as one JSON "
                                                       "document on stdout")
    s.set_defaults(func=cmd_synth_scan)


def cmd_volume(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises

    with sigterm_raises():     # before the heavy imports: a SIGTERM ends in one line and takes the temp folder
        return _volume(args)


def _volume(args: argparse.Namespace) -> int:
    from sitelens.volume.pipeline import measure_point_cloud, measure_scan

    from sitelens.volume.grid import MAX_GRID_M, MIN_GRID_M, SCAN_GRID_M
    from sitelens.volume.scan import MAX_POSE_GAP_S

    if args.grid is not None and not (0 < args.grid <= MAX_GRID_M):  # NaN fails this too
        raise InputError(f"--grid must be in (0, {MAX_GRID_M:g}] metres, got {args.grid}")
    if args.grid is not None and args.grid < MIN_GRID_M:  # 1e-300 overflowed the cell indices
        raise InputError(f"--grid must be at least {MIN_GRID_M:g} m (finer than any scan resolves), got {args.grid}")
    if args.max_pose_gap is None:
        args.max_pose_gap = MAX_POSE_GAP_S
    elif not (0 < args.max_pose_gap < float("inf")):
        raise InputError(f"--max-pose-gap must be a positive number of seconds, got {args.max_pose_gap}")
    src: Path = args.scan
    if args.grid is None and src.suffix.lower() not in POINT_CLOUD_SUFFIXES:
        args.grid = SCAN_GRID_M        # a point cloud's (None) follows its density
    if src.suffix.lower() in POINT_CLOUD_SUFFIXES and (args.fuse or args.no_icp):
        raise InputError(f"--{'fuse' if args.fuse else 'no-icp'}: only for a depth scan or a recording; "
                         f"{src} is a point cloud, measured as it is")
    if args.out:  # before the measuring: a folder in the way of an output file is refused at once
        from sitelens.volume.report import OUTPUT_NAMES, check_out_targets

        check_out_targets(args.out)
        out = Path(args.out).resolve()
        if any(out / n == src.resolve() for n in OUTPUT_NAMES.values()):
            raise InputError(f"--out: {args.out} would write {src.name} over the input {src}; choose another folder")
        depth = src.resolve() / "depth"
        if src.is_dir() and (out == depth or depth in out.parents):
            # height_map.png there would be read as a depth frame on the next run
            raise InputError(f"--out: {args.out} lies in the scan's depth frames {src / 'depth'}; choose another folder")
    if src.suffix.lower() in POINT_CLOUD_SUFFIXES:
        result = measure_point_cloud(src, grid_m=args.grid, ground_method=args.ground, keep_partial=args.keep_partial)
    elif src.suffix.lower() in BAG_SUFFIXES:
        result = _measure_recording(src, args)
    else:
        result = measure_scan(src, grid_m=args.grid, fuse=args.fuse, icp=not args.no_icp,
                              ground_method=args.ground, keep_partial=args.keep_partial,
                              max_pose_gap_s=args.max_pose_gap)
    doc = result.to_json()
    if args.out:
        from sitelens.volume.report import write_outputs

        paths = write_outputs(result, args.out)
        doc["outputs"] = {k: str(v) for k, v in paths.items()}
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        from sitelens.volume.report import object_notes

        print(f"{len(result.objects)} objects, ground plane {[round(v, 6) for v in doc['ground_plane']]}, "
              f"{result.frames} frames, grid {result.grid.cell:.2f} m, {doc['seconds'].get('total_s', 0):.1f} s")
        for o in result.objects:
            notes = "".join(f" ({n})" for n in object_notes(o))
            print(f"  #{o.id}: {o.volume_m3:.3f} ± {o.volume_error_m3:.3f} m³ (hull {o.volume_hull_m3:.3f} m³), "
                  f"footprint {o.footprint_m2:.2f} m², height {o.height_m:.2f} m, centroid "
                  f"[{o.centroid_m[0]:.2f}, {o.centroid_m[1]:.2f}, {o.centroid_m[2]:.2f}] m{notes}")
        n_cut = int(result.extra.get("objects_partial_left_out", 0))
        if n_cut:
            print(f"  {n_cut} object{'s' if n_cut > 1 else ''} cut by the scan's edge left out "
                  "(--keep-partial keeps them, marked partial)")
        if args.out:
            print(f"wrote {', '.join(doc['outputs'].values())}")
    return 0


def _naming_recording(e: SitelensError, scan: Path, src: Path) -> SitelensError:
    """``e`` with the paths into ``scan`` (the temp folder a recording was converted to, gone by
    the time the message is read) put as the recording ``src``: ``rec.db3 (converted:
    depth/000000.033000.png): …``. ``e`` itself when it names no such path."""
    msg = str(e)
    if str(scan) not in msg:
        return e
    msg = re.sub(re.escape(str(scan)) + r"/([^\s:,;()'\"]+)", lambda m: f"{src} (converted: {m.group(1)})", msg)
    try:
        return type(e)(msg.replace(str(scan), str(src)))
    except TypeError:  # pragma: no cover - an error class with other arguments: keep it as it is
        return e


def _measure_recording(src: Path, args: argparse.Namespace) -> VolumeResult:
    """Measure a RealSense recording: converted to a scan folder in a temp folder, measured there;
    the result's ``source`` and any error name the recording, not the temp folder."""
    import tempfile

    from sitelens.io.realsense import bag_to_scan
    from sitelens.volume.pipeline import measure_scan

    with tempfile.TemporaryDirectory(prefix="sitelens-bag-") as tmp:
        scan = Path(tmp) / "scan"
        try:    # converting too: a disk filling while depth PNGs are written names the recording
            scan = bag_to_scan(src, scan, max_pose_gap_s=args.max_pose_gap)
            if args.fuse:
                missing = [n for n in ("imu.csv", "tracking.csv") if not (scan / n).exists()]
                if missing:
                    advice = ("; measure it without --fuse, placed by its pose stream"
                              if (scan / "poses.txt").exists() else "")
                    raise InputError(f"{src}: --fuse needs the raw sensors imu.csv and tracking.csv, and the recording "
                                     f"carries no {' or '.join(missing)} (its depth and pose streams are read){advice}")
            elif not (scan / "poses.txt").exists():
                raise InputError(f"{src}: the recording has no pose stream, so its depth frames cannot be placed "
                                 "(record the tracking camera's pose stream too)")
            return measure_scan(scan, grid_m=args.grid, fuse=args.fuse, icp=not args.no_icp,
                                ground_method=args.ground, keep_partial=args.keep_partial, source=str(src),
                                max_pose_gap_s=args.max_pose_gap)
        except SitelensError as e:
            raise _naming_recording(e, scan, src) from None
        except OSError as e:   # a file of the conversion (a full disk): the recording's, by its name there
            where = str(e.filename or "")
            if not where.startswith(str(scan)):
                raise
            part = os.path.relpath(where, scan)
            raise OSError(e.errno, e.strerror, f"{src} (converted{': ' + part if part != '.' else ''})") from None


def cmd_synth_scan(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises

    with sigterm_raises():     # before the heavy imports: a SIGTERM while they load ends in one line too
        return _synth_scan(args)


def _synth_scan(args: argparse.Namespace) -> int:
    from sitelens.synth.scan import SynthScanConfig, synth_scan

    w, h = args.size
    kw = {}
    if args.site:
        kw["site_m"] = (float(args.site[0]), float(args.site[1]))
    if args.kinds is not None:
        kw["kinds"] = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
        if not kw["kinds"]:        # a scan with no pile measures nothing
            raise InputError(f"--kinds: name at least one pile kind, got {args.kinds!r}")
    truth = synth_scan(args.out, args.seed, SynthScanConfig(frames=args.frames, width=w, height=h, **kw))
    if args.json:
        print(json.dumps({"root": str(Path(args.out).resolve()), "truth": str(Path(args.out).resolve() / "truth.json"),
                          "frames": args.frames, "size_px": [w, h], "piles": truth["piles"]}))
        return 0
    print(f"wrote {args.frames} frames ({w}×{h}) and {len(truth['piles'])} piles to {args.out}: "
          + ", ".join(f"{p['kind']} {p['volume_m3']:.3f} m³" for p in truth["piles"]))
    return 0
