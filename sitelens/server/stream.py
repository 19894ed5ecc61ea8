"""The live stream endpoint: ``/api/sites/{site}/stream`` (WebSocket, operator token).

Protocol (full text in ``docs/STREAM_PROTOCOL.md``): each client message is binary — a 4-byte
big-endian length, that many bytes of UTF-8 JSON header (frame counter, time, telemetry), then
the JPEG. The server answers every frame with one JSON text message (``result``, ``dropped``
or ``error``) followed by a ``token`` message returning the flow-control token the frame used.

Flow control as Gabriel does it: the client holds ``tokens_per_stream`` tokens and only sends
when it holds one. The server keeps at most ``max_queued_frames`` frames waiting for the
stream's worker; a newer frame evicts the oldest waiting one (freshest wins), which is answered
``dropped`` and counted, so a client that ignores its tokens still gets bounded latency.

Registration runs off the event loop in one worker thread per stream (a registrar is not
thread-safe; each stream owns one). Every exception there becomes that frame's ``error``
message; the stream goes on. Server→client messages go through a bounded queue: a client that
stops reading fills it and is closed with a reason (code 1008), the other streams unaffected.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import queue
import threading
import time
from collections import OrderedDict, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import anyio
import numpy as np
from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect

from sitelens.errors import FormatError, InputError, SitelensError
from sitelens.jsonio import finite
from sitelens.register.result import Registration
from sitelens.server.auth import check_access, request_token
from sitelens.server.hub import Hub, _deny
from sitelens.server.schemas import plain_text
from sitelens.server.settings import Settings
from sitelens.site import Site
from sitelens.store import FlightRow, RegistrationRow

logger = logging.getLogger(__name__)

TELEMETRY_RANGES: dict[str, tuple[float, float]] = {
    "t_s": (0.0, 1e7), "lat": (-90.0, 90.0), "lon": (-180.0, 180.0),
    "abs_alt_m": (-500.0, 12000.0), "rel_alt_m": (-500.0, 12000.0),
    "gimbal_yaw_deg": (-360.0, 360.0), "gimbal_pitch_deg": (-180.0, 180.0), "gimbal_roll_deg": (-180.0, 180.0),
}
HEADER_KEYS = set(TELEMETRY_RANGES) | {"frame", "name"}
MAX_FRAME_COUNTER = 2**53 - 1    # what a JSON number holds exactly (and SQLite's INTEGER far more)


# -- frames in -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """One received frame: ``index`` (the client's counter), ``name``, the telemetry header,
    the JPEG bytes and ``received`` (``time.perf_counter()`` when its message was read)."""

    index: int
    name: str
    header: dict[str, Any]
    jpeg: bytes
    received: float


def parse_message(data: bytes, settings: Settings, received: float) -> Frame:
    """Split and check one binary stream message; raises InputError/FormatError naming the field."""
    if len(data) > settings.max_frame_bytes:
        raise InputError(f"frame message of {len(data)} bytes is over the limit of {settings.max_frame_bytes} bytes")
    if len(data) < 4:
        raise FormatError(f"message of {len(data)} bytes is shorter than its 4-byte header length")
    n = int.from_bytes(data[:4], "big")
    if n == 0 or n > settings.max_header_bytes:
        raise FormatError(f"header length {n} is out of range (1..{settings.max_header_bytes} bytes)")
    if 4 + n > len(data):
        raise FormatError(f"header length {n} runs past the end of the {len(data)}-byte message")
    try:
        header = json.loads(data[4:4 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FormatError(f"header: not UTF-8 JSON ({e})") from None
    except RecursionError:
        raise FormatError("header: JSON nested too deeply") from None
    except ValueError as e:            # an integer of over 4300 digits, say
        raise FormatError(f"header: JSON this server does not read ({e})") from None
    header = check_header(header)
    jpeg = data[4 + n:]
    if not jpeg:
        raise FormatError(f"frame {header['frame']}: no image bytes after the header")
    name = header.get("name") or f"frame_{header['frame']:06d}"
    return Frame(index=header["frame"], name=str(name), header=header, jpeg=bytes(jpeg), received=received)


def check_header(header: Any) -> dict[str, Any]:
    """Validate a frame header (types and ranges); returns a clean copy."""
    if not isinstance(header, dict):
        raise FormatError(f"header: expected a JSON object, got {type(header).__name__}")
    unknown = set(header) - HEADER_KEYS
    if unknown:
        raise InputError(f"header: unknown key(s) {sorted(unknown)}")
    frame = header.get("frame")
    if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame <= MAX_FRAME_COUNTER:
        raise InputError(f"header.frame: must be an integer counter in 0..{MAX_FRAME_COUNTER}, got {frame!r}")
    out: dict[str, Any] = {"frame": frame}
    name = header.get("name")
    if name is not None:
        if not isinstance(name, str) or not (0 < len(name) <= 256):
            raise InputError("header.name: must be a string of 1..256 characters")
        try:       # stored, sent to every viewer as JSON and exported: a lone surrogate broke all three
            out["name"] = plain_text(name, "header.name")
        except ValueError as e:
            raise InputError(str(e)) from None
    for key, (lo, hi) in TELEMETRY_RANGES.items():
        v = header.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"header.{key}: must be a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise InputError(f"header.{key}: {v} is out of range [{lo:g}, {hi:g}]")
        out[key] = float(v)
    return out


def decode_jpeg(data: bytes, *, what: str, max_pixels: int | None = None) -> np.ndarray:
    """JPEG/PNG bytes → BGR (H, W, 3) uint8; FormatError on corrupt or truncated data, or on an
    image whose header says more than ``max_pixels`` (refused before it is decoded)."""
    from sitelens.io.images import decode_image

    return decode_image(data, what=what, max_pixels=max_pixels)


def telemetry_record(header: dict[str, Any]) -> Any:
    """The header's telemetry as a :class:`sitelens.io.telemetry.TelemetryRecord` (None without GPS)."""
    if "lat" not in header or "lon" not in header:
        return None
    try:
        from sitelens.io.telemetry import TelemetryRecord
    except ImportError:
        return None
    import dataclasses
    names = {f.name for f in dataclasses.fields(TelemetryRecord)}
    kw = {k: v for k, v in header.items() if k in names}
    kw.setdefault("frame", header["frame"])
    kw.setdefault("t_s", header.get("t_s", 0.0))
    try:
        return TelemetryRecord(**kw)
    except TypeError as e:
        logger.warning("telemetry header does not fit TelemetryRecord: %s", e)
        return None


# -- registrars ------------------------------------------------------------------------------
def default_registrar(site: Site, settings: Settings) -> Any:
    """The per-stream registrar: the site's Registrar on keyframes, KLT in between."""
    from sitelens.register.pipeline import RegisterConf, Registrar
    from sitelens.register.track import EveryFrameRegistrar, LiveRegistrar, TrackConf

    base = Registrar(site, RegisterConf(method=settings.registration), intrinsics=site.intrinsics())
    if settings.live_mode == "every":
        return EveryFrameRegistrar(base)
    return LiveRegistrar(base, TrackConf(keyframe_interval=settings.keyframe_interval), site.drawing_size_m)


# -- per-site state shared by the streams and the API -------------------------------------------
class RecentFrames:
    """The last ``maxlen`` frames of a site, and no more than ``max_bytes`` of their image bytes:
    JPEG (or PNG) bytes and registration JSON by (flight, index). The newest frame is always kept."""

    def __init__(self, maxlen: int = 90, max_bytes: int = 128 * 1024 * 1024) -> None:
        self.maxlen = maxlen
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[int, int], dict[str, Any]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    @staticmethod
    def _size(item: dict[str, Any]) -> int:
        return len(item.get("jpeg") or b"")

    def put(self, flight_id: int, index: int, item: dict[str, Any]) -> None:
        with self._lock:
            old = self._items.pop((flight_id, index), None)
            if old is not None:
                self._bytes -= self._size(old)
            self._items[(flight_id, index)] = item
            self._bytes += self._size(item)
            while len(self._items) > 1 and (len(self._items) > self.maxlen or self._bytes > self.max_bytes):
                self._bytes -= self._size(self._items.popitem(last=False)[1])

    def get(self, flight_id: int, index: int | None = None, name: str | None = None) -> dict[str, Any] | None:
        with self._lock:
            if index is not None:
                return self._items.get((flight_id, index))
            for (fid, _), item in reversed(self._items.items()):
                if fid == flight_id and item.get("name") == name:
                    return item
            return None

    def latest(self) -> dict[str, Any] | None:
        with self._lock:
            return next(reversed(self._items.values()), None)


class RegistrationWriter:
    """A thread that commits stream registrations to a site's store in batches (every ≤ 0.5 s).

    Registrations are not acknowledged to anyone, so they may be batched; annotations are
    committed before their answer elsewhere.
    """

    def __init__(self, site: Site, name: str) -> None:
        self.site = site
        self._q: queue.Queue[RegistrationRow | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=f"regwriter-{name}", daemon=True)
        self._thread.start()
        self.written = 0
        self.failed = 0          # registrations that could not be stored, even after a retry

    def put(self, row: RegistrationRow) -> None:
        self._q.put(row)

    def _run(self) -> None:
        stop = False
        while not stop:
            item = self._q.get()
            batch = [] if item is None else [item]
            stop = item is None
            deadline = time.monotonic() + 0.5
            while not stop and time.monotonic() < deadline:
                try:
                    item = self._q.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                else:
                    batch.append(item)
            if batch:
                self._store(batch)

    def _store(self, batch: list[RegistrationRow]) -> None:
        """One transaction for the batch, tried twice (SQLite may be busy for a moment); should
        it still fail, row by row, so that one row the store refuses costs only itself, not the
        rows of every other stream of the site written with it."""
        for attempt in (1, 2):
            try:
                with self.site.store.session() as s:
                    s.add_all(batch)
                self.written += len(batch)
                return
            except Exception:
                if attempt == 1:
                    time.sleep(0.2)
                batch = [_copy_row(r) for r in batch]
        for row in batch:
            try:
                with self.site.store.session() as s:
                    s.add(row)
                self.written += 1
            except Exception:
                self.failed += 1
                logger.exception("could not store the registration of frame %s (%s)", row.index, row.frame)

    def close(self, timeout: float = 5.0) -> None:
        self._q.put(None)
        self._thread.join(timeout)


def _copy_row(r: RegistrationRow) -> RegistrationRow:
    """A fresh, unattached copy of a row whose session was rolled back."""
    return RegistrationRow(flight_id=r.flight_id, index=r.index, frame=r.frame, ok=r.ok, result=r.result)


@dataclass
class SiteRuntime:
    """What the server keeps per site while it runs (``app.state.runtime[site_name]``)."""

    name: str
    site: Site
    recent: RecentFrames = field(default_factory=RecentFrames)
    writer: RegistrationWriter | None = None
    streams: int = 0
    live: dict[int, "StreamSession"] = field(default_factory=dict)
    ended: deque = field(default_factory=lambda: deque(maxlen=100))   # stats of finished streams
    last_registration: dict[str, Any] | None = None   # {"registration": ..., "telemetry": ...}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


# -- one stream -------------------------------------------------------------------------------
class SlowClient(Exception):
    """The stream is closed (1008) for what its client did: not reading, or a revoked token."""


#: how often (seconds) an open stream checks that its operator token still holds
TOKEN_CHECK_S = 5.0


class StreamSession:
    """One connected stream: receiver (the endpoint coroutine), worker, sender; and, with a
    ``token``, a watcher that closes the stream once the token is revoked (``sitelens token
    revoke``), checked every ``TOKEN_CHECK_S``."""

    def __init__(self, websocket: WebSocket, site_name: str, runtime: SiteRuntime, settings: Settings,
                 hub: Hub, flight_id: int, token: str | None = None) -> None:
        self.ws = websocket
        self.token = token
        self.site_name = site_name
        self.rt = runtime
        self.settings = settings
        self.hub = hub
        self.flight_id = flight_id
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"stream-{site_name}")
        self.registrar: Any = None
        self.registrar_error: str | None = None
        self.waiting: deque[Frame] = deque()
        self.wake = asyncio.Event()
        self.out: asyncio.Queue[str] = asyncio.Queue(maxsize=settings.send_queue_max)
        self.closing: str | None = None
        self.received = 0
        self.processed = 0
        self.dropped_total = 0
        self.errors = 0
        self.last_index: int | None = None
        self.skipped_by_client = 0      # gaps in the client's frame numbers: frames it never sent
        self.refused = 0                # frames answered with an error before registration (bad header or JPEG)

    def stats(self, ended: str | None = None) -> dict[str, Any]:
        """Counters of this stream (and why it ended, once it has)."""
        return {"flight_id": self.flight_id, "received": self.received, "answered": self.processed,
                "dropped_total": self.dropped_total, "skipped_by_client": self.skipped_by_client,
                "refused": self.refused, "errors": self.errors, "queued_out": self.out.qsize(), "ended": ended}

    # messages out
    def send(self, obj: dict[str, Any]) -> None:
        if self.closing:
            return
        try:
            text = json.dumps(obj, allow_nan=False)
        except ValueError:   # a NaN/inf somewhere (e.g. an unbounded error estimate): JSON has no such numbers
            text = json.dumps(finite(obj), allow_nan=False)
        try:
            self.out.put_nowait(text)
        except asyncio.QueueFull:
            raise SlowClient(f"client is not reading: {self.out.qsize()} messages unsent") from None

    def give_token(self, n: int = 1) -> None:
        self.send({"type": "token", "count": n})

    async def sender(self) -> None:
        while True:
            msg = await self.out.get()
            with anyio.move_on_after(self.settings.send_timeout_s) as scope:
                await self.ws.send_text(msg)
            if scope.cancelled_caught:
                raise SlowClient(f"client is not reading: a send blocked for {self.settings.send_timeout_s:g} s") from None

    # the worker thread
    def _ensure_registrar(self) -> None:
        """Make this stream's registrar (in the worker thread) and load what it needs, once."""
        if self.registrar is not None or self.registrar_error is not None:
            return
        try:
            factory = self.settings.registrar_factory
            self.registrar = factory(self.rt.site) if factory else default_registrar(self.rt.site, self.settings)
            base = getattr(self.registrar, "base", self.registrar)
            warm = getattr(base, "warm_up", None)
            if callable(warm):
                warm()
        except Exception as e:  # no registrar: every frame says why, the stream stays up
            self.registrar = None
            self.registrar_error = f"no registrar for site {self.site_name!r}: {type(e).__name__}: {e}"
            logger.error(self.registrar_error)

    def _process(self, frame: Frame) -> tuple[Registration | None, list[dict[str, Any]], str | None]:
        """Decode and register one frame: (registration, follow-ups it closed, error reason)."""
        what = f"frame {frame.index}"
        try:
            self._ensure_registrar()
            image = decode_jpeg(frame.jpeg, what=what, max_pixels=self.settings.max_frame_pixels)
            if self.registrar is None:
                return None, [], self.registrar_error or "no registrar"
            reg = self.registrar.register(image, name=frame.name, telemetry=telemetry_record(frame.header))
        except SitelensError as e:
            return None, [], str(e)
        except Exception as e:
            logger.exception("%s: registration failed", what)
            return None, [], f"{what}: {type(e).__name__}: {e}"
        closed: list[dict[str, Any]] = []
        if reg.ok:
            try:
                from sitelens.server.api import close_covered_followups
                closed = close_covered_followups(self.site_name, self.rt.site, reg, frame.name)
            except Exception:
                logger.exception("follow-up check failed on %s", what)
        return reg, closed, None

    def _close_registrar(self) -> None:
        close = getattr(self.registrar, "close", None)
        if callable(close):
            try:
                close()
            except Exception:
                logger.exception("closing the registrar failed")

    async def worker(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while not self.waiting:
                self.wake.clear()
                await self.wake.wait()
            frame = self.waiting.popleft()
            reg, closed, error = await loop.run_in_executor(self.pool, self._process, frame)
            await self._answer(frame, reg, closed, error)

    async def _answer(self, frame: Frame, reg: Registration | None, closed: list[dict[str, Any]],
                      error: str | None) -> None:
        latency_ms = (time.perf_counter() - frame.received) * 1e3
        self.processed += 1
        if reg is None:
            self.errors += 1
            self.send({"type": "error", "frame": frame.index, "reason": error or "error"})
            self.give_token()
            return
        reg_json = reg.to_json()
        self.send({"type": "result", "frame": frame.index, "name": frame.name, "registration": reg_json,
                   "latency_ms": round(latency_ms, 3), "processing_ms": round(reg.latency_ms, 3),
                   "dropped_total": self.dropped_total, "flight_id": self.flight_id})
        self.give_token()
        telemetry = {k: v for k, v in frame.header.items() if k not in ("frame", "name")}
        item = {"name": frame.name, "index": frame.index, "jpeg": frame.jpeg, "registration": reg_json,
                "telemetry": telemetry}
        self.rt.recent.put(self.flight_id, frame.index, item)
        if reg.ok:
            self.rt.last_registration = {"registration": reg_json, "telemetry": telemetry,
                                         "flight_id": self.flight_id, "index": frame.index}
        if self.settings.store_registrations and self.rt.writer is not None:
            self.rt.writer.put(RegistrationRow(flight_id=self.flight_id, index=frame.index, frame=frame.name,
                                               ok=int(reg.ok), result={**reg_json, "telemetry": telemetry,
                                                                       "server_latency_ms": round(latency_ms, 3)}))
        await self.hub.publish(self.site_name, {
            "type": "registration", "site": self.site_name, "flight_id": self.flight_id, "index": frame.index,
            "registration": reg_json, "latency_ms": round(latency_ms, 3), "telemetry": telemetry,
            "stream": {"received": self.received, "answered": self.processed, "dropped_by_server": self.dropped_total,
                       "skipped_by_client": self.skipped_by_client, "refused": self.refused},
            "frame_url": f"/api/sites/{self.site_name}/flights/{self.flight_id}/frames/{frame.index}.jpg"})
        for ev in closed:
            await self.hub.publish(self.site_name, ev)

    # the receiver
    def on_message(self, msg: dict[str, Any]) -> None:
        received = time.perf_counter()
        self.received += 1
        data = msg.get("bytes")
        if data is None:
            self.errors += 1
            self.send({"type": "error", "frame": None,
                       "reason": "wrong message type: a frame is a binary message "
                                 "(4-byte length, JSON header, JPEG), not text"})
            self.give_token()
            return
        try:
            frame = parse_message(data, self.settings, received)
        except SitelensError as e:
            self.errors += 1
            self.refused += 1
            number = _frame_number(data)
            if number is not None and 0 <= number <= MAX_FRAME_COUNTER:
                self._count_gap(number)    # it was sent: not a frame the client skipped
            self.send({"type": "error", "frame": number, "reason": str(e)})
            self.give_token()
            return
        self._count_gap(frame.index)
        self.waiting.append(frame)
        dropped = []
        while len(self.waiting) > self.settings.max_queued_frames:
            dropped.append(self.waiting.popleft().index)
        if dropped:
            self.dropped_total += len(dropped)
            self.send({"type": "dropped", "frames": dropped, "dropped_total": self.dropped_total})
            self.give_token(len(dropped))
        self.wake.set()

    def _count_gap(self, index: int) -> None:
        """Count the frame numbers the client skipped before ``index`` (gaps, never sent)."""
        if self.last_index is not None and index > self.last_index + 1:
            self.skipped_by_client += index - self.last_index - 1
        self.last_index = index if self.last_index is None else max(self.last_index, index)

    async def forward_followups(self) -> None:
        sub = self.hub.subscribe(self.site_name, ("followup",))
        try:
            while True:
                self.send(await sub.get())
        finally:
            self.hub.unsubscribe(sub)

    async def receiver(self) -> None:
        while True:
            msg = await self.ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            self.on_message(msg)
            await asyncio.sleep(0)   # one message at a time per stream: a flooding client cannot hog the loop

    async def watch_token(self) -> None:
        """Every ``TOKEN_CHECK_S``: SlowClient once the stream's token no longer gives an operator
        of the site (revoked); nothing to watch without a token (no auth). Never returns else."""
        from sitelens.server.auth import token_role

        if self.token is None:
            await asyncio.Event().wait()
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(TOKEN_CHECK_S)
            role = await loop.run_in_executor(None, token_role, self.rt.site, self.token)
            if role != "operator":
                raise SlowClient("the stream's operator token was revoked")

    async def run(self) -> str:
        """Serve until the client leaves or is closed; returns why it ended."""
        s = self.settings
        self.send({"type": "hello", "site": self.site_name, "flight_id": self.flight_id,
                   "tokens": s.tokens_per_stream, "max_frame_bytes": s.max_frame_bytes,
                   "max_frame_pixels": s.max_frame_pixels, "max_queued_frames": s.max_queued_frames})
        self.give_token(s.tokens_per_stream)
        self.pool.submit(self._ensure_registrar)
        outcome: list[BaseException | None] = []

        async def run_one(coro) -> None:
            try:
                await coro
                outcome.append(None)
            except (SlowClient, WebSocketDisconnect, OSError, RuntimeError, ValueError) as e:
                outcome.append(e)
            except Exception as e:  # pragma: no cover - a bug; end this stream, not the server
                logger.exception("stream %s/%d failed", self.site_name, self.flight_id)
                outcome.append(e)
            tg.cancel_scope.cancel()

        try:
            async with anyio.create_task_group() as tg:
                for coro in (self.receiver(), self.worker(), self.sender(), self.forward_followups(),
                             self.watch_token()):
                    tg.start_soon(run_one, coro)
        finally:
            self.pool.submit(self._close_registrar)
            self.pool.shutdown(wait=False, cancel_futures=False)
        reason = "client closed"
        exc = outcome[0] if outcome else None
        if isinstance(exc, SlowClient):
            reason = str(exc)
            self.closing = reason
            logger.warning("stream %s/%d closed: %s", self.site_name, self.flight_id, reason)
            with anyio.move_on_after(2.0):
                await _close(self.ws, 1008, reason)
        elif isinstance(exc, (WebSocketDisconnect, OSError)):
            reason = "client disconnected"
        elif exc is not None:
            reason = f"server error: {type(exc).__name__}: {exc}"
            with anyio.move_on_after(2.0):
                await _close(self.ws, 1011, reason)
        return reason


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    try:
        await ws.close(code=code, reason=reason[:120])
    except (RuntimeError, OSError, WebSocketDisconnect):
        pass




def _frame_number(data: bytes) -> int | None:
    """The frame counter of a rejected message, when its header can still be read."""
    try:
        n = int.from_bytes(data[:4], "big")
        f = json.loads(data[4:4 + n].decode("utf-8")).get("frame")
        return f if isinstance(f, int) and not isinstance(f, bool) else None
    except Exception:
        return None


def _create_flight(site: Site, name: str) -> int:
    with site.store.session() as s:
        row = FlightRow(name=name, source="stream")
        s.add(row)
        s.flush()
        return int(row.id)


def build_router() -> APIRouter:
    router = APIRouter()

    @router.websocket("/api/sites/{site}/stream")
    async def stream(websocket: WebSocket, site: str, flight: str | None = None) -> None:
        try:
            access = check_access(websocket, site, "operator")
        except HTTPException as e:
            await _deny(websocket, e.status_code, str(e.detail))
            return
        app = websocket.app
        settings: Settings = app.state.settings
        runtime: SiteRuntime = app.state.runtime[site]
        name = (flight or time.strftime("stream-%Y%m%d-%H%M%S"))[:256]
        try:          # stored and shown as every other name is: no control characters
            plain_text(name, "flight")
        except ValueError as e:
            await _deny(websocket, 422, str(e))
            return
        loop = asyncio.get_running_loop()
        flight_id = await loop.run_in_executor(None, _create_flight, access.site, name)
        if runtime.writer is None and settings.store_registrations:
            runtime.writer = RegistrationWriter(access.site, site)
        await websocket.accept()
        runtime.streams += 1
        session = StreamSession(websocket, site, runtime, settings, app.state.hub, flight_id,
                                token=request_token(websocket) if settings.auth else None)
        runtime.live[flight_id] = session
        reason = "server shut down"
        try:
            reason = await session.run()
        finally:
            runtime.streams -= 1
            runtime.live.pop(flight_id, None)
            runtime.ended.append(session.stats(reason))
        logger.info("stream %s/%d ended (%s): %d received, %d answered, %d dropped, %d errors", site, flight_id,
                    reason, session.received, session.processed, session.dropped_total, session.errors)

    return router
