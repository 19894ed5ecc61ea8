"""A read-only 3D viewer of one reconstruction model folder (``sitelens view MODEL``).

``create_model_app(model_dir)`` answers GET requests only:

- ``/``: the viewer page (``sitelens/web/model.html``): the coloured points, one frustum per
  registered photo with its thumbnail on the image plane, a list of the photos.
- ``/static/model.js``, ``/static/model.css``, ``/static/vendor/...``: the page's script and
  style and the vendored three.js (``sitelens/web/vendor/three/SOURCE.md``).
- ``/model/points.ply``: coloured points, binary PLY, metres: ENU around the site origin when
  ``cameras.json`` says ``"frame": "enu"``, else the arbitrary SfM frame (``"sfm"``).
- ``/model/cameras.json``: per registered photo its centre ``center_m`` (same frame),
  ``R_world_from_cam`` (COLMAP camera axes: x right, y down, z forward), intrinsics (px) and
  thumbnail path; ``/model/report.json``: counts, mean reprojection error (px), georegistration.
  Both are re-encoded with NaN/inf as ``null`` (Python writes ``NaN``, which browsers reject).
- ``/model/thumbs/{file}``: the thumbnails.

Nothing else of the folder (``sparse/``, ``database.db``, ``images/``, photos) is served; a path
that leaves those places is a 404 and so is a file the folder lacks (its detail names it).
Files are read on each request, so a model that ``add-photos`` replaces shows on reload.
The model folder is read directly (no import of :mod:`sitelens.reconstruct`).
"""
from __future__ import annotations

import html
import json
import logging
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Callable

from fastapi import FastAPI, HTTPException
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from sitelens import __version__
from sitelens.errors import FormatError, InputError
from sitelens.jsonio import finite, read_json
from sitelens.server.browser import CHROMIUM, CHROMIUM_ARGS
from sitelens.server.web import WEB_ROOT, static_path

logger = logging.getLogger(__name__)

REQUIRED = ("points.ply", "cameras.json")
MODEL_FILES = ("points.ply", "cameras.json", "report.json")
PROGRESS_FILES = ("plan.ply", "progress.json")       # MODEL/progress/, written by `sitelens progress`
PAGE_ASSETS = ("model.js", "model.css")
SCREENSHOT_SUFFIXES = (".png", ".jpg", ".jpeg")      # what chromium writes (Playwright: png, jpeg)
VENDOR_ROOT = (WEB_ROOT / "vendor").resolve()
NO_CACHE = {"Cache-Control": "no-cache"}


def check_model_dir(model_dir: Path) -> Path:
    """The resolved model folder; :class:`InputError` naming the folder and what it lacks
    (``points.ply``, ``cameras.json``), :class:`FormatError` for a ``cameras.json`` without an
    ``images`` list."""
    model_dir = Path(model_dir)
    if model_dir.exists() and not model_dir.is_dir():
        raise InputError(f"{model_dir}: a file, not a model folder")
    if not model_dir.is_dir():
        raise InputError(f"{model_dir}: no such model folder")
    missing = [n for n in REQUIRED if not (model_dir / n).is_file()]
    if missing:
        raise InputError(f"{model_dir}: not a model folder: {' and '.join(missing)} missing "
                         f"(make one with: sitelens reconstruct PHOTOS --out {model_dir})")
    cams = read_json(model_dir / "cameras.json", "the model's cameras")
    if not isinstance(cams, dict) or not isinstance(cams.get("images"), list):
        raise FormatError(f"{model_dir / 'cameras.json'}: no 'images' list")
    return model_dir.resolve()




def _missing(name: str) -> HTTPException:
    return HTTPException(status_code=404, detail=f"{name} is not in the model folder")


def _file(p: Path) -> FileResponse:
    media = "text/javascript" if p.suffix == ".js" else {
        ".css": "text/css", ".ply": "application/octet-stream", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
        ".png": "image/png", ".md": "text/markdown"}.get(p.suffix.lower(), "application/octet-stream")
    return FileResponse(p, media_type=media, headers=NO_CACHE)


def _read_json(p: Path, name: str):
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise HTTPException(status_code=500, detail=f"{name}: cannot be read: {e}") from None


