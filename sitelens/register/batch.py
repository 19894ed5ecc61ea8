"""Batch registration of a recorded flight: in this process, or spread over a Dask cluster.

This is the design's scale-out (docs/DESIGN.md, "Scale"): the same per-frame function runs in
process or on Dask workers. Every frame is registered on its own (``gps``, ``fiducial``,
``features`` or ``auto``); tracking between keyframes, which is sequential by nature, belongs
to the live server. A worker process opens the site and loads its reference database once
(cached per site, method and camera file) and then takes chunks of frames. Frames travel as
paths, so the workers must see the same files (the site folder and the frames on shared
storage, as on one machine). Results come back in input order whatever the scheduling.

``scheduler``: ``None`` (in this process), ``"local"`` (a ``LocalCluster`` of ``workers``
single-threaded processes on this machine) or the address of a running scheduler
(``tcp://host:8786``).
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sitelens.errors import FormatError, InputError
from sitelens.io.telemetry import TelemetryRecord

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameJob:
    """One frame to register: its position in the input, its path, its telemetry (or None)."""

    index: int
    path: str                               # as given: the frame's name in the results
    telemetry: TelemetryRecord | None = None
    file: str | None = None                 # absolute path a worker reads (another cwd, say on a remote worker)


@dataclass(frozen=True)
class BatchResult:
    """results: one ``Registration.to_json()`` dict per frame, in input order; unreadable: the
    one-line error of each frame that could not be read (it also has a not-ok result);
    seconds: wall time of the registration itself; workers: processes that took part (1 in
    process); scheduler: what ran it."""

    results: list[dict]
    unreadable: list[str]
    seconds: float
    workers: int
    scheduler: str

    @property
    def frames_per_s(self) -> float:
        return len(self.results) / self.seconds if self.seconds > 0 else float("nan")


# per process: (site, method, camera) → (the site's stamp when loaded, Registrar)
_REGISTRARS: dict[tuple[str, str, str | None], tuple[tuple, Any]] = {}


def site_stamp(site_dir: str, camera: str | None) -> tuple:
    """What the site's files are now, as the client sees them: (name, size, mtime ns) of each
    file in the site folder (site.json, the store and its journal, the drawing…), each of its
    folders (references/, cache/: an entry added or removed changes them) and the camera file.
    A worker that loaded the site under another stamp loads it again: a long-running ``dask
    worker`` kept the site of its first task, and registered frames against references since
    replaced (9/16 frames, 8 m off, where the site as it is gave 16/16)."""
    out = []
    for p in sorted(Path(site_dir).iterdir()) + ([Path(camera)] if camera else []):
        try:
            st = p.stat()
        except OSError:
            continue
        out.append((p.name, st.st_size, st.st_mtime_ns))
    return tuple(out)


def _registrar(site_dir: str, method: str, camera: str | None, stamp: tuple = ()):
    key = (site_dir, method, camera)
    have = _REGISTRARS.get(key)
    if have is None or have[0] != stamp:
        from sitelens.geo.camera import Intrinsics
        from sitelens.register.pipeline import RegisterConf, Registrar
        from sitelens.site import Site

        site = Site.open(site_dir)
        intr = Intrinsics.from_json(camera) if camera else site.intrinsics()
        reg = Registrar(site, RegisterConf(method=method), intrinsics=intr)
        reg.warm_up()
        _REGISTRARS[key] = (stamp, reg)      # the site as it was before gives way
    return _REGISTRARS[key][1]


def _warm(site_dir: str, method: str, camera: str | None, cv_threads: int | None = None, stamp: tuple = ()) -> bool:
    """Load the site in this (worker) process; cv_threads: OpenCV's thread count here (local
    workers share this machine's cores: one each, or they fight over them)."""
    if cv_threads is not None:
        import cv2

        cv2.setNumThreads(cv_threads)
    _registrar(site_dir, method, camera, stamp)
    return True


def register_chunk(site_dir: str, method: str, camera: str | None, jobs: list[FrameJob], stamp: tuple = ()
                   ) -> list[tuple[int, dict, str | None]]:
    """Register jobs in this process: (index, result dict, unreadable-frame error or None) each;
    ``stamp``: the site's (``site_stamp``) as the client saw it."""
    from sitelens.io.images import read_image
    from sitelens.register.result import failed

    reg = _registrar(site_dir, method, camera, stamp)
    out = []
    for job in jobs:
        try:
            img = read_image(job.file or job.path)
        except FormatError as e:
            out.append((job.index, failed(job.path, method, "unreadable", str(e)).to_json(), str(e)))
            continue
        out.append((job.index, reg.register(img, name=job.path, telemetry=job.telemetry).to_json(), None))
    return out


def _check_address(scheduler: str) -> None:
    """InputError unless ``scheduler`` is an address distributed can connect to: a known
    scheme (tcp by default) with a host and port where the scheme needs them."""
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.comm.registry import backends

    try:
        scheme, loc = parse_address(scheduler)
        if scheme not in backends:
            raise ValueError(f"unknown address scheme {scheme!r} (one of {', '.join(sorted(backends))})")
        if scheme in ("tcp", "tls", "ws", "wss"):
            parse_host_port(loc)
    except ValueError as e:      # not an address: "bogus://x", "Local", "http://…"
        raise InputError(f"--scheduler: \"local\" or a Dask scheduler address (tcp://host:8786), got {scheduler!r} "
                         f"({e})") from None


#: seconds a scheduler address has to answer as a Dask scheduler (connect and handshake)
CONNECT_S = 10.0
#: seconds a remote scheduler has to show a worker
WORKERS_S = 30.0


