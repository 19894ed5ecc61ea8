"""CLI verbs of the edge server: ``serve``, ``stream``, ``token create|list|revoke``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the edge server (live streams, REST API, live pages) for sites")
    p.add_argument("sites", nargs="+", type=Path, metavar="SITE", help="site folder(s) to serve")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 picks a free one)")
    p.add_argument("--method", default="auto", choices=("auto", "features", "fiducial", "gps"),
                   help="registration method on keyframes (default auto)")
    p.add_argument("--every-frame", action="store_true",
                   help="run the keyframe method on every frame instead of tracking between keyframes")
    p.add_argument("--keyframe-interval", type=int, default=10, help="re-localise every N frames (default 10)")
    p.add_argument("--no-auth", action="store_true", help="no tokens needed (local experiments only)")
    p.add_argument("--max-frame-mib", type=float, default=8.0,
                   help="largest stream message (header + image) in MiB (default 8)")
    p.add_argument("--max-frame-megapixels", type=float, default=64.0,
                   help="largest frame decoded, width × height in millions of pixels, read from the image's "
                        "header before decoding (default 64)")
    p.add_argument("--tokens-per-stream", type=int, default=2,
                   help="frames a client may have in flight on one stream (default 2)")
    p.set_defaults(func=_serve)

    p = sub.add_parser("stream", help="replay a video or frame folder to a server's stream endpoint, as a drone would")
    p.add_argument("url", metavar="URL", help="ws://HOST:PORT/api/sites/SITE/stream (or http://HOST:PORT/sites/SITE)")
    p.add_argument("source", type=Path, metavar="SOURCE", help="an MP4, a folder of frames, or a synthetic scene folder")
    p.add_argument("--telemetry", type=Path, help="telemetry for the frames (DJI .SRT or CSV), matched by time")
    p.add_argument("--fps", type=float,
                   help="frames per second to offer the frames at (default: the source's own rate). Frame times, "
                        "and so telemetry matching, always come from the source's own rate (a video's, or the "
                        "fps of scene.json); a frame folder has none, nor has a video without one: there "
                        "--fps sets both (default 30)")
    p.add_argument("--token", help="an operator token of the site")
    p.add_argument("--max-frames", type=int, help="replay only the first N frames (N >= 1)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    p.set_defaults(func=_stream)

    p = sub.add_parser("token", help="manage a site's access tokens")
    tsub = p.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    c = tsub.add_parser("create", help="create a token (printed once; only its hash is stored)")
    c.add_argument("site", type=Path, metavar="SITE", help="the site folder")
    c.add_argument("--role", required=True, choices=("operator", "viewer"),
                   help="operator: stream and annotate; viewer: read only")
    c.add_argument("--label", default="", help="a note on who holds it")
    c.add_argument("--json", action="store_true", help="print {site, role, token} as JSON")
    c.set_defaults(func=_token_create)
    c = tsub.add_parser("list", help="the site's tokens: id, role, label, created (never the tokens themselves)")
    c.add_argument("site", type=Path, metavar="SITE", help="the site folder")
    c.add_argument("--json", action="store_true", help="print them as a JSON list")
    c.set_defaults(func=_token_list)
    c = tsub.add_parser("revoke", help="delete a token: requests with it are refused from then on")
    c.add_argument("site", type=Path, metavar="SITE", help="the site folder")
    c.add_argument("token", metavar="TOKEN", help="the token, or its id from 'sitelens token list'")
    c.set_defaults(func=_token_revoke)


def _serve(args: argparse.Namespace) -> int:
    import math

    from sitelens.errors import InputError
    from sitelens.server.runner import serve
    from sitelens.server.settings import Settings

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port: must be 0..65535, got {args.port}")
    if args.keyframe_interval < 1:           # (Settings would name its own field)
        raise InputError(f"--keyframe-interval: must be at least 1, got {args.keyframe_interval}")
    for opt, v in (("--max-frame-mib", args.max_frame_mib), ("--max-frame-megapixels", args.max_frame_megapixels)):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"{opt}: must be a positive number, got {v}")
    if args.tokens_per_stream < 1:
        raise InputError(f"--tokens-per-stream: must be at least 1, got {args.tokens_per_stream}")
    max_bytes = int(args.max_frame_mib * 1024 * 1024)
    max_pixels = int(args.max_frame_megapixels * 1e6)
    if max_bytes < 1024 or max_pixels < 1:
        raise InputError("--max-frame-mib/--max-frame-megapixels: too small for any frame")
    settings = Settings(site_dirs=tuple(args.sites), auth=not args.no_auth, registration=args.method,
                        live_mode="every" if args.every_frame else "track",
                        keyframe_interval=args.keyframe_interval, max_frame_bytes=max_bytes,
                        max_frame_pixels=max_pixels, tokens_per_stream=args.tokens_per_stream)
    serve(args.sites, args.host, args.port, settings=settings)
    return 0


def stream_url(url: str) -> str:
    """Accept ``ws://…/api/sites/S/stream`` as is, and turn ``http://host/sites/S[...]`` into it."""
    import re

    from sitelens.errors import InputError

    if url.startswith(("ws://", "wss://")):
        return url
    m = re.match(r"^(https?)://([^/]+)/(?:api/)?sites/([^/?#]+)", url)
    if not m:
        raise InputError(f"URL: expected ws://HOST:PORT/api/sites/SITE/stream, got {url!r}")
    scheme = "wss" if m.group(1) == "https" else "ws"
    return f"{scheme}://{m.group(2)}/api/sites/{m.group(3)}/stream"


