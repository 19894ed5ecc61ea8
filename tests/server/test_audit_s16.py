"""Server defects found by the audit of stop 16: a frame name no JSON encoder can write, site
names headers cannot carry, a bare CR in a CSV note, noncharacters in BCF text, a frame link
dropped without a word, and timestamps that lost their offset when read back."""
from __future__ import annotations

import csv
import io
from datetime import datetime, timezone
from types import SimpleNamespace
from urllib.parse import quote, unquote

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from sitelens.errors import InputError
from sitelens.server.auth import create_token
from sitelens.server.stream import check_header
from sitelens.site import Site
from sitelens.store import AnnotationRow


def H(t):
    return {"Authorization": f"Bearer {t}"}


def test_a_frame_name_with_a_lone_surrogate_is_refused_at_the_header():
    """It passed the header check, was answered ok, then broke every viewer's socket (their JSON
    could not be encoded), the stored registration and /live/latest."""
    with pytest.raises(InputError, match=r"header\.name: not valid Unicode text"):
        check_header({"frame": 0, "name": "bad\ud800name"})
    with pytest.raises(InputError, match=r"header\.name: control character U\+0007"):
        check_header({"frame": 0, "name": "bell\x07"})
    assert check_header({"frame": 3, "name": "Łódź frame 3.jpg"})["name"] == "Łódź frame 3.jpg"


@pytest.fixture
def export_client(tmp_path):
    """The export router over sites whose names no Latin-1 header can hold, or that hold a '"'."""
    from sitelens.server.exports import router

    sites = {}
    for name in ("Łódź-hall", 'hall "B"'):
        site = Site.init(tmp_path / f"s{len(sites)}", np.full((200, 400, 3), 255, np.uint8), 40.0, name=name)
        with site.store.session() as s:
            s.add(AnnotationRow(x_m=1.0, y_m=2.0, label="crack", note="line one\rline two",
                                created=datetime(2026, 12, 25, 9, 0, tzinfo=timezone.utc)))
            s.add(AnnotationRow(x_m=3.0, y_m=1.0, label="spall", created=datetime(2026, 12, 25, 9, 1, tzinfo=timezone.utc)))
        sites[name] = site
    app = FastAPI()
    app.state.sites = sites
    app.state.settings = SimpleNamespace(auth=True)
    app.include_router(router)
    tokens = {n: create_token(s, "viewer") for n, s in sites.items()}
    with TestClient(app) as c:
        yield c, tokens


@pytest.mark.parametrize("name", ["Łódź-hall", 'hall "B"'])
def test_exports_of_a_site_named_beyond_latin1_or_with_a_quote(export_client, name):
    c, tokens = export_client
    for path, ext in (("annotations.csv", "csv"), ("annotations.geojson", "geojson"),
                      ("annotations.bcfzip", "bcfzip")):
        r = c.get(f"/api/sites/{quote(name)}/{path}", headers=H(tokens[name]))
        assert r.status_code == 200, (path, r.text)
        cd = r.headers["content-disposition"]
        ascii_part, utf8_part = cd.split("; filename*=UTF-8''")
        assert ascii_part.startswith('attachment; filename="') and ascii_part.count('"') == 2, cd
        assert unquote(utf8_part).startswith(name) and unquote(utf8_part).endswith("." + ext), cd


def test_a_bare_carriage_return_in_a_note_stays_in_its_csv_field(export_client):
    c, tokens = export_client
    r = c.get(f"/api/sites/{quote('Łódź-hall')}/annotations.csv", headers=H(tokens["Łódź-hall"]))
    rows = list(csv.reader(io.StringIO(r.text, newline="")))
    assert len(rows) == 3 and {len(x) for x in rows} == {len(rows[0])}, rows
    assert rows[1][rows[0].index("note")] == "line one\rline two"


