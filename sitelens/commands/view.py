"""CLI verb ``view``: browse a reconstruction model in the browser (points, camera frustums, photos)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, got {text!r}") from None
    if not (64 <= w <= 8192 and 64 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"each side must be 64..8192 px, got {text!r}")
    return w, h


def _view(args: argparse.Namespace) -> int:
    from sitelens.errors import InputError
    from sitelens.server.model_viewer import check_model_dir, screenshot, serve_model

    check_model_dir(args.model)          # one-line error before any server or browser starts
    if args.select and not args.screenshot:
        raise InputError("--select: only with --screenshot (in the browser, add ?select=NAME to the URL)")
    if args.screenshot is None:
        if not 0 <= args.port <= 65535:
            raise InputError(f"--port: must be 0..65535, got {args.port}")
        if args.host not in ("127.0.0.1", "localhost", "::1"):
            print(f"sitelens: warning: the viewer has no login; anyone who reaches {args.host}:{args.port} "
                  "sees the model and its photo thumbnails", file=sys.stderr)
        serve_model(args.model, args.host, args.port)
        return 0
    w, h = args.size
    res = screenshot(args.model, args.screenshot, width=w, height=h, select=args.select)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"wrote {res['png']} ({w}x{h} px): {res['points']} points, {res['frustums']} cameras"
              + (f", looking through {res['selected']}" if res["selected"] else ""))
    return 0


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="3D viewer of a model folder: points, camera frustums with their photos")
    p.add_argument("model", type=Path, metavar="MODEL", help="a folder written by `sitelens reconstruct`")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; the viewer has no login, so other "
                        "addresses expose the model to everyone who reaches them)")
    p.add_argument("--port", type=int, default=8766, help="port (default 8766; 0 picks a free one)")
    p.add_argument("--screenshot", type=Path, metavar="PNG",
                   help="render the page in headless chromium, write PNG and exit (no server left running)")
    p.add_argument("--size", type=_size, default=(1280, 800), metavar="WxH",
                   help="screenshot size in pixels (default 1280x800)")
    p.add_argument("--select", metavar="IMAGE", help="with --screenshot: look through this photo's camera")
    p.add_argument("--json", action="store_true", help="with --screenshot: print the result as JSON")
    p.set_defaults(func=_view)
