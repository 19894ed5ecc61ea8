"""The live page's server side: the page route (tokens, cookie) and safe static files."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from sitelens.server.app import create_app
from sitelens.server.settings import Settings
from sitelens.server.web import WEB_ROOT, static_path


@pytest.fixture
def web_client(site, tokens):
    with TestClient(create_app(Settings(site_dirs=(site.root,)))) as c:
        yield c


def test_live_page_needs_a_token_and_sets_the_cookie(web_client, tokens):
    c = web_client
    assert c.get("/sites/demo/live").status_code == 401
    assert c.get("/sites/demo/live", params={"token": "slt_wrong"}).status_code == 403
    assert c.get("/sites/nowhere/live", params={"token": tokens["viewer"]}).status_code == 404
    r = c.get("/sites/demo/live", params={"token": tokens["viewer"]})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert 'data-site="demo"' in r.text and "/static/live.js" in r.text
    cookie = r.headers["set-cookie"]
    assert cookie.startswith("sitelens_token=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    # the cookie alone now opens the page and the API (what the page's <img> and fetches rely on)
    c.cookies.set("sitelens_token", tokens["viewer"])
    assert c.get("/sites/demo/live").status_code == 200
    assert c.get("/api/sites/demo/drawing").status_code == 200
    # the app serves the export routes too
    r = c.get("/api/sites/demo/annotations.csv")
    assert r.status_code == 200 and r.text.startswith("id,created,label")


def test_static_files_and_no_path_escapes(web_client):
    c = web_client
    r = c.get("/static/live.js")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")
    assert c.get("/static/live.css").headers["content-type"].startswith("text/css")
    for bad in ("../server/app.py", "..%2fserver%2fapp.py", "%2e%2e/%2e%2e/pyproject.toml", "/etc/passwd",
                "..%5c..%5cpyproject.toml", "nope.js", "", "./", "%00live.js",
                "A" * 5000, "vendor/" + "A" * 5000):   # a name too long for the file system: was a 500
        assert c.get(f"/static/{bad}").status_code == 404, bad


def test_static_path_resolves_inside_the_root(tmp_path):
    root = tmp_path / "web"
    root.mkdir()
    (root / "a.js").write_text("x")
    (tmp_path / "secret.txt").write_text("s")
    (root / "link.txt").symlink_to(tmp_path / "secret.txt")
    assert static_path("a.js", root) == (root / "a.js").resolve()
    assert static_path("../secret.txt", root) is None
    assert static_path("link.txt", root) is None  # a link pointing out of the root
    assert static_path(str(tmp_path / "secret.txt"), root) is None
    assert (WEB_ROOT / "live.html").is_file()
