"""Output folders: built in a temp folder beside, swapped in whole, never over what is not ours.

``check_out_dir`` refuses an existing folder (or file) that a command did not write;
``work_dir`` makes the temp folder (``.NAME.TAG-PID-XXXX``) after sweeping those that killed
runs left, and makes SIGTERM clean up; ``replace_dir`` swaps the finished folder in.
"""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from sitelens.errors import InputError

logger = logging.getLogger(__name__)


def check_out_dir(out: Path, is_ours: Callable[[Path], bool], kind: str) -> None:
    """An output folder about to be replaced must be new, empty, or one of ours (``is_ours``,
    e.g. a model folder; ``kind`` names it in the message); anything else is the user's and is
    left alone: InputError."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is a file, not a {kind} folder: choose another output path")
    if out.is_dir() and any(out.iterdir()) and not is_ours(out):
        raise InputError(f"{out}: exists and is not a {kind} folder: not replacing it; "
                         "choose a new output folder or empty this one")


def work_dir(final: Path, tag: str = "tmp") -> Path:
    """A temp folder beside ``final`` to build it in (``.NAME.TAG-PID-XXXX``), after sweeping
    away those that runs killed outright (SIGKILL, power loss) left behind: their PID is gone."""
    final = Path(final)
    _sigterm_as_exit()
    final.parent.mkdir(parents=True, exist_ok=True)
    for old in final.parent.glob(f".{final.name}.{tag}-*-*"):
        try:
            pid = int(old.name[len(final.name) + len(tag) + 3:].split("-", 1)[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _alive(pid) and old.is_dir():
            logger.info("removing %s, left by an interrupted run", old)
            shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.{tag}-{os.getpid()}-", dir=final.parent))


def _sigterm_as_exit() -> None:
    """Make SIGTERM (``kill``, systemd, CI timeouts) raise SystemExit in the main thread, so that
    a run's ``except BaseException`` removes its temp folder. pycolmap's glog installs a handler
    on import that aborts with a stack trace instead; a handler set in Python (a server's) is kept."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        def _exit(signum, frame):
            raise SystemExit(128 + signum)
        signal.signal(signal.SIGTERM, _exit)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished temp folder into place; a previous model is removed only after.
    The folder gets the usual permissions (0777 less the umask; mkdtemp made it 0700)."""
    final = Path(final)
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o777 & ~mask)
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(old)
    tmp.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