@pytest.mark.parametrize("field", ["label", "author", "note"])
@pytest.mark.parametrize("ch", ["\ufffe", "\uffff"])
def test_noncharacters_are_refused_where_bcf_would_carry_them(client, tokens, field, ch):
    """They were stored, then stripped from the BCF, whose 3.0 schema refused the empty title."""
    body = {"label": "crack", "drawing_m": [3.0, 4.0], field: f"a{ch}b"}
    r = client.post("/api/sites/demo/annotations", json=body, headers=H(tokens["operator"]))
    assert r.status_code == 422 and f"U+{ord(ch):04X} is not a character" in r.text, r.text


@pytest.mark.parametrize("extra", [{"flight_id": 1}, {"flight_id": 1, "frame_index": 0}, {"frame": "f.jpg"}])
def test_a_drawing_point_annotation_with_a_frame_link_is_refused_not_stripped(client, tokens, extra):
    body = {"label": "crack", "drawing_m": [3.0, 4.0], **extra}
    r = client.post("/api/sites/demo/annotations", json=body, headers=H(tokens["operator"]))
    assert r.status_code == 422 and "only with px" in r.text and next(iter(extra)) in r.text, r.text


def test_timestamps_keep_their_utc_offset_when_read_back(client, tokens):
    r = client.post("/api/sites/demo/annotations", json={"label": "crack", "drawing_m": [3.0, 4.0]},
                    headers=H(tokens["operator"]))
    assert r.status_code == 201
    posted = r.json()["created"]
    listed = [a for a in client.get("/api/sites/demo/annotations", headers=H(tokens["viewer"])).json()
              if a["id"] == r.json()["id"]][0]["created"]
    assert listed == posted and datetime.fromisoformat(listed.replace("Z", "+00:00")).utcoffset().total_seconds() == 0


def test_tokens_in_logged_urls_are_redacted(settings):
    """uvicorn's access log wrote every request's path, token and all (the live page's frame
    images and the drone's stream URL carry it), into the server's log."""
    import logging

    from sitelens.server.runner import RedactTokens, _config

    access = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5000", "GET", "/api/sites/demo/annotations.csv?token=slt_SECRET&x=1",
                                "1.1", 200), None)
    ws = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, '%s - "WebSocket %s" [accepted]',
                           ("127.0.0.1:5001", "/api/sites/demo/live?token=slt_SECRET2"), None)
    f = RedactTokens()
    assert f.filter(access) and f.filter(ws)
    assert "SECRET" not in access.getMessage() and "?token=<redacted>&x=1" in access.getMessage()
    assert "SECRET" not in ws.getMessage() and ws.getMessage().endswith('live?token=<redacted>" [accepted]')
    _config(settings, "127.0.0.1", 0, "info")
    for name in ("uvicorn.access", "uvicorn.error"):
        assert sum(isinstance(x, RedactTokens) for x in logging.getLogger(name).filters) == 1


def test_two_streams_covering_one_followup_close_it_once(site, monkeypatch):
    """Two streams of a site both read an open follow-up and both closed it: two 'closed'
    events, the store keeping whichever frame committed last. Now only the first closes it."""
    import threading

    from sitelens.register.result import Registration
    from sitelens.server import api, followups
    from sitelens.store import FollowupRow

    with site.store.session() as s:
        s.add(FollowupRow(region_drawing_m=[1.0, 1.0, 2.0, 2.0], gsd_cm_per_px=1.0))
    both_read = threading.Barrier(2, timeout=10)

    def covers(region, gsd, reg):
        both_read.wait()                      # each stream has read the follow-up open
        return True

    monkeypatch.setattr(followups, "covers", covers)
    reg = Registration("f", "features", "ok", 640, 360)
    out: dict[str, list] = {}

    def stream(frame: str) -> None:
        out[frame] = api.close_covered_followups("demo", site, reg, frame)

    threads = [threading.Thread(target=stream, args=(f,)) for f in ("a.jpg", "b.jpg")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    events = out["a.jpg"] + out["b.jpg"]
    assert len(events) == 1, events
    with site.store.session() as s:
        row = s.scalars(api.select(FollowupRow)).one()
        assert row.status == "closed" and row.closed_by_frame == events[0]["followup"]["closed_by_frame"]
