"""The FastAPI app factory: ``create_app(settings) -> FastAPI``; nothing is created at import time.

Routes: the REST API (:mod:`sitelens.server.api`, under ``/api``), the drone stream WebSocket
``/api/sites/{site}/stream`` (:mod:`sitelens.server.stream`), the viewer WebSocket
``/api/sites/{site}/live`` (:mod:`sitelens.server.hub`), OpenAPI docs at ``/docs``, and —
when those modules import — part B's pages (``sitelens.server.web.router``) and exports
(``sitelens.server.exports.router``); follow-up geometry comes from
``sitelens.server.followups`` (``plan_followup``, ``covers``) when present.

What other modules may use on ``app.state`` (read-only after start):

- ``app.state.settings``: the :class:`~sitelens.server.settings.Settings`.
- ``app.state.sites``: ``dict[str, Site]``, the open sites by name (the ``{site}`` in URLs).
- ``app.state.runtime``: ``dict[str, SiteRuntime]`` (:mod:`sitelens.server.stream`): per site the
  recent-frame buffer (``.recent.get(flight_id, index=...)`` → ``{"name", "index", "jpeg",
  "registration", "telemetry"}``), ``.last_registration`` and the number of live ``.streams``.
- ``app.state.hub``: the :class:`~sitelens.server.hub.Hub`; ``await hub.publish(site, event)``
  pushes an event to every viewer of the site (and follow-ups to its drone streams).
- ``app.state.require_viewer`` / ``app.state.require_operator``: the auth dependencies of
  :mod:`sitelens.server.auth` (``Depends(require_viewer)`` on a route with a ``{site}`` path
  parameter gives an :class:`~sitelens.server.auth.Access` with ``site_name``, ``site``, ``role``).
- ``app.state.followup_plans``: ``dict[(site, followup_id), dict]``, plans made at creation.
"""
from __future__ import annotations

import importlib
import json
import logging
from contextlib import asynccontextmanager
from typing import AsyncIterator

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response

from sitelens import __version__
from sitelens.errors import InputError, SiteError, SitelensError
from sitelens.server import api, hub, stream
from sitelens.server.auth import require_operator, require_viewer
from sitelens.server.body_limit import BodyLimit
from sitelens.server.settings import Settings
from sitelens.site import Site, site_name_problem

logger = logging.getLogger(__name__)

OPTIONAL_ROUTERS = ("sitelens.server.web", "sitelens.server.exports")


def open_sites(settings: Settings) -> dict[str, Site]:
    """Open every site folder of ``settings``; names must be unique and URL-safe."""
    sites: dict[str, Site] = {}
    for d in settings.site_dirs:
        site = Site.open(d)
        name = site.config.name
        why = site_name_problem(name)
        if why:
            raise SiteError(f"{d}: site name {name!r} cannot be used in a URL: a site name {why}")
        if name in sites:
            raise InputError(f"{d}: two sites are named {name!r} ({sites[name].root} and {site.root})")
        site.store.create_all()
        sites[name] = site
    return sites


def create_app(settings: Settings) -> FastAPI:
    """The sitelens server for ``settings.site_dirs``."""
    sites = open_sites(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        for rt in app.state.runtime.values():
            rt.close()
        for site in app.state.sites.values():
            site.close()

    app = FastAPI(title="sitelens edge server", version=__version__, lifespan=lifespan,
                  description="Live drone frames registered onto site drawings; annotations; follow-ups.")
    app.state.settings = settings
    app.state.sites = sites
    app.state.runtime = {name: stream.SiteRuntime(name=name, site=site) for name, site in sites.items()}
    app.state.hub = hub.Hub()
    app.state.require_viewer = require_viewer
    app.state.require_operator = require_operator
    app.state.followup_plans = {}

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(request: Request, exc: RequestValidationError) -> Response:
        # FastAPI's own answer echoes the input as UTF-8, and a lone surrogate half in it (JSON's
        # "\ud800") made that answer a 500; escaped to ASCII, any input can be echoed
        body = json.dumps({"detail": jsonable_encoder(exc.errors())}, ensure_ascii=True, default=str)
        return Response(body, status_code=422, media_type="application/json")

    @app.exception_handler(SitelensError)
    async def _sitelens_error(request: Request, exc: SitelensError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404 if isinstance(exc, SiteError) else 400)

    app.add_middleware(BodyLimit)       # REST bodies are small: a large one is refused before it is read
    app.include_router(api.build_router())
    app.include_router(stream.build_router())
    app.include_router(hub.build_router())
    for modname in OPTIONAL_ROUTERS:
        try:
            mod = importlib.import_module(modname)
        except ImportError as e:
            logger.info("%s not available (%s); its routes are not served", modname, e)
            continue
        router = getattr(mod, "router", None)
        if router is None:
            logger.warning("%s has no 'router'; skipped", modname)
            continue
        app.include_router(router)
    if api.followups_module() is None:
        logger.info("sitelens.server.followups not available; follow-ups are stored without a plan")

    @app.get("/api/health", include_in_schema=False)
    def health() -> dict[str, object]:
        return {"ok": True, "sites": sorted(app.state.sites)}

    return app
