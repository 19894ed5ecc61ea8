"""Broadcast of live events to everyone watching a site.

Events are JSON objects with a ``type``: ``registration`` (a frame registered onto the
drawing), ``annotation`` (one was created), ``followup`` (a re-image request was opened or
closed). Viewers connect to the WebSocket ``/api/sites/{site}/live`` (viewer token); drone
streams subscribe too, to pass follow-up requests down their socket.

Each subscriber has its own bounded queue, so one slow viewer never slows the publisher or
the others: when its queue is full, ``registration`` events for it are dropped (the next one
supersedes them) and any other event marks it ``overflowed``, which closes its socket — the
page reconnects and reloads the lists.
"""
from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field
from typing import Any, AsyncIterator

import anyio
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

logger = logging.getLogger(__name__)

EVENT_TYPES = ("registration", "annotation", "followup")


@dataclass(eq=False)
class Subscription:
    """One subscriber's queue on one site; ``types``: the event types it wants (None: all)."""

    site: str
    types: frozenset[str] | None
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(maxsize=256))
    dropped: int = 0
    overflowed: bool = False

    async def get(self) -> dict[str, Any]:
        return await self.queue.get()

    async def __aiter__(self) -> AsyncIterator[dict[str, Any]]:
        while not self.overflowed:
            yield await self.queue.get()


class Hub:
    """Per-site fan-out of events. Use only from the server's event loop."""

    def __init__(self) -> None:
        self._subs: dict[str, set[Subscription]] = {}

    def subscribe(self, site: str, types: tuple[str, ...] | None = None) -> Subscription:
        """A new subscription on ``site``; call :meth:`unsubscribe` when done."""
        sub = Subscription(site=site, types=None if types is None else frozenset(types))
        self._subs.setdefault(site, set()).add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        self._subs.get(sub.site, set()).discard(sub)

    def subscribers(self, site: str) -> int:
        return len(self._subs.get(site, ()))

    async def publish(self, site: str, event: dict[str, Any]) -> int:
        """Queue ``event`` for every subscriber of ``site``; returns how many got it."""
        n = 0
        for sub in list(self._subs.get(site, ())):
            if sub.types is not None and event.get("type") not in sub.types:
                continue
            try:
                sub.queue.put_nowait(event)
                n += 1
            except asyncio.QueueFull:
                if event.get("type") == "registration":
                    sub.dropped += 1
                else:
                    sub.overflowed = True
                    # Wake the reader so it notices and closes.
                    try:
                        sub.queue.get_nowait()
                        sub.queue.put_nowait({"type": "overflow"})
                    except (asyncio.QueueEmpty, asyncio.QueueFull):
                        pass
        return n


def build_router() -> APIRouter:
    """The viewer WebSocket ``/api/sites/{site}/live``."""
    from sitelens.server.auth import check_access

    router = APIRouter()

    @router.websocket("/api/sites/{site}/live")
    async def live(websocket: WebSocket, site: str) -> None:
        from fastapi import HTTPException

        try:
            access = check_access(websocket, site, "viewer")
        except HTTPException as e:
            await _deny(websocket, e.status_code, str(e.detail))
            return
        hub: Hub = websocket.app.state.hub
        await websocket.accept()
        sub = hub.subscribe(site)
        cfg = access.site.config
        await websocket.send_json({"type": "hello", "site": site, "role": access.role,
                                   "px_per_m": cfg.px_per_m, "width_px": cfg.width_px,
                                   "height_px": cfg.height_px})
        async def pump() -> None:
            while True:
                event = await sub.get()
                if sub.overflowed or event.get("type") == "overflow":
                    await websocket.close(code=1013, reason="viewer too slow: events overflowed; reconnect")
                    return
                await websocket.send_json(event)

        async def run_one(coro) -> None:
            try:
                await coro
            except (WebSocketDisconnect, RuntimeError, OSError):
                pass
            tg.cancel_scope.cancel()

        try:
            async with anyio.create_task_group() as tg:
                tg.start_soon(run_one, _drain_client(websocket))
                tg.start_soon(run_one, pump())
        finally:
            hub.unsubscribe(sub)

    return router


async def _drain_client(websocket: WebSocket) -> None:
    """Read and ignore what a viewer sends, until it disconnects."""
    try:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):
        return


async def _deny(websocket: WebSocket, status: int, detail: str) -> None:
    """Refuse a WebSocket handshake with an HTTP status (401/403/404) where the server allows it."""
    from starlette.responses import JSONResponse

    try:
        await websocket.send_denial_response(JSONResponse({"detail": detail}, status_code=status))
    except RuntimeError:
        await websocket.close(code=1008, reason=f"{status}: {detail}"[:120])
