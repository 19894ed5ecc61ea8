"""Per-item progress bars for pycolmap's feature extraction and matching, read from COLMAP's own log.

pycolmap's ``extract_features`` and ``match_*`` take no progress callback (the mapper does: see
``sfm.map_incremental``); COLMAP reports its progress only as glog INFO lines: one
``Processed file [i/N]`` per photo extracted, one ``Processing block [i/N]`` (pair lists),
``Processing block [a/A, b/B]`` (exhaustive) or ``Processing image [i/N]`` (spatial) per unit of
matching. While a bar is shown, ``colmap_progress`` points glog's INFO file at a file in a work
folder, tails it from a thread and moves the bar; what reached stderr before still does (same
severities), and glog's WARNING and ERROR files are left alone. After a bar glog writes no INFO
file of its own (pycolmap gives no way to put its default one back; with sitelens' command
line glog logs no INFO at all). Asking COLMAP for finer units (smaller exhaustive blocks)
was measured and not done: 4 blocks instead of 1 made matching Lund's 29 photos 20–30 % slower.

glog flushes its files every ``GLOG_logbufsecs`` seconds (30 by default), read when pycolmap
loads; ``sitelens/__init__.py`` sets it to 0 so the bar moves as each item is done. Were
pycolmap imported first, the bar would still end right, moving in 30-second steps.
"""
from __future__ import annotations

import re
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import pycolmap
from tqdm import tqdm

_GLOG = threading.Lock()
EXTRACTED = re.compile(r"Processed file \[(\d+)/(\d+)\]")
MATCHED = re.compile(r"Processing (?:block|image) \[(\d+)/(\d+)(?:, (\d+)/(\d+))?\]")


def extraction_step(line: str) -> tuple[int, int] | None:
    """(1, 0) for a line saying one more photo was extracted (the bar's total is set by the caller)."""
    return (1, 0) if EXTRACTED.search(line) else None


def matching_step(line: str) -> tuple[int, int] | None:
    """(units done before this one, units in the call) for a line starting a unit of matching:
    ``[i/N]`` → (i-1, N); exhaustive ``[a/A, b/B]`` → ((a-1)·B + b-1, A·B)."""
    m = MATCHED.search(line)
    if not m:
        return None
    a, n_a = int(m[1]), int(m[2])
    if m[3] is None:
        return a - 1, n_a
    b, n_b = int(m[3]), int(m[4])
    return (a - 1) * n_b + b - 1, n_a * n_b


class _Tail(threading.Thread):
    """Reads the lines glog appends to the files ``base*`` and hands each to ``on_line``."""

    def __init__(self, base: Path, on_line: Callable[[str], None], poll_s: float = 0.2):
        super().__init__(daemon=True)
        self.base, self.on_line, self.poll_s = base, on_line, poll_s
        self.stop = threading.Event()
        self._fh = None
        self._rest = ""

    def _read(self) -> None:
        if self._fh is None:
            files = sorted(self.base.parent.glob(self.base.name + "*"))
            if not files:
                return
            self._fh = open(files[0], encoding="utf-8", errors="replace")
        text = self._rest + self._fh.read()
        *lines, self._rest = text.split("\n")
        for line in lines:
            self.on_line(line)

    def run(self) -> None:
        while not self.stop.wait(self.poll_s):
            self._read()

    def finish(self) -> None:
        self.stop.set()
        if self.ident is not None:   # started
            self.join()
        self._read()                 # what glog flushed when its file was closed
        if self._fh is not None:
            self._fh.close()


@contextmanager
def colmap_progress(desc: str, *, kind: str, total: int | None, work: Path, unit: str = "img",
                    enabled: bool | None = None, file=None) -> Iterator[tqdm]:
    """A tqdm bar (stderr unless ``file``) moved by COLMAP's log while the body runs pycolmap.

    kind: "extract" (one step per photo; ``total`` photos) or "match" (the units COLMAP reports:
    blocks or photos; ``total`` is the expected count, and the log's own count wins).
    enabled: None shows the bar on a terminal only (tqdm's rule); when it is not shown, glog is
    left as it is. The log file lives in ``work`` and is removed after.
    """
    if kind not in ("extract", "match"):
        raise ValueError(f"kind: expected extract or match, got {kind!r}")
    # glog's settings are the process's: one bar reads the log at a time; a run in another
    # thread meanwhile goes without (its stage bar still moves)
    mine = _GLOG.acquire(blocking=False)
    if not mine:
        enabled = False
    bar = tqdm(total=total, desc=desc, unit=unit, disable=None if enabled is None else not enabled,
               leave=False, file=file)
    if bar.disable:
        if mine:
            _GLOG.release()
        try:
            yield bar
        finally:
            bar.close()
        return
    L = pycolmap.logging
    saved = (L.minloglevel, L.logtostderr, L.alsologtostderr, L.stderrthreshold)
    min_level, to_stderr, also_stderr, threshold = saved
    # the severities that reached stderr before keep reaching it; INFO goes to the file only
    stderr_from = min_level if (to_stderr or also_stderr) else max(min_level, threshold)
    base = Path(work) / f"colmap-{kind}.log."

    def on_line(line: str) -> None:
        step = extraction_step(line) if kind == "extract" else matching_step(line)
        if step is None:
            return
        if kind == "extract":
            bar.update(1)
            return
        done, units = step
        if bar.total != units:
            bar.total = units
        bar.n = done
        bar.refresh()

    tail = _Tail(base, on_line)
    finished = False
    try:
        try:
            L.stderrthreshold = stderr_from
            L.logtostderr = False
            L.alsologtostderr = False
            L.set_log_destination(L.INFO, str(base))
            L.minloglevel = 0
            tail.start()
            yield bar
            finished = True
        finally:
            L.minloglevel, L.logtostderr, L.alsologtostderr, L.stderrthreshold = saved
            L.set_log_destination(L.INFO, "")       # closes (and flushes) the file
            tail.finish()
            if finished and kind == "match" and bar.total:   # the last unit is done when the call returns
                bar.n = bar.total
                bar.refresh()
            bar.close()
    finally:
        _GLOG.release()
        for f in Path(work).glob(base.name + "*"):
            f.unlink(missing_ok=True)
