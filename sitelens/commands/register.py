"""Verbs ``register`` (frames onto the drawing) and ``eval register`` (against a synthetic truth)."""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from sitelens.errors import InputError

logger = logging.getLogger(__name__)

#: Frames matched to telemetry by time ``index / --fps`` that span less than this share of the
#: telemetry's duration are warned of: frames taken out of a video at another rate than --fps
#: (1 frame a second, against the default 30) all get the first seconds' positions otherwise.
MIN_SPAN_SHARE = 0.1
#: the picture formats ``eval register --plot`` writes (by the file name's suffix)
PLOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".svg", ".pdf")


def telemetry_span_warnings(n_frames: int, fps: float, telemetry_s: float, unmatched: int, source: str) -> list[str]:
    """What is suspicious about matching ``n_frames`` frames at ``fps`` to a telemetry log of
    ``telemetry_s`` seconds, of which ``unmatched`` frames found no record (one line each)."""
    out = []
    frames_s = (n_frames - 1) / fps
    if n_frames >= 10 and telemetry_s > 0 and frames_s < MIN_SPAN_SHARE * telemetry_s:
        out.append(f"--fps: {n_frames} frames at {fps:g} frames/s span {frames_s:.1f} s of the {telemetry_s:.1f} s "
                   f"in {source}; they get the positions of its first {frames_s:.1f} s. If the frames were "
                   "taken from the video at another rate, give that rate with --fps")
    if unmatched:
        out.append(f"--telemetry: {unmatched} of {n_frames} frames have no record in {source} within 1 s "
                   f"(frames at {fps:g} frames/s run to {frames_s:.1f} s, the telemetry to {telemetry_s:.1f} s)")
    return out


def check_out_apart(out: Path, site: Path, frames: list[str], *, telemetry: str | None, camera: str | None,
                    option: str = "--out") -> None:
    """InputError unless the file ``out`` that ``option`` writes is apart from what the run
    reads: not a frame, the telemetry or the camera file, and not in the site folder (its store,
    drawing and reference images: replacing the store by JSON lines would lose every
    registration)."""
    o = out.resolve()
    given = {Path(f).resolve(): f"frame {f}" for f in frames}
    given.update({Path(v).resolve(): f"--{k} {v}" for k, v in (("telemetry", telemetry), ("camera", camera)) if v})
    if o in given:
        raise InputError(f"{option}: {out} is the {given[o]} this run reads; give another file name")
    s = site.resolve()
    if o == s or s in o.parents:
        raise InputError(f"{option}: {out} lies in the site folder {site}; write it outside")


#: What ``register --footprints`` writes (OpenCV chooses the format by the suffix).
FOOTPRINT_SUFFIXES = (".png", ".jpg", ".jpeg")


