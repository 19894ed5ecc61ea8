"""CLI verb ``progress``: the as-planned IFC model against an as-built model (D4AR)."""
from __future__ import annotations

import argparse
import json
import math
import sys
from datetime import date
from pathlib import Path


def _date(text: str) -> date:
    """--as-of: a calendar date written YYYY-MM-DD (not 20260504, nor an ISO week date)."""
    from sitelens.progress.schedule import parse_day

    try:
        return parse_day(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}") from None


def _progress(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises
    from sitelens.errors import InputError

    # finite too: an infinity would reach progress.json as `Infinity`, which is not JSON
    if not (args.tolerance_m > 0 and math.isfinite(args.tolerance_m)):
        raise InputError(f"--tolerance-m: must be a finite number > 0 (metres), got {args.tolerance_m}")
    if args.overlays < 0:
        raise InputError(f"--overlays: must be ≥ 0, got {args.overlays}")
    if not (args.max_range_m > 0 and math.isfinite(args.max_range_m)):
        raise InputError(f"--max-range-m: must be a finite number > 0 (metres), got {args.max_range_m}")
    classes = tuple(c.strip() for c in args.classes.split(",") if c.strip()) if args.classes else None
    with sigterm_raises():   # before the heavy imports (see sigterm_raises)
        from sitelens.progress.pipeline import run_progress
        from sitelens.progress.status import StatusOptions

        res = run_progress(args.model, args.plan, out_dir=args.out, transform=args.transform, schedule=args.schedule,
                           as_of=args.as_of, classes=classes, options=StatusOptions(tolerance_m=args.tolerance_m,
                                                                                     max_range_m=args.max_range_m),
                           overlays=args.overlays, refine=args.refine)
    r = res.report
    if args.json:
        json.dump(r, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    a = r["alignment"]
    icp = a.get("icp")
    lines = [f"progress: {res.out_dir}",
             f"plan: {Path(r['plan']).name} ({r['schema']}), {len(r['elements'])} elements; placed by {a['method']}"
             + (f" (ICP {icp['shift_m']:.2f} m, {icp['rotation_deg']:.2f}°, rms {icp['rms_before_m']:.3f} → "
                f"{icp['rms_after_m']:.3f} m)" if icp and icp["accepted"] else "")
             + (f" — {icp['note']}" if icp and not icp["accepted"] else ""),
             "status: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in r["counts"].items()),
             f"as-built points: {r['points_total']}, on the plan {r['points_on_plan']}, unplanned {r['points_unplanned']}"]
    if r["schedule"]:
        lines.append(f"against the schedule on {r['as_of']}: "
                     + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in r["states"].items()))
    if r["picture"]:
        lines.append(f"picture: {res.out_dir / r['picture']}")
    print("\n".join(lines))
    return 0


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("progress", help="as-planned IFC against the as-built model: per-element status, "
                                        "schedule states, overlays on the photos")
    p.add_argument("model", type=Path, metavar="MODEL", help="a folder written by `sitelens reconstruct`")
    p.add_argument("plan", type=Path, metavar="PLAN_IFC", help="the as-planned IFC file")
    p.add_argument("--out", type=Path, help="output folder (default MODEL/progress; replaced only on success)")
    p.add_argument("--transform", type=Path, metavar="JSON",
                   help="place the plan by {enu_from_plan: 4x4} or {pairs: [{plan_m, enu_m}, …]} instead of "
                        "the IFC's georeference")
    p.add_argument("--schedule", type=Path, metavar="CSV", help="planned finish per element: guid or name, planned_finish")
    p.add_argument("--as-of", type=_date, help="the day to report: the schedule is read against it and photos taken "
                                              "after it are left out (default: the photos' latest date)")
    p.add_argument("--classes", help="IFC classes to assess, comma-separated (default: every physical element)")
    p.add_argument("--tolerance-m", type=float, default=0.2, help="as-built point to plan surface distance (m, default 0.2)")
    p.add_argument("--overlays", type=int, default=6, help="photos to draw the plan over (default 6)")
    p.add_argument("--max-range-m", type=float, default=80.0,
                   help="farthest a photo counts as seeing a surface (m, plan frame, default 80; raise it for drone photos)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--refine", dest="refine", action="store_true", default=None,
                   help="correct the plan's placement by ICP (default: unless the model is aligned to control "
                        "points or --transform places the plan)")
    g.add_argument("--no-refine", dest="refine", action="store_false")
    p.add_argument("--json", action="store_true", help="print progress.json on stdout")
    p.set_defaults(func=_progress)
