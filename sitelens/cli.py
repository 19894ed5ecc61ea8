"""The ``sitelens`` command: thin; every verb parses its arguments and calls one library function.

Each area of the package adds its verbs from a module in :mod:`sitelens.commands` that
defines ``add_commands(sub, synth_sub)``; the handler of a verb is ``args.func(args) -> int``.
A :class:`~sitelens.errors.SitelensError` becomes one line on stderr and exit code 2.
"""
from __future__ import annotations

import _thread
import argparse
import importlib
import logging
import os
import signal
import sys
import threading

from sitelens import __version__
from sitelens.errors import SitelensError, Terminated
# SIGTERM as an exception within a block lives in outdir (the temp folders it tidies are why), where
# the library's own writers (synth) reach it too; re-exported here, where the commands look for it
from sitelens.outdir import sigterm_raises  # noqa: F401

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
    # COLMAP's own log (glog, read when pycolmap loads): nothing but fatal errors by default
    # (sitelens says what failed, in one line), its warnings and errors with -v, everything
    # with -vv; GLOG_minloglevel set by the user wins
    os.environ.setdefault("GLOG_minloglevel", {0: "3", 1: "1"}.get(args.verbose, "0"))
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    lost = _LostStops(sys.unraisablehook)
    sys.unraisablehook = lost
    try:
        return int(args.func(args) or 0)
    except (KeyboardInterrupt, Terminated) as e:
        return _stopped(e)
    except Exception as e:
        # Ctrl-C or SIGTERM while a module loads comes out wrapped: as ImportError from a compiled
        # module (open3d), as RuntimeError ("Error calling __set_name__", Python 3.11) from a class
        # being built (narwhals, under plotly)
        why = _stop_within(e)
        if why is not None:
            if isinstance(e, (SitelensError, OSError)):   # the stop's own clean-up failed: say what
                _print_error(e)
            elif isinstance(e, ImportError) or _raised_in_import(e):
                _stopped_in_import.append(getattr(e, "name", None) or type(e).__name__)
            return _stopped(why)
        if isinstance(e, (SitelensError, OSError)):
            _print_error(e)
            return 2
        raise
    finally:
        lost.close()
        sys.unraisablehook = lost.before


def _print_error(e: Exception) -> None:
    """One line on stderr: a SitelensError's message, or the file an OSError names and why."""
    if isinstance(e, OSError):  # a file that cannot be read or written: name it, no traceback
        where = e.filename or ""
        print(f"sitelens: error: {where}{': ' if where else ''}{e.strerror or e}", file=sys.stderr)
    else:
        print(f"sitelens: error: {e}", file=sys.stderr)


def _raised_in_import(e: BaseException) -> bool:
    """Whether e came out of Python's import machinery (a module half loaded)."""
    tb = e.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        tb = tb.tb_next
    return False


#: seconds after a lost Ctrl-C or SIGTERM before it is raised again (``_LostStops``)
REDELIVER_S = 0.01


class _LostStops:
    """The ``sys.unraisablehook`` while a command runs. A Ctrl-C or SIGTERM whose exception came
    out inside a callback Python cannot raise from (a weakref callback during an import, a
    ``__del__``) was printed as "Exception ignored in: …" and lost: the run went on. The signal is
    raised again, from another thread a moment later (raised from the hook it would land in the
    hook), so that its handler runs once more where Python can raise; anything else goes to
    ``before``. ``close`` (as the command ends) cancels what is still to come: a stop lost in the
    command's last moments does not land in its caller."""

    def __init__(self, before) -> None:
        self.before = before
        self._lock = threading.Lock()
        self._open = True
        self._timers: list[threading.Timer] = []

    def __call__(self, unraisable) -> None:
        stop = {Terminated: signal.SIGTERM, KeyboardInterrupt: signal.SIGINT}
        for kind, signum in stop.items():
            if isinstance(unraisable.exc_value, kind):
                later = threading.Timer(REDELIVER_S, self._raise_again, (signum,))
                later.daemon = True
                self._timers.append(later)
                later.start()
                return
        self.before(unraisable)

    def _raise_again(self, signum: int) -> None:
        with self._lock:
            if self._open:
                _thread.interrupt_main(signum)

    def close(self) -> None:
        with self._lock:
            self._open = False
        for t in self._timers:
            t.cancel()


def _stopped(why: BaseException) -> int:
    """Say the run was stopped; the exit code of Ctrl-C (130) or SIGTERM (143)."""
    if isinstance(why, KeyboardInterrupt):
        print("sitelens: interrupted", file=sys.stderr)
        return 130
    print("sitelens: terminated", file=sys.stderr)
    return 143


def _stop_within(error: BaseException) -> BaseException | None:
    """The KeyboardInterrupt or Terminated that ``error`` was raised from (its ``__cause__`` or
    ``__context__``, at any depth), or None."""
    seen: set[int] = set()
    e: BaseException | None = error
    while e is not None and id(e) not in seen:
        if isinstance(e, (KeyboardInterrupt, Terminated)):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


#: modules whose import a Ctrl-C or SIGTERM stopped, in this process (``run``)
_stopped_in_import: list[str] = []


def run() -> None:
    """The ``sitelens`` command: exit with ``main``'s code. A run stopped while a compiled module
    was loading ends at once (``os._exit``, after flushing): the interpreter's teardown of the
    half-loaded module (open3d) otherwise turned exit 143 or 130 into 1, on about a third of the
    SIGTERMs sent 1.1–1.5 s after start. The run's own clean-up has happened by then."""
    _stopped_in_import.clear()
    try:
        code = main()
    except (KeyboardInterrupt, Terminated) as e:    # raised again (``_LostStops``) as the command ended
        code = _stopped(e)
    if _stopped_in_import:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
