"""Output folders: built in a temp folder beside, swapped in whole, never over what is not ours.

``check_out_dir`` refuses an existing folder (or file) that a command did not write;
``work_dir`` makes the temp folder (``.NAME.TAG-PID-XXXX``) after tidying what killed runs
left; ``replace_dir`` swaps the finished folder in. Ctrl-C and SIGTERM (``sigterm_raises``)
become exceptions where Python next runs (pycolmap looks for them between photos and pairs:
within a second or two), so the temp folder goes with them; after SIGKILL or a power loss the
next run into the same place tidies up. A symlinked output folder is written through: the
link stays and its target is replaced. ``writes_folder`` / ``folder_lock``: one run at a time
writes a folder; a second is refused at once.
"""
from __future__ import annotations

import fcntl
import functools
import inspect
import logging
import os
import re
import shutil
import signal
import tempfile
import threading
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from sitelens.errors import InputError, Terminated

logger = logging.getLogger(__name__)


#: a file browser's or file system's entries, not the user's work (and macOS's ._NAME, NFS's .nfsXXXX)
OS_LITTER = frozenset({".DS_Store", "Thumbs.db", "desktop.ini", ".directory", ".localized", "Icon\r"})


def is_os_litter(name: str) -> bool:
    """Whether a folder entry is a file browser's or file system's (``OS_LITTER``, ``._*``, ``.nfs*``)."""
    return name in OS_LITTER or name.startswith(("._", ".nfs"))