def _stream(args: argparse.Namespace) -> int:
    import math

    from sitelens.errors import InputError
    from sitelens.stream_client import format_summary, redact_url, stream

    if args.fps is not None and not (args.fps > 0 and math.isfinite(args.fps)):
        raise InputError(f"--fps: must be a positive number, got {args.fps}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames: must be at least 1, got {args.max_frames}")
    # an http:// URL is turned into the ws:// one without its query: no token in its error either
    url = args.url if args.url.startswith(("ws://", "wss://")) else stream_url(redact_url(args.url))
    summary = stream(url, args.source, telemetry=args.telemetry, fps=args.fps,
                     token=args.token, progress=True, max_frames=args.max_frames)
    if args.json:
        print(json.dumps(summary.to_json(), indent=2))
    else:
        print(format_summary(summary))
    # a run that did not complete (closed by the server, stopped offering early, nothing answered)
    # is a failure: exit 1, and say why on stderr
    why = None
    if summary.closed_reason is not None:
        why = f"the server closed the stream: {summary.closed_reason}"
    elif summary.frames_in_source is not None and summary.frames_offered < summary.frames_in_source:
        why = f"only {summary.frames_offered} of {summary.frames_in_source} frames were offered"
    elif summary.answered == 0:
        why = "no frame was answered"
    if why is not None:
        print(f"sitelens: the stream did not complete: {why}", file=sys.stderr)
        return 1
    return 0


def _token_create(args: argparse.Namespace) -> int:
    from sitelens.server.auth import create_token
    from sitelens.site import Site

    site = Site.open(args.site)
    try:
        token = create_token(site, args.role, label=args.label)
    finally:
        site.close()
    if args.json:
        print(json.dumps({"site": site.config.name, "role": args.role, "token": token}))
    else:
        print(token)
        print(f"({args.role} token for site {site.config.name!r}; shown once, only its SHA-256 is stored)",
              file=sys.stderr)
    return 0


def _token_list(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from sitelens.server.auth import list_tokens
    from sitelens.site import Site

    site = Site.open(args.site)
    try:
        tokens = list_tokens(site)
    finally:
        site.close()
    if args.json:
        print(json.dumps([asdict(t) for t in tokens], indent=2))
        return 0
    if not tokens:
        print(f"site {site.config.name!r} has no tokens", file=sys.stderr)
    for t in tokens:
        print(f"{t.id}  {t.role:<8}  {t.created}  {t.label}")
    return 0


def _token_revoke(args: argparse.Namespace) -> int:
    from sitelens.server.auth import revoke_token
    from sitelens.site import Site

    site = Site.open(args.site)
    try:
        info = revoke_token(site, args.token)
    finally:
        site.close()
    print(f"revoked {info.role} token {info.id}" + (f" ({info.label})" if info.label else "")
          + f" of site {site.config.name!r}; streams already open with it run on until they end", file=sys.stderr)
    return 0
