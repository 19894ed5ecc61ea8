"""``sitelens synth facade OUT``: write a synthetic facade scene (docs/SCENE_FORMAT.md)."""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from sitelens.commands import seed
from sitelens.errors import InputError


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = synth_sub.add_parser("facade", help="a facade, its drawing, reference photos, markers and a drone flight with exact truth",
                             description="Write a synthetic facade scene with exact ground truth (layout: docs/SCENE_FORMAT.md).")
    p.add_argument("out", type=Path, help="output folder (must not exist or be empty)")
    p.add_argument("--seed", type=seed, default=0, help="random seed; the same seed writes the same scene (default 0)")
    p.add_argument("--frames", type=int, default=120, help="frames of the flight (default 120, at most 10000)")
    p.add_argument("--size", type=_size, default=(1280, 720),
                   help="frame size WIDTHxHEIGHT (default 1280x720; 160x90 to 8192x8192, at least 9/16 as high as wide)")
    p.add_argument("--texture", default="default",
                   help="'default' (photos shipped with sitelens) or a folder of facade photos to texture the wall with")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of flight recorded (default 30 = the whole route; fps = frames / duration; "
                        "a shorter duration records the start of the route, e.g. --frames 150 --duration 5 is a 30 fps clip)")
    p.add_argument("--json", action="store_true", help="print the written paths as one JSON document on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises

    if args.texture != "default" and not Path(args.texture).is_dir():
        raise InputError(f"--texture: {args.texture} is neither 'default' nor a folder of photos")
    with sigterm_raises():   # before the heavy imports (see sigterm_raises)
        from sitelens.synth import synth_facade

        scene = synth_facade(args.out, seed=args.seed, frames=args.frames, size=args.size, texture=args.texture,
                             duration_s=args.duration)
    if args.json:
        print(json.dumps({"root": str(scene.root), "scene": str(scene.scene), "frames": len(scene.frames),
                          "references": len(scene.references), "truth": str(scene.truth)}))
    else:
        print(scene.root)
    return 0