def _check_picture_file(path: str, option: str, suffixes: tuple[str, ...], *, folder_must_exist: bool = True) -> None:
    """InputError naming ``option`` unless ``path`` can be written as a picture: a file name (not
    a folder) ending in one of ``suffixes`` (the writer chooses the format by it), in a folder
    that exists unless ``folder_must_exist`` is False (the writer makes it)."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {path}: a folder; give a file name ending {', '.join(suffixes)}")
    if p.suffix.lower() not in suffixes:
        raise InputError(f"{option} {path}: give a file name ending {', '.join(suffixes)} (the picture's format)")
    if folder_must_exist and not p.resolve().parent.is_dir():
        raise InputError(f"{option}: folder {p.resolve().parent} does not exist")


def text_problem(text: str) -> str | None:
    """Why ``text`` (a file or flight name) cannot be stored and exported, or None: it must be
    UTF-8 (a Latin-1 name from a camera card is not: Python gives its bytes as lone surrogates)
    and pass the rule of every stored text (:func:`sitelens.text.plain_text`)."""
    from sitelens.text import text_problem as problem

    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid UTF-8 (rename it)"
    why = problem(text, "name")
    return None if why is None else why.removeprefix("name: ")


def _shown(text: str) -> str:
    return repr(text.encode("utf-8", "surrogateescape").decode("utf-8", "replace"))


def register_frames(args: argparse.Namespace) -> int:
    from sitelens.outdir import sigterm_raises

    with sigterm_raises(preload_pycolmap=False):   # SIGTERM: one line, exit 143, no temp file left
        return _register_frames(args)


def _register_frames(args: argparse.Namespace) -> int:
    from sitelens.site import Site
    from sitelens.store import FlightRow, RegistrationRow

    if not (math.isfinite(args.fps) and args.fps > 0):   # NaN/inf would fail deep in the telemetry match
        raise InputError(f"--fps: must be a positive number of frames per second, got {args.fps}")
    if args.out and Path(args.out).is_dir():
        raise InputError(f"--out: {args.out} is a folder; give the name of the JSON lines file to write")
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise InputError(f"--out: folder {Path(args.out).resolve().parent} does not exist")
    if args.out:
        check_out_apart(Path(args.out), Path(args.site), args.frames, telemetry=args.telemetry, camera=args.camera)
    if args.workers is not None and args.scheduler != "local":   # in process, or the cluster's own workers
        raise InputError("--workers: only with --scheduler local (worker processes on this machine)"
                         + (f"; the workers of {args.scheduler} are the cluster's" if args.scheduler else ""))
    if args.footprints:
        _check_picture_file(args.footprints, "--footprints", FOOTPRINT_SUFFIXES)
        check_out_apart(Path(args.footprints), Path(args.site), args.frames, telemetry=args.telemetry,
                        camera=args.camera, option="--footprints")
        if args.out and Path(args.out).resolve() == Path(args.footprints).resolve():
            raise InputError(f"--footprints: {args.footprints} is the --out file; give another file name")
    # names are stored and exported (XML, JSON): checked before any work, not after it
    for f in args.frames:
        why = text_problem(f)
        if why:
            raise InputError(f"frame {_shown(f)}: its name {why}")
    if args.flight is not None and (text_problem(args.flight) or not args.flight.strip()):
        raise InputError(f"--flight {_shown(args.flight)}: {text_problem(args.flight) or 'is blank'}")
    site = Site.open(args.site)
    site.store                                     # opened and checked: an unreadable store fails here, before any work
    if args.camera:
        from sitelens.geo.camera import Intrinsics

        Intrinsics.from_json(args.camera)          # a bad camera file fails here, before any work
    from sitelens.register.pipeline import check_site_can

    # without what the method registers with, every frame would fail alike, and the run exit 0
    check_site_can(site, args.method, camera_given=bool(args.camera))
    if args.method == "gps" and not args.telemetry:
        raise InputError("--method gps: needs the flight's telemetry (--telemetry FILE.SRT or .csv)")
    telemetry = None
    if args.telemetry:
        from sitelens.io.telemetry import read_telemetry

        telemetry = read_telemetry(args.telemetry, fps=args.fps)
    from sitelens.register.batch import register_batch   # checks the frames and --workers

    recs = None
    if telemetry is not None:
        recs = [telemetry.for_frame(i, args.fps) for i in range(len(args.frames))]
        for line in telemetry_span_warnings(len(args.frames), args.fps, telemetry.duration_s,
                                            sum(r is None for r in recs), args.telemetry):
            logger.warning("%s", line)
    batch = register_batch(args.site, list(args.frames), method=args.method, telemetry=recs, camera=args.camera,
                           scheduler=args.scheduler, workers=2 if args.workers is None else args.workers)
    results, bad = batch.results, batch.unreadable
    if args.scheduler:
        print(f"Dask ({batch.scheduler}): {batch.workers} workers, {batch.frames_per_s:.1f} frames/s", file=sys.stderr)
    if not args.json:
        for d in results:
            if d["ok"]:
                c = d["center_drawing_m"]
                est = d.get("error_estimate_cm")    # None: cannot tell (one marker, say)
                inl = "" if d["method"] == "gps" else f"{d['inliers']} inliers, "   # gps matches nothing
                print(f"{d['frame']}: {d['method']} ok, centre ({c[0]:.2f}, {c[1]:.2f}) m, {inl}"
                      f"est. error {'n/a' if est is None else f'{est:.1f} cm'}, {d['latency_ms']:.0f} ms")
            else:
                print(f"{d['frame']}: {d['method']} not registered: {d['reason']}")
    # every output is written whole beside its place first, then swapped in and the flight
    # stored together (_install): a failure anywhere leaves the old files and the store as they were
    tmps: list[tuple[Path, Path]] = []
    try:
        if args.out:
            out_tmp = Path(args.out + ".tmp")
            tmps.append((out_tmp, Path(args.out)))
            try:
                out_tmp.write_text("".join(json.dumps(d) + "\n" for d in results))
            except OSError as e:
                raise InputError(f"--out {args.out}: cannot be written: {e.strerror or e}") from None
        if args.footprints:      # the drawing with each registered frame's footprint, coloured by method
            from sitelens.register.footprints import write_footprints
            from sitelens.register.result import Registration

            fp = Path(args.footprints)
            fp_tmp = fp.with_suffix(".tmp" + fp.suffix)
            tmps.append((fp_tmp, fp))
            write_footprints(fp_tmp, site.drawing(), site.config.px_per_m,
                             [Registration.from_json(d) for d in results if d["ok"]], shown_as=fp)
        flight_name = args.flight or Path(args.frames[0]).parent.name or "flight"
        if text_problem(flight_name):         # the frames' folder named the flight
            flight_name = "flight"

        def store() -> None:
            with site.store.session() as s:
                flight = FlightRow(name=flight_name, source="register")
                s.add(flight)
                s.flush()
                for i, d in enumerate(results):
                    s.add(RegistrationRow(flight_id=flight.id, index=i, frame=d["frame"], ok=d["ok"], result=d))
        _install(tmps, store)
    finally:
        for tmp, _ in tmps:
            tmp.unlink(missing_ok=True)
    if args.json:
        json.dump(results, sys.stdout)
        print()
    else:
        n_ok = sum(d["ok"] for d in results)
        print(f"{n_ok}/{len(results)} frames registered", file=sys.stderr)
    if bad:
        print(f"sitelens: error: {bad[0]}" + (f" (and {len(bad) - 1} more unreadable frames)" if len(bad) > 1 else ""),
              file=sys.stderr)
        return 2
    return 0


def _install(pairs: list[tuple[Path, Path]], commit) -> None:
    """Rename each finished temp file over its final name and run ``commit`` (the store's write),
    as one step: each file the run replaces is first moved aside, and on any failure (a rename, the
    store) the files are put back as they were and nothing new stays; the moved-aside files go
    only after everything succeeded."""
    import os
    import uuid

    moved: list[tuple[Path, Path | None]] = []
    try:
        for tmp, final in pairs:
            backup = None
            if final.exists():
                backup = final.with_name(f".{final.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
                final.replace(backup)
            moved.append((final, backup))
            tmp.replace(final)
        commit()
    except BaseException:
        for final, backup in reversed(moved):
            if backup is not None:
                backup.replace(final)
            else:
                final.unlink(missing_ok=True)
        raise
    for _, backup in moved:
        if backup is not None:
            backup.unlink(missing_ok=True)


def eval_register(args: argparse.Namespace) -> int:
    from sitelens.register.evaluate import evaluate_scene, plot_cdf

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames: must be 1 or more, got {args.max_frames}")
    if args.plot:     # checked before the evaluation runs (plot_cdf makes the folder)
        _check_picture_file(args.plot, "--plot", PLOT_SUFFIXES, folder_must_exist=False)
    methods = [m.strip() for m in args.method.split(",")]
    from sitelens.outdir import sigterm_raises

    with sigterm_raises(preload_pycolmap=False):    # SIGTERM: the site being built beside the scene goes
        results = [evaluate_scene(args.scene, m, max_frames=args.max_frames) for m in methods]
    plot = plot_cdf(results, args.plot) if args.plot else None
    if args.json:
        doc = results[0].to_json(detail=args.detail) if len(results) == 1 else {r.method: r.to_json(detail=args.detail) for r in results}
        json.dump(doc, sys.stdout, indent=1)
        print()
        return 0
    for r in results:
        print(format_eval(r))
    if plot is not None:
        print(f"CDF plot: {plot}")
    return 0


def format_eval(r) -> str:
    lines = [f"{r.method}: {r.registered}/{r.frames} frames registered ({100 * r.registered_fraction:.1f}%), "
             f"{r.total.n} test points",
             f"  error cm     p50 {r.total.p50_cm:7.2f}  p90 {r.total.p90_cm:7.2f}  p95 {r.total.p95_cm:7.2f}  max {r.total.max_cm:7.2f}",
             f"  horizontal   p50 {r.horizontal.p50_cm:7.2f}  p90 {r.horizontal.p90_cm:7.2f}  p95 {r.horizontal.p95_cm:7.2f}  max {r.horizontal.max_cm:7.2f}",
             f"  vertical     p50 {r.vertical.p50_cm:7.2f}  p90 {r.vertical.p90_cm:7.2f}  p95 {r.vertical.p95_cm:7.2f}  max {r.vertical.max_cm:7.2f}",
             f"  < 1 cm {100 * r.fraction_below_1cm:.1f}%   < 10 cm {100 * r.fraction_below_10cm:.1f}%",
             f"  ms/frame median {r.ms_per_frame_median:.1f}  p95 {r.ms_per_frame_p95:.1f}  "
             + "  ".join(f"{k} {v:.1f}" for k, v in r.breakdown_ms_median.items()),
             f"  error estimate vs true error: Spearman {r.error_estimate_spearman if r.error_estimate_spearman is not None else float('nan'):.2f}"]
    return "\n".join(lines)


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("register", help="register drone frames onto the site's drawing")
    p.add_argument("site")
    p.add_argument("frames", nargs="+", metavar="FRAME")
    p.add_argument("--method", default="auto", choices=["gps", "fiducial", "features", "auto"], help="default: auto (fiducial where two or more markers are seen, else features; a lone marker "
                   "where features fail)")
    p.add_argument("--telemetry", help="DJI .SRT or CSV telemetry of the flight")
    p.add_argument("--camera", help='camera intrinsics JSON {"width","height","fx","fy","cx","cy"} (gps method; default SITE/camera.json)')
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the frames (default 30), to match them to telemetry by time "
                                                               "(frame i at i / fps s); frames taken from a video at 1 a second: --fps 1")
    p.add_argument("--flight", help="flight name in the store")
    p.add_argument("--out", help="write one JSON object per frame (JSON lines) here")
    p.add_argument("--json", action="store_true", help="print one JSON list of the per-frame results")
    p.add_argument("--footprints", metavar="PNG", help="draw each registered frame's footprint on the drawing "
                                                       "(coloured by method) into this picture (.png or .jpg)")
    p.add_argument("--scheduler", help='register on Dask: "local" (worker processes on this machine) or a '
                                       "scheduler address (tcp://host:8786; workers must see the same files)")
    p.add_argument("--workers", type=int, default=None, help="worker processes with --scheduler local (default 2)")
    p.set_defaults(func=register_frames)

    p = sub.add_parser("eval", help="measure a pipeline against a synthetic scene's ground truth")
    ps = p.add_subparsers(dest="eval_kind", metavar="KIND", required=True)
    q = ps.add_parser("register", help="drawing error of a registration method")
    q.add_argument("scene")
    q.add_argument("--method", default="features", help="gps|fiducial|features|auto, or several comma-separated "
                                                         "(default: features)")
    q.add_argument("--max-frames", type=int)
    q.add_argument("--plot", help="write the error CDF (PNG)")
    q.add_argument("--detail", action="store_true", help="with --json: per-frame detail")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=eval_register)
