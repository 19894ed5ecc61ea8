"""The web pages: ``/sites/{site}/live`` (the live drawing view) and its static files.

``GET /sites/{site}/live?token=T`` checks the token like the API (viewer or operator; 401
without one, 403 for a wrong one, 404 for a site not served), sets it as the
``sitelens_token`` cookie (HttpOnly, SameSite=Strict) so the page's images, API calls and
WebSocket carry it, and answers the page. ``GET /static/{path}`` serves the files of
``sitelens/web/``; a path that resolves outside that folder (``..``, absolute, links) is a 404.
The pages need no build step: plain HTML, CSS and JavaScript (SVG and CSS transforms).
"""
from __future__ import annotations

import html
import logging
import mimetypes
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse

from sitelens.server.auth import COOKIE, check_access, request_token

logger = logging.getLogger(__name__)

WEB_ROOT = (Path(__file__).resolve().parent.parent / "web").resolve()

router = APIRouter(include_in_schema=False)


def static_path(rel: str, root: Path = WEB_ROOT) -> Path | None:
    """``root / rel`` when it is a file inside ``root`` (after resolving ``..`` and links), else None."""
    if not rel or "\x00" in rel or rel.startswith(("/", "\\")):
        return None
    try:
        p = (root / rel).resolve()
        if not p.is_relative_to(root) or not p.is_file():    # is_file: a name too long is an OSError
            return None
    except (OSError, RuntimeError, ValueError):
        return None
    return p


def _page(name: str, site: str) -> str:
    p = static_path(name)
    if p is None:
        raise HTTPException(status_code=500, detail=f"the page {name} is missing from the installation")
    return p.read_text(encoding="utf-8").replace("{{SITE}}", html.escape(site, quote=True))


@router.get("/sites/{site}/live", response_class=HTMLResponse)
def live_page(request: Request, site: str) -> HTMLResponse:
    """The live view of one site: drawing, current frame warped onto it, footprints, annotations."""
    try:
        access = check_access(request, site, "viewer")
    except HTTPException as e:
        msg = html.escape(str(e.detail))
        body = (f"<!doctype html><meta charset=utf-8><title>sitelens: {e.status_code}</title>"
                f"<p>{msg}</p><p>Open this page as <code>/sites/{html.escape(site)}/live?token=YOUR_TOKEN</code> "
                f"(make one with <code>sitelens token create SITE --role viewer</code>).</p>")
        return HTMLResponse(body, status_code=e.status_code, headers=getattr(e, "headers", None) or {})
    resp = HTMLResponse(_page("live.html", access.site_name), headers={"Cache-Control": "no-store"})
    token = request_token(request)
    if token and request.app.state.settings.auth:
        resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", path="/")
    return resp


@router.get("/static/{path:path}")
def static(path: str) -> FileResponse:
    p = static_path(path)
    if p is None:
        raise HTTPException(status_code=404, detail="not found")
    media = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
    if p.suffix == ".js":
        media = "text/javascript"
    return FileResponse(p, media_type=media, headers={"Cache-Control": "no-cache"})
