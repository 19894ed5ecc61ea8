"""Verb ``demo``: the whole job on an embedded default, written to a report."""
from __future__ import annotations

import argparse
from pathlib import Path

from sitelens.commands import seed


def cmd_demo(args: argparse.Namespace) -> int:
    from sitelens.cli import sigterm_raises
    from sitelens.demo import check_args

    check_args(args.frames, args.seed)      # before the heavy imports and anything written
    with sigterm_raises():   # before the heavy imports (see sigterm_raises)
        from sitelens.demo import run_demo

        report, ok = run_demo(Path(args.out), frames=args.frames, seed=args.seed, live=not args.no_live,
                              extras=not args.no_extras)
    print(f"report: {report.resolve()}")
    return 0 if ok else 1


def add_commands(sub: argparse._SubParsersAction, synth_sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole job on synthetic sites: register a flight with every method, "
                                     "live through the server, reconstruct a photo set and add photos to it, progress "
                                     "against the plan, volumes; write report.html")
    p.add_argument("--out", default="demo-output", help="folder of the report (default demo-output)")
    p.add_argument("--frames", type=int, default=120, help="frames of the synthetic flight (default 120, 2 to 10000)")
    p.add_argument("--seed", type=seed, default=0, help="random seed of the synthetic sites (default 0)")
    p.add_argument("--no-live", action="store_true", help="skip the live server stage")
    p.add_argument("--no-extras", action="store_true", help="skip the reconstruction, progress and volume stages")
    p.set_defaults(func=cmd_demo)
