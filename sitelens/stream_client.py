"""``sitelens stream``: replay a flight to the edge server as a drone would.

Reads an MP4 (OpenCV ``VideoCapture``), a folder of frames, or a synthetic scene folder, pairs
each frame with its telemetry by time (``Telemetry.for_frame(index, rate)``, at the source's own
frame rate: the video's, or the scene's; a frame folder has none, ``fps`` gives it), and offers
the frames at ``fps`` in real time. Flow control as Gabriel's clients do it: a frame is sent only
while the client holds a token (the server returns one per answered frame); a frame that is
superseded by a newer one before a token comes is dropped here (freshest wins) and counted.

Protocol: ``docs/STREAM_PROTOCOL.md``.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import re
import sys
import threading
import time
import urllib.parse
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from sitelens.errors import FormatError, InputError

logger = logging.getLogger(__name__)

VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".m4v"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}
HEADER_FIELDS = ("t_s", "lat", "lon", "abs_alt_m", "rel_alt_m", "gimbal_yaw_deg", "gimbal_pitch_deg",
                 "gimbal_roll_deg")


def pack_frame(header: dict[str, Any], jpeg: bytes) -> bytes:
    """One stream message: 4-byte big-endian header length, UTF-8 JSON header, JPEG bytes."""
    h = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return len(h).to_bytes(4, "big") + h + jpeg


def telemetry_header(index: int, name: str, t_s: float, rec: Any) -> dict[str, Any]:
    """The JSON header of frame ``index``: counter, name, time and the telemetry fields known."""
    out: dict[str, Any] = {"frame": int(index), "name": name, "t_s": round(float(t_s), 6)}
    if rec is not None:
        for k in HEADER_FIELDS[1:]:
            v = getattr(rec, k, None)
            if v is not None and math.isfinite(v):
                out[k] = float(v)
    return out


@dataclass(frozen=True)
class SourceFrame:
    index: int
    name: str
    t_s: float
    load: Callable[[], bytes]       # the JPEG bytes (loaded when the frame is offered)
    telemetry: Any = None


def _jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise FormatError("could not encode a frame as JPEG")
    return buf.tobytes()


def _check_rate(fps: float | None) -> None:
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise InputError(f"--fps: must be a positive number, got {fps}")


def _frame_loader(p: Path) -> Callable[[], bytes]:
    """The loader of frame file ``p``, checked now (before any connection) by its header: a JPEG
    is sent as its bytes; a PNG (or a JPEG named .png) is decoded and re-encoded as JPEG when it
    is offered, so a long folder is never held in memory."""
    with open(p, "rb") as fh:
        head = fh.read(3)
    if head == b"\xff\xd8\xff" and p.suffix.lower() != ".png":
        return lambda: p.read_bytes()
    from sitelens.io.images import image_size

    with open(p, "rb") as fh:
        head = fh.read(1 << 16)                 # the header only: the pixels are read when offered
        size = image_size(head)
        if size is None and head[:2] == b"\xff\xd8":   # a JPEG whose EXIF/XMP segments run past it
            size = image_size(head + fh.read())
    if size is None or 0 in size:
        raise FormatError(f"{p}: not a JPEG or PNG image (a frame folder holds .jpg/.jpeg/.png frames)")

    def load() -> bytes:
        img = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise FormatError(f"{p}: not an image OpenCV can read")
        return _jpeg(img)
    return load


def frame_folder_order(paths: list[Path]) -> list[Path]:
    """Frame files in the order of the numbers in their names, as a camera or ffmpeg numbers
    them (``2.jpg`` before ``10.jpg``: never text order); names without numbers, and ties, by
    text after them."""
    def key(p: Path) -> tuple[tuple[int, ...], str]:
        return tuple(int(n) for n in re.findall(r"\d+", p.stem)), p.name
    return sorted(paths, key=key)


class SourceEnded(Exception):
    """A frame's loader found the source ended before it (a video shorter than its header said):
    the replay stops offering there, as at the end of the source; ``index``: the frames the
    source really holds (the first index that is not there)."""

    def __init__(self, index: int, why: str) -> None:
        super().__init__(why)
        self.index = index


class _VideoReader:
    """Frames of a video decoded one at a time, when offered, in order (a skipped frame is only
    grabbed): memory stays one frame whatever the video's length. Asked for an earlier frame
    (not in a replay), it reopens the video. The capture is released after frame ``last``, and
    when the video ends early (:class:`SourceEnded`)."""

    def __init__(self, path: Path, last: int | None = None) -> None:
        self.path = path
        self.last = last
        self._cap: Any = None
        self._next = 0
        self._lock = threading.Lock()

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def jpeg(self, index: int) -> bytes:
        with self._lock:
            if self._cap is None or index < self._next:
                self._release()
                self._cap = cv2.VideoCapture(str(self.path))
                self._next = 0
            while self._next < index:
                if not self._cap.grab():
                    end = self._next
                    self._release()
                    raise SourceEnded(end, f"{self.path}: the video ends after {end} frames (its header said more)")
                self._next += 1
            ok, img = self._cap.read()
            if not ok:
                self._release()
                raise SourceEnded(index, f"{self.path}: frame {index} cannot be decoded: the video ends after "
                                         f"{index} frames")
            self._next += 1
            if self.last is not None and index >= self.last:
                self._release()
            return _jpeg(img)


def _video_frame_count(path: Path, cap: Any, limit: int | None) -> int:
    """The frames of an opened video: its metadata's count where a seek confirms it (frame
    count − 1 decodes, frame count does not), else counted by grabbing (no decoding kept). At
    most ``limit``. 0 when not even the first frame decodes."""
    ok, _ = cap.read()
    if not ok:
        return 0
    meta = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if limit is not None and 0 < limit <= meta:
        # only the first ``limit`` are offered: check that frame limit − 1 is there
        if limit == 1 or (cap.set(cv2.CAP_PROP_POS_FRAMES, limit - 1) and cap.grab()):
            return limit
    elif meta > 0 and cap.set(cv2.CAP_PROP_POS_FRAMES, meta - 1) and cap.grab() and not cap.grab():
        return meta
    cap.release()
    cap.open(str(path))
    n = 0
    while (limit is None or n < limit) and cap.grab():
        n += 1
    return n


def _read_scene(source: Path) -> dict[str, Any]:
    """``scene.json`` of a scene folder, checked: an object with a non-empty list of frame files
    and, if given, a positive ``fps`` and a list of telemetry files."""
    path = source / "scene.json"
    try:
        sc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise FormatError(f"{path}: not UTF-8 text ({e.reason})") from None
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(sc, dict):
        raise FormatError(f"{path}: expected a JSON object, got {type(sc).__name__}")
    frames = sc.get("frames")
    if not (isinstance(frames, list) and frames and all(isinstance(f, str) and f for f in frames)):
        raise FormatError(f"{path}: 'frames': expected a non-empty list of frame file names")
    fps = sc.get("fps", 30.0)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (fps > 0 and math.isfinite(fps)):
        raise FormatError(f"{path}: 'fps': must be a positive number, got {fps!r}")
    tel = sc.get("telemetry", [])
    if not (isinstance(tel, list) and all(isinstance(t, str) for t in tel)):
        raise FormatError(f"{path}: 'telemetry': expected a list of file names")
    return sc


def open_source(source: Path, telemetry: Path | None = None, fps: float | None = None,
                max_frames: int | None = None) -> tuple[list[SourceFrame], float]:
    """The frames of ``source`` (video, frame folder, or scene folder) with their telemetry, and the
    rate to offer them at.

    Each frame's time (and so its telemetry) comes from the source's own frame rate: the video's
    (its metadata), or ``fps`` of ``scene.json``; ``fps`` only sets the rate they are offered at
    (default: that same rate). A frame folder, or a video without a rate, has none of its own:
    ``fps`` (default 30) is then both. A scene folder (with ``scene.json``) uses its frame list
    and ``flight.csv``/``flight.srt``; a frame folder is in the order of the numbers in its
    names (:func:`frame_folder_order`). Every frame file is checked here, before any connection,
    by its header (a video: its first frame and its length); frames are decoded and encoded
    only when offered, so memory does not grow with the flight's length.
    """
    source = Path(source)
    _check_rate(fps)
    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames: must be at least 1, got {max_frames}")
    if not source.exists():
        raise InputError(f"{source}: no such video, frame folder or scene")
    names: list[tuple[str, Callable[[], bytes]]] = []
    if source.is_dir() and (source / "scene.json").is_file():
        sc = _read_scene(source)
        rate = float(sc.get("fps", 30.0))
        if telemetry is None:
            for t in sc.get("telemetry", []):
                if (source / t).is_file():
                    telemetry = source / t
                    break
        for rel in sc["frames"][:max_frames]:
            p = source / rel
            if not p.is_file():
                raise FormatError(f"{source / 'scene.json'}: frame {rel!r}: {p} does not exist")
            names.append((rel, _frame_loader(p)))
    elif source.is_dir():
        files = frame_folder_order([p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES])
        if not files:
            raise InputError(f"{source}: no .jpg/.jpeg/.png frames in this folder")
        rate = fps or 30.0
        for p in files[:max_frames]:
            names.append((p.name, _frame_loader(p)))
    elif source.suffix.lower() in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(source))
        if not cap.isOpened():
            raise FormatError(f"{source}: OpenCV cannot open this video")
        meta = cap.get(cv2.CAP_PROP_FPS)
        rate = meta if meta and meta > 0 and math.isfinite(meta) else (fps or 30.0)
        count = _video_frame_count(source, cap, max_frames)
        cap.release()
        if not count:
            raise FormatError(f"{source}: no frames could be read from this video")
        reader = _VideoReader(source, last=count - 1)
        names = [(f"{source.stem}_{i:06d}", lambda i=i: reader.jpeg(i)) for i in range(count)]
    else:
        raise InputError(f"{source}: expected a video ({', '.join(sorted(VIDEO_SUFFIXES))}), a frame folder or a scene")
    rate = float(rate)
    tel = None
    if telemetry is not None:
        from sitelens.io.telemetry import read_telemetry

        tel = read_telemetry(telemetry, fps=rate)
    out = [SourceFrame(index=i, name=n, t_s=i / rate, load=load,
                       telemetry=None if tel is None else tel.for_frame(i, rate))
           for i, (n, load) in enumerate(names)]
    return out, float(fps or rate)


def _pct(xs: list[float], q: float) -> float | None:
    return None if not xs else round(float(np.percentile(xs, q)), 3)


@dataclass(frozen=True)
class StreamSummary:
    """What one replay measured. Latencies in ms: ``rtt`` as the client saw it (send → answer),
    ``server`` as the server reports it (message received → answer sent)."""

    url: str
    frames_offered: int
    frames_sent: int
    answered: int
    registered: int
    registered_fraction: float
    registered_per_s: float
    fps_offered: float
    duration_s: float
    dropped_client: int
    dropped_server: int
    errors: int
    rtt_latency_ms_p50: float | None
    rtt_latency_ms_p95: float | None
    server_latency_ms_p50: float | None
    server_latency_ms_p95: float | None
    methods: dict[str, int]
    followups: list[dict[str, Any]] = field(default_factory=list)
    #: the server's close, when it closed the stream (any code but 1000, or 1000 before the end):
    #: ``"1012 (service restart)"``, with ``": reason"`` when it gave one
    closed_reason: str | None = None
    #: the frames of the source; more than ``frames_offered`` when the replay stopped early
    frames_in_source: int | None = None
    #: why the source held fewer frames than it said (a video shorter than its header, or a
    #: frame that cannot be decoded: the replay ends there), else None
    source_ended: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _State:
    tokens: int = 0
    latest: SourceFrame | None = None
    loading: SourceFrame | None = None     # taken by the sender, being read, not yet sent
    sent_at: dict[int, float] = field(default_factory=dict)
    rtt: list[float] = field(default_factory=list)
    server: list[float] = field(default_factory=list)
    answered: int = 0
    registered: int = 0
    dropped_client: int = 0
    dropped_server: int = 0
    errors: int = 0
    sent: int = 0
    methods: dict[str, int] = field(default_factory=dict)
    followups: list[dict[str, Any]] = field(default_factory=list)
    results: list[dict[str, Any]] = field(default_factory=list)


def redact_url(url: str) -> str:
    """``url`` as it may be shown: no query (it may hold a token), no fragment."""
    return url.split("?", 1)[0].split("#", 1)[0]


def check_url(url: str) -> None:
    """Raise :class:`InputError` (naming the URL, never its query) unless ``url`` is a usable
    ``ws://`` or ``wss://`` URL: a host, a port in 1..65535."""
    from websockets.exceptions import InvalidURI
    from websockets.uri import parse_uri

    shown = redact_url(url)
    if not url.startswith(("ws://", "wss://")):
        raise InputError(f"URL: expected ws://HOST:PORT/api/sites/SITE/stream, got {shown!r}")
    try:
        parse_uri(url)
        port = urllib.parse.urlsplit(url).port
    except InvalidURI as e:
        raise InputError(f"URL: {shown!r} is not a valid WebSocket URL: {e.msg}") from None
    except ValueError as e:
        raise InputError(f"URL: {shown!r} is not a valid WebSocket URL: {e}") from None
    if port == 0:
        raise InputError(f"URL: {shown!r}: port 0 cannot be connected to")


