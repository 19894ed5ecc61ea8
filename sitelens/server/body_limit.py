"""An ASGI middleware that refuses request bodies over a size limit (413), before they are read.

FastAPI reads and parses a JSON body before a route's dependencies run (the token check
included), and uvicorn sets no limit: without one, any client, with a token or without, could
make the server buffer hundreds of MiB. A ``Content-Length`` over the limit is answered at once;
a body sent without one (chunked) is counted as it arrives and refused where it passes the limit.
The drone stream is a WebSocket and is not touched (its frames have their own limits).
"""
from __future__ import annotations

import json
from typing import Any, Awaitable, Callable

from starlette.exceptions import HTTPException

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]

#: bytes of a REST request body: an annotation's note (8000 characters, each up to 12 bytes
#: JSON-escaped) fits with room to spare
MAX_BODY_BYTES = 256 * 1024


class BodyLimit:
    """Refuse (413) an HTTP request whose body is over ``limit`` bytes."""

    def __init__(self, app: Callable[..., Awaitable[None]], limit: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.limit = int(limit)

    def _detail(self) -> str:
        return f"request body over {self.limit} bytes"

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": self._detail()}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for key, value in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    n = int(value)
                except ValueError:
                    n = -1
                if n < 0 or n > self.limit:
                    await self._refuse(send)
                    return
        seen = 0

        async def counted() -> dict[str, Any]:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:   # answered 413 by the app's exception handling, as it reads
                    raise HTTPException(status_code=413, detail=self._detail())
            return message

        await self.app(scope, counted, send)
