"""The ``sitelens`` command: thin; every verb parses its arguments and calls one library function.

Each area of the package adds its verbs from a module in :mod:`sitelens.commands` that
defines ``add_commands(sub, synth_sub)``; the handler of a verb is ``args.func(args) -> int``.
A :class:`~sitelens.errors.SitelensError` becomes one line on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from sitelens import __version__
from sitelens.errors import SitelensError

COMMAND_MODULES = ("site", "register", "synth_facade", "reconstruct", "progress", "volume", "serve", "view", "gabriel", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sitelens",
        description="sitelens: drone frames on drawings, as-built models from photo logs, volumes from depth scans.")
    parser.add_argument("--version", action="version", version=f"sitelens {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    synth = sub.add_parser("synth", help="write synthetic scenes with exact ground truth")
    synth_sub = synth.add_subparsers(dest="synth_kind", metavar="KIND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"sitelens.commands.{name}").add_commands(sub, synth_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    # COLMAP's own log (glog, read when pycolmap loads): errors only by default, its warnings
    # with -v, everything with -vv; GLOG_minloglevel set by the user wins
    os.environ.setdefault("GLOG_minloglevel", str(max(0, 2 - args.verbose)))
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except SitelensError as e:
        print(f"sitelens: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file that cannot be read or written: name it, no traceback
        where = e.filename or ""
        print(f"sitelens: error: {where}{': ' if where else ''}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sitelens: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
