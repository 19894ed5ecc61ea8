"""REST API and auth through FastAPI's TestClient."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sitelens.server.auth import create_token, token_role
from sitelens.store import ReferenceRow, TokenRow


def H(t):
    return {"Authorization": f"Bearer {t}"}


def test_token_is_stored_hashed(site):
    tok = create_token(site, "viewer", label="test")
    with site.store.session() as s:
        rows = s.query(TokenRow).all()
    assert [r.role for r in rows] == ["viewer"]
    assert tok not in rows[0].sha256 and len(rows[0].sha256) == 64
    assert token_role(site, tok) == "viewer"
    assert token_role(site, tok + "x") is None


def test_create_token_rejects_unknown_role(site):
    from sitelens.errors import InputError

    with pytest.raises(InputError, match="--role"):
        create_token(site, "admin")


def test_auth_401_403(client, tokens):
    assert client.get("/api/sites/demo").status_code == 401
    assert client.get("/api/sites/demo", headers=H("slt_wrong")).status_code == 403
    assert client.get("/api/sites/demo", headers=H(tokens["viewer"])).status_code == 200
    assert client.get("/api/sites/demo", params={"token": tokens["operator"]}).status_code == 200
    assert client.get("/api/sites/nosuch", headers=H(tokens["viewer"])).status_code == 404
    # a viewer may read but not annotate
    body = {"label": "crack", "drawing_m": [3.0, 4.0]}
    assert client.post("/api/sites/demo/annotations", json=body).status_code == 401
    assert client.post("/api/sites/demo/annotations", json=body, headers=H(tokens["viewer"])).status_code == 403
    assert client.post("/api/sites/demo/annotations", json=body, headers=H(tokens["operator"])).status_code == 201


def test_sites_drawing_and_docs(client, tokens, site):
    r = client.get("/api/sites", headers=H(tokens["viewer"]))
    assert r.status_code == 200
    (info,) = r.json()
    assert info["name"] == "demo" and info["px_per_m"] == 80.0
    assert abs(info["width_m"] - 24.0) < 1e-9 and info["geo"]["azimuth_deg"] == 90.0
    img = client.get("/api/sites/demo/drawing", headers=H(tokens["viewer"]))
    assert img.status_code == 200 and img.content == (site.root / "drawing.png").read_bytes()
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/api/sites/{site}/annotations" in paths and "/api/sites/{site}/flights/{flight_id}" in paths


def test_references_listed_and_no_path_escapes(client, tokens, site, tmp_path):
    (site.root / "references" / "r1.jpg").write_bytes(b"\xff\xd8fake\xff\xd9")
    secret = tmp_path / "secret.txt"
    secret.write_text("do not serve")
    with site.store.session() as s:
        s.add(ReferenceRow(id="r1", image="references/r1.jpg", width=10, height=10,
                           H_drawing_from_ref=np.eye(3).tolist(), pairs=[], residuals_cm=[]))
        s.add(ReferenceRow(id="evil", image="../secret.txt", width=10, height=10,
                           H_drawing_from_ref=np.eye(3).tolist(), pairs=[], residuals_cm=[]))
    refs = client.get("/api/sites/demo/references", headers=H(tokens["viewer"])).json()
    assert [r["id"] for r in refs] == ["evil", "r1"]
    ok = client.get("/api/sites/demo/references/r1/image", headers=H(tokens["viewer"]))
    assert ok.status_code == 200 and ok.content.startswith(b"\xff\xd8")
    bad = client.get("/api/sites/demo/references/evil/image", headers=H(tokens["viewer"]))
    assert bad.status_code == 404 and b"do not serve" not in bad.content
    for url in ("/api/sites/..%2F..%2Fetc/drawing", "/api/sites/demo/references/..%2F..%2Fsecret.txt/image",
                "/api/sites/demo/../../secret.txt"):
        r = client.get(url, headers=H(tokens["viewer"]))
        assert r.status_code in (404, 403) and b"do not serve" not in r.content


def test_annotation_at_drawing_point_is_committed_and_listed(client, tokens, site):
    r = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]),
                    json={"label": "crack", "note": "hairline, 2 m long", "author": "eng", "drawing_m": [3.5, 4.25]})
    assert r.status_code == 201, r.text
    a = r.json()
    assert (a["x_m"], a["y_m"], a["label"]) == (3.5, 4.25, "crack")
    # committed: a fresh connection to the store sees it
    from sitelens.site import Site
    from sitelens.store import AnnotationRow

    other = Site.open(site.root)
    with other.store.session() as s:
        assert [(x.label, x.x_m) for x in s.query(AnnotationRow)] == [("crack", 3.5)]
    other.close()
    listed = client.get("/api/sites/demo/annotations", headers=H(tokens["viewer"])).json()
    assert [x["id"] for x in listed] == [a["id"]]


@pytest.mark.parametrize("body", [
    {"label": "", "drawing_m": [1, 2]},
    {"label": "x"},
    {"label": "x", "drawing_m": [1, 2], "px": [3, 4], "flight_id": 1, "frame_index": 0},
    {"label": "x", "px": [3, 4]},
    {"label": "x", "drawing_m": [1, 2], "colour": "red"},
    {"label": "x", "drawing_m": ["a", 2]},
    {"label": "x", "drawing_m": [1e300, 1e300]},          # no place on the plan (its WGS84 is NaN)
    {"label": "x\u0000y", "drawing_m": [1, 2]},           # control characters: no XML holds them
    {"label": "x", "note": "see\u0001here", "drawing_m": [1, 2]},
    {"label": "\ud800", "drawing_m": [1, 2]},             # a lone surrogate half: FastAPI's echo was a 500
    {"label": "x", "px": [3, 4], "flight_id": 2**70, "frame_index": 0},      # past SQLite's INTEGER
    {"label": "x", "px": [3, 4], "flight_id": 1, "frame_index": 2**70},
])
def test_bad_annotation_is_422(client, tokens, body):
    r = client.post("/api/sites/demo/annotations", content=json.dumps(body).encode("ascii"),   # \ud800 escaped
                    headers={**H(tokens["operator"]), "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    json.loads(r.text)


def test_a_note_may_have_lines_and_a_point_just_off_the_drawing_is_kept(client, tokens):
    r = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]),
                    json={"label": "crack", "note": "line 1\n\tline 2", "drawing_m": [-2.0, 1.0]})
    assert r.status_code == 201, r.text


@pytest.mark.parametrize("path", ["flights/{big}", "flights/1?offset={big}", "annotations/{big}/snapshot"])
def test_ids_past_sqlite_are_422_not_500(client, tokens, path):
    r = client.get("/api/sites/demo/" + path.format(big=2**70), headers=H(tokens["viewer"]))
    assert r.status_code == 422, r.text


def test_annotation_at_unknown_frame_is_404(client, tokens):
    r = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]),
                    json={"label": "x", "px": [10, 10], "flight_id": 99, "frame_index": 3})
    assert r.status_code == 404


def test_followup_stored_and_pushed_to_viewers(client, tokens):
    with client.websocket_connect(f"/api/sites/demo/live?token={tokens['viewer']}") as viewer:
        assert viewer.receive_json()["type"] == "hello"
        r = client.post("/api/sites/demo/followups", headers=H(tokens["operator"]),
                        json={"region_drawing_m": [2, 3, 4, 5], "gsd_cm_per_px": 0.5, "note": "closer"})
        assert r.status_code == 201, r.text
        ev = viewer.receive_json()
        assert ev["type"] == "followup" and ev["action"] == "opened"
        assert ev["followup"]["region_drawing_m"] == [2, 3, 4, 5]
    listed = client.get("/api/sites/demo/followups", headers=H(tokens["viewer"])).json()
    assert [f["status"] for f in listed] == ["open"]
    bad = client.post("/api/sites/demo/followups", headers=H(tokens["operator"]),
                      json={"region_drawing_m": [4, 3, 2, 5], "gsd_cm_per_px": 0.5})
    assert bad.status_code == 422
    # far off the drawing: its plan overflowed to inf, and storing it was a 500
    far = client.post("/api/sites/demo/followups", headers=H(tokens["operator"]),
                      json={"region_drawing_m": [0, 0, 1e308, 1e308], "gsd_cm_per_px": 0.5})
    assert far.status_code == 422 and "far off" in far.json()["detail"]


def test_viewer_socket_needs_a_token(client):
    from starlette.testclient import WebSocketDenialResponse

    with pytest.raises(WebSocketDenialResponse) as e:
        with client.websocket_connect("/api/sites/demo/live"):
            pass
    assert e.value.status_code == 401