def check_out_dir(out: Path, is_ours: Callable[[Path], bool], kind: str) -> None:
    """An output folder about to be replaced must be new, empty (a file browser's litter aside:
    ``is_os_litter``), or one of ours (``is_ours``, e.g. a model folder; ``kind`` names it in the
    message); anything else is the user's and is left alone: InputError."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is a file, not a {kind} folder: choose another output path")
    if out.is_dir() and any(not is_os_litter(e.name) for e in out.iterdir()) and not is_ours(out):
        raise InputError(f"{out}: exists and is not a {kind} folder: not replacing it; "
                         "choose a new output folder or empty this one")


def check_inputs_outside(folder: Path, inputs: dict[str, Path | None], what: str) -> None:
    """InputError naming the first of ``inputs`` (flag → path) that is ``folder`` or lies inside
    it: a run that replaces ``folder`` (``what`` names it, e.g. "the model folder") would delete
    what it reads."""
    real = Path(folder).resolve()
    for flag, path in inputs.items():
        if path is not None and (Path(path).resolve() == real or real in Path(path).resolve().parents):
            raise InputError(f"{flag} {path}: lies inside {what} {folder}, which this run replaces: "
                             "move it out first")


def check_free_space(folder: Path, need_bytes: float, what: str) -> None:
    """InputError when the disk holding ``folder`` has less than ``need_bytes`` free: COLMAP
    aborts the whole process on a full disk, with no message of its own worth reading."""
    free = shutil.disk_usage(folder).free
    if free < need_bytes:
        raise InputError(f"{folder}: {free / 1e6:.0f} MB free on its disk, {what} needs about "
                         f"{need_bytes / 1e6:.0f} MB")


def _through_link(path: Path) -> Path:
    """The folder a symlinked output path names (the temp folder must lie beside it, on its disk);
    any other path with its parent folder resolved, so that "." and ".." have a name and a parent
    to lie beside (``Path('.').name`` is empty, and the parent of ".." is "." inside the folder
    itself), and "link/../site" lies where the system puts it (beside the link's target's folder,
    not beside the link: a textual abspath moved it)."""
    path = Path(path)
    if path.is_symlink() or path.name in ("", ".", ".."):
        return Path(os.path.realpath(path))
    return Path(os.path.realpath(path.parent)) / path.name


def _cannot_write(given: Path, e: OSError) -> InputError:
    """The error for a folder that cannot be made or locked beside ``given``: named as the user
    gave it, not as the temp folder or a link's target (which the OSError would name); a file
    where a folder of the path must be is named as such (mkdir says only "File exists")."""
    for up in Path(given).parents:
        try:
            if not up.exists():
                continue
            if not up.is_dir():
                return InputError(f"{given}: cannot write a folder there ({up} is a file, not a folder)")
        except OSError:                 # a folder above that cannot be searched: the OSError says it
            pass
        break
    return InputError(f"{given}: cannot write a folder there ({e.strerror or e})")


def work_dir(final: Path, tag: str = "tmp") -> Path:
    """A temp folder beside ``final`` to build it in (``.NAME.TAG-PID-XXXX``), after tidying what
    runs that were killed (SIGTERM, SIGKILL, power loss) left beside it: their temp folders are
    removed, and a previous folder a swap left hidden (``.NAME.old-PID-XXXX``, ``final`` gone) is
    put back. Only names of exactly that form whose process is gone are touched. InputError
    naming ``final`` where no folder can be made beside it."""
    given, final = Path(final), _through_link(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cannot_write(given, e) from None
    form = re.compile(rf"^\.{re.escape(final.name)}\.({re.escape(tag)}|old)-(\d+)-[^/]+$")
    for old in sorted(final.parent.iterdir()):
        m = form.match(old.name)
        if not m or not old.is_dir() or int(m.group(2)) == os.getpid() or _alive(int(m.group(2))):
            continue
        if m.group(1) == "old" and not final.exists():
            logger.warning("%s: putting back the previous folder, which an interrupted run left as %s", final, old.name)
            old.rename(final)
        else:
            logger.info("removing %s, left by an interrupted run", old)
            shutil.rmtree(old, ignore_errors=True)
    try:
        return Path(tempfile.mkdtemp(prefix=f".{final.name}.{tag}-{os.getpid()}-", dir=final.parent))
    except OSError as e:
        raise _cannot_write(given, e) from None


@contextmanager
def folder_lock(final: Path) -> Iterator[None]:
    """Within: this process alone writes ``final`` (an flock on ``.NAME.lock`` beside it, removed
    after). InputError at once when another run holds it: two runs into one model would each
    swap in their own copy, and the first one's photos would be lost. Where final's parent does
    not exist yet there is nothing to lock."""
    given = Path(final)
    final = _through_link(given.resolve() if given.name in ("", ".", "..") else given)
    if not final.parent.is_dir():         # nothing there to write over yet (or to lock beside)
        yield
        return
    path = final.parent / f".{final.name}.lock"
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise _cannot_write(given, e) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"{given}: another sitelens run is writing this folder now; run again once it "
                             "has finished") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:         # the run before removed it as we opened it
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        try:
            path.unlink()
        except OSError:
            pass
        os.close(fd)


def writes_folder(arg: str) -> Callable:
    """Decorator: the function runs under ``folder_lock`` of its argument ``arg`` (a folder it
    replaces)."""
    def wrap(fn: Callable) -> Callable:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def locked(*a, **k):
            with folder_lock(Path(sig.bind(*a, **k).arguments[arg])):
                return fn(*a, **k)
        return locked
    return wrap


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _umask() -> int:
    """The process umask, read without changing it (Linux /proc), else by setting it back at once."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished temp folder into place. A previous folder is first renamed aside
    (``.NAME.old-PID-XXXX``) and removed only after; should the swap fail, it is renamed back,
    and should the process die between the two renames, the next ``work_dir`` puts it back.
    The folder gets the usual permissions (0777 less the umask; mkdtemp made it 0700)."""
    final = _through_link(final)
    os.chmod(tmp, 0o777 & ~_umask())
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        final.rename(old)
    try:
        tmp.rename(final)
    except BaseException:
        if old is not None and not final.exists():
            old.rename(final)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
        if old.exists():           # files in it another user owns, say: the user is told, not left guessing
            logger.warning("%s: the previous folder could not be removed entirely; it is left as %s "
                           "(remove it by hand)", final, old)


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


@contextmanager
def sigterm_raises(preload_pycolmap: bool = True) -> Iterator[None]:
    """Within: SIGTERM raises Terminated, so that a run's temp folder goes as on Ctrl-C. pycolmap
    is loaded first: glog (through pycolmap) puts its own handler in place while it loads, which
    dumps a stack and leaves the temp folder. SIGTERM is held back (blocked in the main thread,
    and so in every thread the import starts) from before that import until ours is in place;
    one that came meanwhile lands then, in ours. The handler Python had before is put back after
    (where that was glog's, Python knows it as the default: SIGTERM then ends the process).
    A command enters it before importing its heavy modules (pycolmap, cv2, open3d), so that a
    SIGTERM while they load is a termination too, not glog's stack dump. ``preload_pycolmap``
    False: for a command that never loads pycolmap (``site init``), which need not pay for it.
    Outside the main thread (a library writer called from a server's worker) it does nothing:
    only the main thread may set a handler."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.getsignal(signal.SIGTERM)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        try:
            if preload_pycolmap:
                import pycolmap  # noqa: F401  (glog's handler in place before ours)
            signal.signal(signal.SIGTERM, _raise_terminated)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
        yield
    finally:
        signal.signal(signal.SIGTERM, before)