def create_model_app(model_dir: Path) -> FastAPI:
    """The viewer app for one model folder (checked first: see :func:`check_model_dir`)."""
    root = check_model_dir(model_dir)
    app = FastAPI(title="sitelens model viewer", version=__version__, docs_url=None, redoc_url=None,
                  openapi_url=None)
    app.state.model_dir = root

    @app.get("/", response_class=HTMLResponse)
    def page() -> HTMLResponse:
        p = static_path("model.html")
        if p is None:
            raise HTTPException(status_code=500, detail="the page model.html is missing from the installation")
        has_progress = (root / "progress" / "progress.json").is_file()   # else the page asks for none (no 404)
        has_report = (root / "report.json").is_file()                    # the same for report.json
        text = (p.read_text(encoding="utf-8").replace("{{MODEL}}", html.escape(root.name, quote=True))
                .replace("{{PROGRESS}}", "1" if has_progress else "0")
                .replace("{{REPORT}}", "1" if has_report else "0"))
        return HTMLResponse(text, headers={"Cache-Control": "no-store"})

    @app.get("/static/{path:path}")
    def static(path: str) -> FileResponse:
        if path in PAGE_ASSETS:
            p = static_path(path)
        elif path.startswith("vendor/"):
            p = static_path(path.removeprefix("vendor/"), VENDOR_ROOT)
        else:
            p = None
        if p is None:
            raise HTTPException(status_code=404, detail="not found")
        return _file(p)

    @app.get("/model/{name}", response_model=None)
    def model_file(name: str) -> FileResponse | JSONResponse:
        if name not in MODEL_FILES:
            raise HTTPException(status_code=404, detail="not found")
        p = static_path(name, root)
        if p is None:
            raise _missing(name)
        return _file(p) if p.suffix != ".json" else JSONResponse(finite(_read_json(p, name)), headers=NO_CACHE)

    @app.get("/model/progress/{name}", response_model=None)
    def progress_file(name: str) -> FileResponse | JSONResponse:
        if name not in PROGRESS_FILES:
            raise HTTPException(status_code=404, detail="not found")
        prog = root / "progress"
        p = static_path(name, prog.resolve()) if prog.is_dir() else None
        if p is None:
            raise _missing(f"progress/{name}")
        if p.suffix != ".json":
            return _file(p)
        doc = _read_json(p, f"progress/{name}")
        elements = doc.get("elements") if isinstance(doc, dict) else None
        if not isinstance(doc, dict) or not (elements is None or (isinstance(elements, list)
                                                                  and all(isinstance(e, dict) for e in elements))):
            raise HTTPException(status_code=500, detail=f"progress/{name}: not a sitelens progress report "
                                                        "(expected an object whose 'elements' is a list of objects)")
        # the viewer needs the figures and each element's state, not the file's paths
        keep = ("counts", "states", "as_of", "alignment", "points_unplanned", "elements")
        doc = {k: doc.get(k) for k in keep}
        doc["elements"] = [{k: e.get(k) for k in ("guid", "ifc_class", "name", "storey", "status", "state", "colour",
                                                  "points", "expected_points", "planned_finish", "plan_ply_vertices")}
                           for e in elements or []]
        return JSONResponse(finite(doc), headers=NO_CACHE)

    @app.get("/model/thumbs/{path:path}")
    def thumb(path: str) -> FileResponse:
        thumbs = root / "thumbs"
        p = static_path(path, thumbs.resolve()) if thumbs.is_dir() else None
        if p is None:
            raise _missing(f"thumbs/{path}")
        return _file(p)

    return app


def _server(model_dir: Path, host: str, port: int, log_level: str):
    """(uvicorn.Server, bound socket) for the viewer of model_dir."""
    import uvicorn

    from sitelens.server.runner import _bind

    config = uvicorn.Config(create_model_app(model_dir), host=host, port=port, log_level=log_level,
                            lifespan="off", timeout_graceful_shutdown=2)
    return uvicorn.Server(config), _bind(host, port)


def serve_model(model_dir: Path, host: str = "127.0.0.1", port: int = 8766) -> None:
    """Serve the viewer of model_dir on host:port until interrupted (blocking)."""
    server, sock = _server(model_dir, host, port, "info")
    shown = f"[{host}]" if ":" in host else host
    print(f"sitelens: model viewer of {Path(model_dir).resolve()} on http://{shown}:{sock.getsockname()[1]}/",
          flush=True)
    server.run(sockets=[sock])


