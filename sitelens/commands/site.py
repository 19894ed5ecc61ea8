"""Verbs that set a site up: ``site init``, ``reference add``, ``markers add``."""
from __future__ import annotations

import argparse
import json
import math
import sys

from sitelens.errors import InputError


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return vals


def cmd_site_init(args: argparse.Namespace) -> int:
    from sitelens.io.drawing import load_drawing
    from sitelens.site import FacadeGeo, Site

    geo = None
    if (args.geo is None) != (args.azimuth is None):
        raise InputError("--geo and --azimuth: give both to georeference the drawing plane, or neither")
    if args.geo is not None:
        lat, lon, alt = _floats(args.geo, 3, "--geo")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise InputError(f"--geo: latitude/longitude out of range: {lat}, {lon}")
        if not math.isfinite(args.azimuth):
            raise InputError("--azimuth: must be a finite number of degrees")
        geo = FacadeGeo(lat=lat, lon=lon, alt=alt, azimuth_deg=float(args.azimuth) % 360.0)
    intr = None
    if args.camera:
        from sitelens.geo.camera import Intrinsics

        intr = Intrinsics.from_json(args.camera)      # validated before anything is written
    from sitelens.cli import sigterm_raises

    with sigterm_raises(preload_pycolmap=False):    # SIGTERM: the temp folder goes, one line, 143
        raster = load_drawing(args.drawing, args.px_per_m, page=args.page, dpi=args.dpi)
        site = Site.init(args.site, raster.image, raster.px_per_m, name=args.name, geo=geo,
                         camera_file=args.camera if intr is not None else None)
    w_m, h_m = site.drawing_size_m
    print(f"site {site.root}: drawing {site.config.width_px}x{site.config.height_px} px "
          f"= {w_m:.2f} x {h_m:.2f} m at {site.config.px_per_m:g} px/m"
          + (f", facade georeferenced at {geo.lat:.6f}, {geo.lon:.6f}, azimuth {geo.azimuth_deg:g} deg" if geo else ""))
    ox, oy = raster.origin_m       # a DXF's: its extents' corner, y less one pixel; (0, 0) otherwise
    if (ox, oy) != (0.0, 0.0) and max(abs(ox), abs(oy + 1.0 / raster.px_per_m)) > 1.0 / raster.px_per_m:
        print(f"  drawing metres count from the drawing's bottom-left corner, the DXF's ({ox:.3f}, {oy:.3f}) m: "
              "subtract that from the DXF's coordinates for reference pairs and marker maps")
    return 0


def cmd_reference_add(args: argparse.Namespace) -> int:
    from sitelens.register.site_setup import add_reference
    from sitelens.site import Site

    site = Site.open(args.site)
    res = add_reference(site, args.image, args.pairs, ref_id=args.id)
    if args.json:
        json.dump({"id": res.id, "keypoints": res.keypoints, "H_drawing_from_ref": res.H_drawing_from_ref.tolist(),
                   "residuals_cm": res.residuals_cm.round(3).tolist(),
                   "residual_max_cm": float(res.residuals_cm.max())}, sys.stdout)
        print()
        return 0
    print(f"reference {res.id}: {res.width}x{res.height} px, {len(res.residuals_cm)} pairs"
          + (f", {res.keypoints} SIFT keypoints" if res.keypoints is not None else ""))
    for i, r in enumerate(res.residuals_cm):
        print(f"  pair {i:2d}: residual {r:6.2f} cm")
    print(f"  max {res.residuals_cm.max():.2f} cm, rms {float((res.residuals_cm ** 2).mean() ** 0.5):.2f} cm")
    return 0


def cmd_markers_add(args: argparse.Namespace) -> int:
    from sitelens.register.site_setup import add_markers
    from sitelens.site import Site

    site = Site.open(args.site)
    n = add_markers(site, args.map)
    print(f"marker map of {site.root}: {n} markers")
    return 0


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("site", help="create a site folder and its store")
    ps = p.add_subparsers(dest="site_cmd", metavar="ACTION", required=True)
    q = ps.add_parser("init", help="create a site from a drawing (image, DXF or PDF)")
    q.add_argument("site", help="site folder to create")
    q.add_argument("--drawing", required=True, help="drawing: PNG/JPEG/TIFF raster, DXF or PDF")
    q.add_argument("--px-per-m", type=float, required=True,
                   help="drawing pixels per metre of the raster (a DXF is rendered at it; a PDF is rendered at "
                        "--dpi, so px/m = dpi / 0.0254 / the drawing's scale, e.g. 150 dpi at 1:100 → 59.06)")
    q.add_argument("--page", type=int, default=0, help="PDF: the page, numbered from 0 (default 0)")
    q.add_argument("--dpi", type=float, default=150.0, help="PDF: the resolution it is rendered at (default 150)")
    q.add_argument("--geo", metavar="LAT,LON,ALT", help="WGS84 position of the drawing origin (bottom-left); ALT in m, in the "
                   "datum of the drone's abs_alt (above sea level for DJI logs)")
    q.add_argument("--azimuth", type=float, metavar="DEG", help="compass bearing of the drawing's +x axis, degrees")
    q.add_argument("--name", help="site name (default: folder name)")
    q.add_argument("--camera", help='drone camera intrinsics JSON {"width","height","fx","fy","cx","cy"}')
    q.set_defaults(func=cmd_site_init)

    p = sub.add_parser("reference", help="register reference photos onto the drawing")
    ps = p.add_subparsers(dest="ref_cmd", metavar="ACTION", required=True)
    q = ps.add_parser("add", help="add a reference photo from >= 4 pixel<->drawing pairs")
    q.add_argument("site")
    q.add_argument("image")
    q.add_argument("--pairs", required=True, help='JSON list [{"px": [u, v], "drawing_m": [x, y]}, ...]')
    q.add_argument("--id", help="reference id (default: the image's file name)")
    q.add_argument("--json", action="store_true", help="print one JSON document")
    q.set_defaults(func=cmd_reference_add)

    p = sub.add_parser("markers", help="the site's ArUco marker map")
    ps = p.add_subparsers(dest="markers_cmd", metavar="ACTION", required=True)
    q = ps.add_parser("add", help="store the marker map (replaces any earlier one)")
    q.add_argument("site")
    q.add_argument("map", help='JSON {"dictionary": "DICT_4X4_50", "markers": [{"id": 7, "corners_drawing_m": [[x, y] x4]}]}')
    q.set_defaults(func=cmd_markers_add)