def _close_text(code: int, reason: str) -> str:
    from websockets.frames import CLOSE_CODE_EXPLANATIONS

    why = CLOSE_CODE_EXPLANATIONS.get(code, "unknown")
    return f"{code} ({why})" + (f": {reason}" if reason else "")


def _load_error(f: SourceFrame, e: BaseException) -> FormatError:
    if isinstance(e, OSError) and e.strerror:
        why = f"{e.filename}: {e.strerror}" if e.filename else e.strerror
    else:
        why = str(e) or type(e).__name__
    return FormatError(f"frame {f.name}: cannot be read: {why}")


async def _connect(url: str, shown: str):
    """The open connection to ``url``; any failure as one :class:`InputError` naming ``shown``."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidHandshake, InvalidStatus, InvalidURI, WebSocketException

    try:
        return await connect(url, max_size=2 ** 24, open_timeout=30, ping_interval=None)
    except InvalidStatus as e:
        raise InputError(f"{shown}: the server refused the stream (HTTP {e.response.status_code}); "
                         "check the site name and the --token") from None
    except InvalidURI as e:      # its text holds the whole URL, with the token: never shown
        raise InputError(f"URL: {shown!r} is not a valid WebSocket URL: {e.msg}") from None
    except InvalidHandshake as e:
        raise InputError(f"{shown}: not a WebSocket stream endpoint (the handshake failed: {e})") from None
    except WebSocketException as e:
        raise InputError(f"{shown}: cannot connect: {type(e).__name__}: {e}") from None
    except TimeoutError:
        raise InputError(f"{shown}: cannot connect: no answer within 30 s") from None
    except OSError as e:
        raise InputError(f"{shown}: cannot connect: {e.strerror or e}") from None
    except ValueError as e:      # urllib: a port out of range, a broken IPv6 address
        raise InputError(f"URL: {shown!r} is not a valid WebSocket URL: {e}") from None


async def replay(url: str, frames: list[SourceFrame], fps: float, *, token: str | None = None,
                 on_message: Callable[[dict[str, Any]], None] | None = None, keep_results: bool = False,
                 progress: bool = False, drain_timeout_s: float = 15.0) -> tuple[StreamSummary, list[dict[str, Any]]]:
    """Offer ``frames`` at ``fps`` to the stream WebSocket ``url``; returns the summary (and results).

    A connection that cannot be made raises :class:`InputError`; a frame that cannot be read,
    :class:`FormatError` naming it. A stream the server closes ends the offering at once: the
    summary says how (``closed_reason``). Whatever ends the replay early (an error, Ctrl-C), both
    tasks are ended and awaited first, and with ``progress`` the partial summary goes to stderr.
    """
    from websockets.exceptions import ConnectionClosed

    shown = redact_url(url)
    if token:
        url = url + ("&" if "?" in url else "?") + "token=" + urllib.parse.quote(token, safe="")
    st = _State()
    can_send = asyncio.Event()
    done_offering = asyncio.Event()
    offered = [0]
    source_end: list[int | None] = [None]     # the index where the source turned out to end early
    source_why: list[str | None] = [None]
    closed_reason: str | None = None
    t_start = time.perf_counter()
    last_print = [t_start]

    def report(now: float, force: bool = False) -> None:
        if not progress or (now - last_print[0] < 1.0 and not force):
            return
        last_print[0] = now
        el = now - t_start
        print(f"[{el:6.1f} s] sent {st.sent}, answered {st.answered}, registered "
              f"{st.registered / max(st.answered, 1):.0%} ({st.registered / el:.1f}/s), rtt p50 "
              f"{_pct(st.rtt[-60:], 50)} ms p95 {_pct(st.rtt[-60:], 95)} ms, drops {st.dropped_client}+"
              f"{st.dropped_server}, errors {st.errors}", file=sys.stderr, flush=True)

    def summarize() -> StreamSummary:
        dur = time.perf_counter() - t_start
        n = offered[0] if source_end[0] is None else min(offered[0], source_end[0])
        if source_end[0] is not None:       # frames past the end were offered, never there: not dropped
            st.dropped_client = n - st.sent
        return StreamSummary(
            url=shown, frames_offered=n, frames_sent=st.sent, answered=st.answered,
            registered=st.registered, registered_fraction=round(st.registered / max(n, 1), 4),
            registered_per_s=round(st.registered / dur, 3) if dur > 0 else 0.0, fps_offered=fps,
            duration_s=round(dur, 3), dropped_client=st.dropped_client, dropped_server=st.dropped_server,
            errors=st.errors, rtt_latency_ms_p50=_pct(st.rtt, 50), rtt_latency_ms_p95=_pct(st.rtt, 95),
            server_latency_ms_p50=_pct(st.server, 50), server_latency_ms_p95=_pct(st.server, 95),
            methods=dict(st.methods), followups=st.followups, closed_reason=closed_reason,
            frames_in_source=len(frames) if source_end[0] is None else source_end[0], source_ended=source_why[0])

    def say_partial(why: str) -> None:
        if progress:
            print(f"the replay stopped early ({why}); so far:\n{format_summary(summarize())}",
                  file=sys.stderr, flush=True)

    ws = await _connect(url, shown)
    async with ws:
        async def receive() -> None:
            async for raw in ws:
                now = time.perf_counter()
                try:
                    msg = json.loads(raw)
                except ValueError:
                    msg = None
                if not isinstance(msg, dict):
                    raise FormatError(f"{shown}: the server sent a message that is not a JSON object "
                                      "(not a sitelens stream endpoint?)")
                typ = msg.get("type")
                if typ == "token":
                    st.tokens += int(msg.get("count", 1))
                    can_send.set()
                elif typ == "result":
                    st.answered += 1
                    t = st.sent_at.pop(msg.get("frame"), None)
                    if t is not None:
                        st.rtt.append((now - t) * 1e3)
                    st.server.append(float(msg.get("latency_ms", 0.0)))
                    reg = msg.get("registration", {})
                    if reg.get("ok"):
                        st.registered += 1
                    m = reg.get("method", "?")
                    st.methods[m] = st.methods.get(m, 0) + 1
                    if keep_results:
                        st.results.append({**msg, "rtt_ms": None if t is None else (now - t) * 1e3})
                elif typ == "dropped":
                    st.dropped_server += len(msg.get("frames", []))
                    for f in msg.get("frames", []):
                        st.sent_at.pop(f, None)
                elif typ == "error":
                    st.errors += 1
                    st.sent_at.pop(msg.get("frame"), None)
                    logger.warning("frame %s: %s", msg.get("frame"), msg.get("reason"))
                elif typ == "followup":
                    st.followups.append(msg)
                    if progress:
                        print(f"follow-up {msg.get('action', '')}: {json.dumps(msg.get('followup'))}",
                              file=sys.stderr, flush=True)
                if on_message is not None:
                    on_message(msg)
                report(now)
                if done_offering.is_set() and not st.sent_at and st.latest is None and st.loading is None:
                    return

        async def send() -> None:
            while True:
                await can_send.wait()
                can_send.clear()
                while st.tokens > 0 and st.latest is not None:
                    f, st.latest = st.latest, None
                    st.loading = f
                    try:
                        data = await asyncio.to_thread(f.load)
                    except SourceEnded as e:        # a video shorter than it said: the end of the source
                        logger.warning("%s", e)
                        source_end[0] = e.index if source_end[0] is None else min(source_end[0], e.index)
                        source_why[0] = f"{e} (of the {len(frames)} it said)"
                        st.loading = None
                        if st.latest is not None and st.latest.index >= source_end[0]:
                            st.latest = None            # offered before the end was known: not there either
                        continue
                    except Exception as e:
                        raise _load_error(f, e) from e
                    header = telemetry_header(f.index, f.name, f.t_s, f.telemetry)
                    st.tokens -= 1
                    st.sent += 1
                    st.sent_at[f.index] = time.perf_counter()
                    st.loading = None
                    await ws.send(pack_frame(header, data))

        recv_task = asyncio.create_task(receive())
        send_task = asyncio.create_task(send())
        tasks = (recv_task, send_task)

        async def offer() -> None:
            t0 = time.perf_counter()
            for i, f in enumerate(frames):
                delay = t0 + i / fps - time.perf_counter()
                if delay > 0:      # ends early when the receiver (the stream closed) or the sender ended
                    await asyncio.wait(tasks, timeout=delay, return_when=asyncio.FIRST_COMPLETED)
                if recv_task.done() or send_task.done() or source_end[0] is not None:
                    break          # nothing more can be sent, or there is no more: offer no more
                if st.latest is not None:
                    st.dropped_client += 1
                st.latest = f
                offered[0] += 1
                can_send.set()
            done_offering.set()

        finished = False
        try:
            await offer()
            # wait for the last offered frame to be sent and every sent frame to be answered (a
            # frame the sender is still reading counts as waiting: before, the last one could be
            # abandoned)
            deadline = time.perf_counter() + drain_timeout_s
            while ((st.latest is not None or st.loading is not None or st.sent_at) and not recv_task.done()
                   and not send_task.done() and time.perf_counter() < deadline):   # done: it ended
                await asyncio.sleep(0.01)
            end = len(frames) if source_end[0] is None else source_end[0]
            complete = (min(offered[0], end) == end and st.latest is None and st.loading is None
                        and not st.sent_at)
            finished = True
        finally:
            # both tasks ended and awaited, whatever ended the replay (Ctrl-C included): none is
            # left with an exception nobody retrieves
            for t in tasks:
                t.cancel()
            outcomes = await asyncio.gather(*tasks, return_exceptions=True)
            # a frame never sent (no token came before the drain deadline, or the stream closed)
            # is dropped here: every offered frame is either sent or dropped
            st.dropped_client += (st.latest is not None) + (st.loading is not None)
            st.latest = st.loading = None
            if not finished:
                say_partial("interrupted")
        failure = next((o for o in outcomes if isinstance(o, BaseException)
                        and not isinstance(o, (asyncio.CancelledError, ConnectionClosed))), None)
        if failure is not None:
            say_partial("the error below")
            raise failure
        # the server's close: the frame it sent, or none at all (the connection dropped: 1006)
        rcvd = ws.protocol.close_rcvd
        code, reason = (rcvd.code, rcvd.reason) if rcvd is not None else (ws.close_code, "")
        if code is not None and (code != 1000 or not complete):
            closed_reason = _close_text(code, reason)
        report(time.perf_counter(), force=True)
    return summarize(), st.results


def stream(url: str, source: Path, *, telemetry: Path | None = None, fps: float | None = None,
           token: str | None = None, progress: bool = True, max_frames: int | None = None) -> StreamSummary:
    """Replay ``source`` to ``url`` (``ws://host:port/api/sites/SITE/stream``); blocking.

    The URL and every frame of the source are checked before connecting; bad input, and a
    connection that cannot be made, raise :class:`InputError` or :class:`FormatError` (one line,
    never the token)."""
    check_url(url)
    frames, fps = open_source(source, telemetry, fps, max_frames)
    summary, _ = asyncio.run(replay(url, frames, fps, token=token, progress=progress))
    return summary


def format_summary(s: StreamSummary) -> str:
    lines = [f"stream to {s.url}",
             f"  frames offered {s.frames_offered}"
             + (f" of {s.frames_in_source}" if (s.frames_in_source or 0) > s.frames_offered else "")
             + f" at {s.fps_offered:g} fps, sent {s.frames_sent}, answered {s.answered}",
             f"  registered {s.registered} ({s.registered_fraction:.1%} of offered, {s.registered_per_s:.1f} frames/s)",
             f"  methods {', '.join(f'{k}: {v}' for k, v in sorted(s.methods.items())) or '-'}",
             f"  latency (client round trip) p50 {s.rtt_latency_ms_p50} ms, p95 {s.rtt_latency_ms_p95} ms",
             f"  latency (server) p50 {s.server_latency_ms_p50} ms, p95 {s.server_latency_ms_p95} ms",
             f"  dropped {s.dropped_client} here (stale, no token) + {s.dropped_server} by the server; errors {s.errors}"]
    if s.followups:
        lines.append(f"  follow-ups received: {len(s.followups)}")
    if s.closed_reason:
        lines.append(f"  closed by the server: {s.closed_reason}")
    if s.source_ended:
        lines.append(f"  the source ended early: {s.source_ended}")
    return "\n".join(lines)