def _client(scheduler: str, workers: int):
    """(dask.distributed Client, cluster or None) for "local" or a scheduler address."""
    from dask.distributed import Client, LocalCluster

    if scheduler == "local":
        # quiet as the in-process run is (its scheduler logs here: some 30 INFO lines), but with -v;
        # no dashboard, and its HTTP routes on a free port (8787 taken gave a warning)
        if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
            logging.getLogger("distributed").setLevel(logging.WARNING)
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        return Client(cluster), cluster
    _check_address(scheduler)            # before any Client: a bad one is said at once, nothing started
    # the connect timeout bounds the TCP connect only: something else at that port (the
    # dashboard's 8787, a web server) answered with a traceback (a 3 EiB allocation), or never.
    # So the handshake is tried first in a child process with a deadline (killed if it hangs:
    # a client left hanging in this process would hold distributed's shared event loop)
    probe = ("import sys\nfrom distributed import Client\n"
             f"Client(sys.argv[1], timeout='{CONNECT_S:g}s').close()\n")
    try:
        r = subprocess.run([sys.executable, "-c", probe, scheduler], capture_output=True, text=True,
                           timeout=CONNECT_S + 10)
    except subprocess.TimeoutExpired:
        raise InputError(f"--scheduler: {scheduler} accepts a connection but does not answer as a Dask scheduler "
                         f"within {CONNECT_S + 10:g} s (the dashboard's port, or another service?)") from None
    if r.returncode != 0:
        last = next((ln for ln in reversed(r.stderr.strip().splitlines()) if ln.strip()), "no message")
        if any(k in last for k in ("OSError", "TimeoutError", "Timed out", "ConnectionRefused")):
            raise InputError(f"--scheduler: no Dask scheduler answers at {scheduler} ({last[:160]})")
        raise InputError(f"--scheduler: {scheduler} does not answer as a Dask scheduler ({last[:160]})")
    try:
        return Client(scheduler, timeout=f"{CONNECT_S:g}s"), None
    except (OSError, TimeoutError) as e:
        raise InputError(f"--scheduler: no Dask scheduler answers at {scheduler} ({e})") from None


def register_batch(site_dir: str | os.PathLike[str], frames: list[str], *, method: str = "auto",
                   telemetry: list[TelemetryRecord | None] | None = None, camera: str | None = None,
                   scheduler: str | None = None, workers: int = 2, chunk: int = 8,
                   progress: bool = True) -> BatchResult:
    """Register every frame of ``frames`` (paths) onto the site's drawing; see the module docstring.

    telemetry: one record (or None) per frame; camera: an intrinsics JSON file (default the
    site's camera.json); chunk: frames per task (each task pays one round trip, each worker
    one database load). Raises InputError for a missing frame file or a scheduler that does
    not answer.
    """
    if workers < 1:
        raise InputError(f"--workers: must be at least 1, got {workers}")
    if chunk < 1:
        raise InputError(f"chunk (frames per task): must be at least 1, got {chunk}")
    if telemetry is not None and len(telemetry) != len(frames):
        raise InputError(f"telemetry: {len(telemetry)} records for {len(frames)} frames")
    for f in frames:
        if Path(f).is_dir():
            raise InputError(f"{f}: a folder, not a frame file (give its frames, e.g. {Path(f) / '*.jpg'})")
        if not Path(f).is_file():
            raise InputError(f"{f}: frame file does not exist")
    site_dir = str(Path(site_dir).resolve())
    camera = str(Path(camera).resolve()) if camera else None
    jobs = [FrameJob(i, str(f), telemetry[i] if telemetry else None, str(Path(f).resolve()))
            for i, f in enumerate(frames)]
    chunks = [jobs[k:k + chunk] for k in range(0, len(jobs), chunk)]
    done: dict[int, tuple[dict, str | None]] = {}
    bar = tqdm(total=len(jobs), desc=f"register ({scheduler or 'in process'})", unit="frame",
               disable=None if progress else True)
    try:
        if scheduler is None:
            stamp = site_stamp(site_dir, camera)
            _registrar(site_dir, method, camera, stamp)             # load before the clock starts
            t0 = time.perf_counter()
            for c in chunks:
                for i, d, err in register_chunk(site_dir, method, camera, c, stamp):
                    done[i] = (d, err)
                bar.update(len(c))
            seconds = time.perf_counter() - t0
            n_workers = 1
        else:
            from dask.distributed import as_completed

            client, cluster = _client(scheduler, workers)
            try:
                try:       # a scheduler without workers would take the tasks and never run them
                    client.wait_for_workers(1, timeout=WORKERS_S)
                except (TimeoutError, OSError):
                    raise InputError(f"--scheduler: {scheduler} has no workers (none joined within "
                                     f"{WORKERS_S:g} s: start some with `dask worker {scheduler}`)") from None
                n_workers = max(len(client.scheduler_info().get("workers", {})), 1)
                stamp = site_stamp(site_dir, camera)
                # one warm-up task per worker, so the clock measures registration only
                client.run(_warm, site_dir, method, camera, 1 if scheduler == "local" else None, stamp)
                t0 = time.perf_counter()
                futures = [client.submit(register_chunk, site_dir, method, camera, c, stamp, pure=False)
                           for c in chunks]
                for fut in as_completed(futures):
                    part = fut.result()
                    for i, d, err in part:
                        done[i] = (d, err)
                    bar.update(len(part))
                seconds = time.perf_counter() - t0      # before the client and cluster shut down
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    finally:
        bar.close()
    results = [done[i][0] for i in range(len(jobs))]
    unreadable = [done[i][1] for i in range(len(jobs)) if done[i][1]]
    return BatchResult(results, unreadable, seconds, n_workers, scheduler or "in process")