def serve_model_in_background(model_dir: Path, host: str = "127.0.0.1", port: int = 0,
                              timeout_s: float = 20.0) -> tuple[str, Callable[[], None]]:
    """Start the viewer in a thread; ``(base_url, stop)`` once ``/`` answers. port 0: a free one."""
    server, sock = _server(model_dir, host, port, "warning")
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="sitelens-view", daemon=True)
    thread.start()
    url = f"http://{host}:{sock.getsockname()[1]}"

    def stop() -> None:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url + "/", timeout=2) as r:
                if r.status == 200:
                    return url, stop
        except OSError:
            pass
        if time.monotonic() > deadline or not thread.is_alive():
            stop()
            raise InputError(f"the model viewer did not start on {url} within {timeout_s:.0f} s")
        time.sleep(0.05)


def selected_name(model_dir: Path, select: str) -> str:
    """The image name of cameras.json that ``select`` names: the name itself, else the one photo
    whose original file (``file``) is ``select`` or ends in it (``reconstruct`` gives a photo
    named with spaces or other characters COLMAP does not take another name: "a b.jpg" is
    "a_b.jpg"). ``select`` as given when none or several match (the page then says so)."""
    try:
        images = json.loads((Path(model_dir) / "cameras.json").read_text(encoding="utf-8")).get("images") or []
    except (OSError, ValueError, AttributeError):
        return select
    names = [e.get("image") for e in images if isinstance(e, dict)]
    if select in names:
        return select
    want = select.replace("\\", "/")
    hits = [e.get("image") for e in images if isinstance(e, dict) and isinstance(e.get("file"), str)
            and (e["file"].replace("\\", "/") == want or e["file"].replace("\\", "/").endswith("/" + want))]
    return hits[0] if len(hits) == 1 else select


def screenshot(model_dir: Path, png: Path, *, width: int = 1280, height: int = 800, select: str | None = None,
               timeout_s: float = 60.0) -> dict[str, Any]:
    """Render the viewer of model_dir in headless chromium (Playwright) and write png.

    select: an image name of cameras.json to look through (its photo panel shown).
    Returns ``{"png", "points", "frustums", "selected"}`` as the page reports them; raises
    InputError when chromium or Playwright are missing, or the page fails to become ready.
    """
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise InputError("--screenshot needs Playwright (pip install playwright)") from None
    if not CHROMIUM.exists():
        raise InputError(f"--screenshot needs chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    if select:
        select = selected_name(model_dir, select)
    png = Path(png)
    if png.is_dir():
        raise InputError(f"--screenshot {png}: a folder; give a file name ending .png or .jpg")
    if png.suffix.lower() not in SCREENSHOT_SUFFIXES:
        raise InputError(f"--screenshot {png}: give a file name ending .png or .jpg (the picture's format)")
    png.parent.mkdir(parents=True, exist_ok=True)
    url, stop = serve_model_in_background(model_dir)
    errors: list[str] = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": width, "height": height})
                page.on("pageerror", lambda e: errors.append(str(e)))
                query = f"?select={urllib.parse.quote(select)}" if select else ""
                page.goto(url + "/" + query)
                try:
                    page.wait_for_function("window.sitelensViewer && (sitelensViewer.ready || sitelensViewer.error)",
                                           timeout=timeout_s * 1000)
                except PlaywrightError:
                    raise InputError(f"{model_dir}: the viewer page did not become ready within {timeout_s:.0f} s"
                                     + (f" ({errors[0]})" if errors else "")) from None
                state = page.evaluate("({error: sitelensViewer.error || null, points: sitelensViewer.points, "
                                      "frustums: sitelensViewer.frustums, selected: sitelensViewer.selected || null})")
                if state["error"]:
                    raise InputError(f"{model_dir}: the viewer page failed: {state['error']}")
                if select and state["selected"] != select:
                    raise InputError(f"--select: no registered photo named {select!r} in {model_dir}/cameras.json")
                try:   # the list's and the panel's thumbnails (the frustums' textures are in 'ready')
                    page.wait_for_function("Array.from(document.images).every(i => i.complete || i.loading === 'lazy')",
                                           timeout=10000)
                except PlaywrightError:
                    logger.warning("some thumbnails had not loaded when the screenshot was taken")
                page.screenshot(path=str(png))
            finally:
                browser.close()
    finally:
        stop()
    return {"png": str(png), "points": state["points"], "frustums": state["frustums"], "selected": state["selected"]}
