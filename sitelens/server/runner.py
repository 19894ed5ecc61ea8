"""Run the server: in the foreground (``sitelens serve``) or in a background thread (demo, tests)."""
from __future__ import annotations

import logging
import re
import socket
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

from sitelens.errors import InputError
from sitelens.server.settings import Settings

logger = logging.getLogger(__name__)

WS_IMPL = "websockets-sansio"   # uvicorn's sans-I/O websockets protocol (send() waits while the peer is full)

_TOKEN_IN_URL = re.compile(r"((?:^|[?&])token=)[^&#\s\"]+")


class RedactTokens(logging.Filter):
    """Replaces the value of a ``token=`` query parameter in a log record's message and
    arguments by ``<redacted>``. uvicorn's access log (and its WebSocket "accepted" lines) wrote
    each request's full path, and with it the viewer's or drone's token, to the server's log."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and "token=" in record.msg:
            record.msg = _TOKEN_IN_URL.sub(r"\1<redacted>", record.msg)
        if isinstance(record.args, tuple) and any(isinstance(a, str) and "token=" in a for a in record.args):
            record.args = tuple(_TOKEN_IN_URL.sub(r"\1<redacted>", a) if isinstance(a, str) else a
                                for a in record.args)
        return True


def redact_uvicorn_logs() -> None:
    """Puts ``RedactTokens`` on uvicorn's access and error loggers (once)."""
    for name in ("uvicorn.access", "uvicorn.error"):
        log = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in log.filters):
            log.addFilter(RedactTokens())


def _config(settings: Settings, host: str, port: int, log_level: str):
    import uvicorn

    from sitelens.server.app import create_app

    app = create_app(settings)
    # uvicorn's own message limit sits above ours so that an oversized frame gets our error answer.
    config = uvicorn.Config(app, host=host, port=port, ws=WS_IMPL, log_level=log_level, lifespan="on",
                            ws_max_size=max(settings.max_frame_bytes * 2, 16 * 1024 * 1024),
                            ws_per_message_deflate=False, timeout_graceful_shutdown=3)
    redact_uvicorn_logs()       # after the Config, which sets uvicorn's logging up
    return config


def _bind(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise InputError(f"--host/--port: cannot listen on {host}:{port}: {e.strerror or e}") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def serve(site_dirs: Sequence[Path], host: str = "127.0.0.1", port: int = 8000, *,
          settings: Settings | None = None, log_level: str = "info") -> None:
    """Serve ``site_dirs`` on ``host:port`` until interrupted (blocking)."""
    import uvicorn

    settings = settings or Settings(site_dirs=tuple(Path(p) for p in site_dirs))
    config = _config(settings, host, port, log_level)
    sock = _bind(host, port)
    print(f"sitelens: serving {len(settings.site_dirs)} site(s) on http://{host}:{sock.getsockname()[1]} "
          f"(docs at /docs)", flush=True)
    uvicorn.Server(config).run(sockets=[sock])


def serve_in_background(site_dirs: Sequence[Path], host: str = "127.0.0.1", port: int = 0, *,
                        settings: Settings | None = None,
                        timeout_s: float = 30.0) -> tuple[str, Callable[[], None]]:
    """Start uvicorn in a thread; returns ``(base_url, stop)`` once it answers ``/api/health``.

    ``port=0`` picks a free port. ``stop()`` shuts the server down and waits for the thread.
    """
    import urllib.request

    import uvicorn

    settings = settings or Settings(site_dirs=tuple(Path(p) for p in site_dirs))
    config = _config(settings, host, port, "warning")
    sock = _bind(host, port)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="sitelens-server", daemon=True)
    thread.start()
    url = f"http://{host}:{sock.getsockname()[1]}"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url + "/api/health", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            sock.close()
            raise RuntimeError(f"the server on {url} did not start within {timeout_s:g} s")
        time.sleep(0.05)

    def stop() -> None:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()

    return url, stop
