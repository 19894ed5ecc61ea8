"""Server defects found by the review of stop 21: request bodies read whole before the token
check, JSON types coerced (true for 1), a follow-up GSD whose plan divided by zero, carriage
returns lost from BCF notes."""
from __future__ import annotations

import io
import xml.etree.ElementTree as ET
import zipfile

import pytest

from sitelens.server.body_limit import MAX_BODY_BYTES


def H(t):
    return {"Authorization": f"Bearer {t}"}


def test_a_body_over_the_limit_is_413_before_it_is_read(client, tokens):
    """FastAPI parses a body before the token is checked, and nothing limited its size: a
    client without a token made the server buffer 200 MiB (and was answered 401 after)."""
    big = b'{"label": "x", "note": "' + b"a" * (MAX_BODY_BYTES + 10) + b'"}'
    for headers in ({}, H(tokens["operator"])):
        r = client.post("/api/sites/demo/annotations", content=big,
                        headers={**headers, "content-type": "application/json"})
        assert r.status_code == 413 and f"over {MAX_BODY_BYTES} bytes" in r.json()["detail"], r.text

    def chunks():               # no Content-Length: counted as it arrives
        yield b'{"label": "x", "note": "'
        for _ in range(MAX_BODY_BYTES // 4096 + 2):
            yield b"a" * 4096
        yield b'"}'

    r = client.post("/api/sites/demo/annotations", content=chunks(),
                    headers={**H(tokens["operator"]), "content-type": "application/json"})
    assert r.status_code == 413, r.text
    ok = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]),
                     json={"label": "x", "note": "a" * 8000, "drawing_m": [1, 2]})
    assert ok.status_code == 201, ok.text
    assert client.get("/api/sites/demo/annotations", headers=H(tokens["viewer"])).json()[-1]["id"] == ok.json()["id"]


@pytest.mark.parametrize("body, field", [
    ({"label": "x", "drawing_m": [True, False]}, "drawing_m"),
    ({"label": "x", "drawing_m": ["1", "2"]}, "drawing_m"),
    ({"label": "x", "px": [10, 10], "flight_id": True, "frame_index": 0}, "flight_id"),
    ({"label": "x", "px": [10, 10], "flight_id": 1, "frame_index": 1.0}, "frame_index"),
    ({"label": "x", "px": [10, 10], "flight_id": "1", "frame_index": 0}, "flight_id"),
])
def test_json_of_another_type_is_422_not_coerced(client, tokens, body, field):
    """Pydantic's lax mode took true for 1 ("flight_id": true linked the annotation to flight 1)
    and "2" for 2.0."""
    r = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]), json=body)
    assert r.status_code == 422 and field in r.text, r.text


@pytest.mark.parametrize("body", [{"region_drawing_m": [0, 0, 1, 1], "gsd_cm_per_px": 1e-5},
                                  {"region_drawing_m": [0, 0, 1, 1], "gsd_cm_per_px": True},
                                  {"region_drawing_m": [0, 0, "1", 1], "gsd_cm_per_px": 0.5}])
def test_followup_numbers_are_checked(client, tokens, body):
    """gsd 1e-5 cm/px was a 201 whose plan was 'ZeroDivisionError: float division by zero' (the
    distance rounded to 0 m)."""
    r = client.post("/api/sites/demo/followups", headers=H(tokens["operator"]), json=body)
    assert r.status_code == 422, r.text
    ok = client.post("/api/sites/demo/followups", headers=H(tokens["operator"]),
                     json={"region_drawing_m": [0, 0, 1, 1], "gsd_cm_per_px": 0.01})
    assert ok.status_code == 201 and "error" not in (ok.json()["plan"] or {}), ok.text


def test_carriage_returns_of_a_note_survive_the_bcf_export(client, tokens):
    """ElementTree writes a CR raw, and XML readers turn it into LF: the note read back from
    the BCF was not the note stored."""
    note = "line1\rline2\r\nline3"
    r = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]),
                    json={"label": "a", "note": note, "drawing_m": [1, 2]})
    assert r.status_code == 201, r.text
    z = client.get("/api/sites/demo/annotations.bcfzip", headers=H(tokens["viewer"]))
    assert z.status_code == 200, z.text
    files = zipfile.ZipFile(io.BytesIO(z.content))
    markup = next(n for n in files.namelist() if n.endswith("/markup.bcf"))
    comments = [c.text for c in ET.fromstring(files.read(markup)).iter("Comment")]
    assert note in comments, comments
