"""Verb ``gabriel``: the registration as a Gabriel 5.x cognitive engine (extra ``sitelens[gabriel]``)."""
from __future__ import annotations

import argparse


def cmd_gabriel(args: argparse.Namespace) -> int:
    from sitelens.server.gabriel_engine import run_engine

    run_engine(args.site, args.port, method=args.method, track=args.track, camera=args.camera)
    return 0


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gabriel", help="serve the site's registration as a Gabriel cognitive engine (localhost)")
    p.add_argument("site")
    p.add_argument("--port", type=int, default=9099, help="port (default 9099)")
    p.add_argument("--method", default="auto", choices=["gps", "fiducial", "features", "auto"])
    p.add_argument("--track", action="store_true", help="track frames between keyframes by optical flow")
    p.add_argument("--camera", help="camera intrinsics JSON (gps method)")
    p.set_defaults(func=cmd_gabriel)
