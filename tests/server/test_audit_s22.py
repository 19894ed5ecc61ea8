"""Server defects found by the review of stop 24: spreadsheet formulas in the CSV export, a
blank label, frames whose header says gigapixels, a recent-frame buffer bounded by count only,
PNG frames served as JPEG, tokens that could not be listed or revoked, and server limits that
could not be set."""
from __future__ import annotations

import csv
import io
import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.images import decode_image, image_size
from sitelens.server.auth import create_token, list_tokens, revoke_token, token_role
from sitelens.server.stream import RecentFrames
from sitelens.stream_client import pack_frame

REPO = Path(__file__).resolve().parents[2]


def H(t):
    return {"Authorization": f"Bearer {t}"}


def test_csv_cells_are_never_run_as_formulas(client, tokens):
    """A note "- crack at window 3" showed as #NAME? in Excel, and "=HYPERLINK(…)" became a live
    link for everyone who opened the export: quoting a cell does not stop a spreadsheet."""
    body = {"label": '=HYPERLINK("http://x")', "note": "- crack at window 3", "author": "-2+3",
            "drawing_m": [3, 4]}
    assert client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]), json=body).status_code == 201
    plain = {"label": "crack 2", "note": "a − b, 3 cm", "author": "-5", "drawing_m": [1, 1]}
    assert client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]), json=plain).status_code == 201
    r = client.get("/api/sites/demo/annotations.csv", headers=H(tokens["viewer"]))
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [rows[0][k] for k in ("label", "note", "author")] == \
        ["'=HYPERLINK(\"http://x\")", "'- crack at window 3", "'-2+3"]
    assert [rows[1][k] for k in ("label", "note", "author")] == ["crack 2", "a − b, 3 cm", "-5"]   # a number: as is
    # the JSON keeps the text as written
    got = client.get("/api/sites/demo/annotations", headers=H(tokens["viewer"])).json()
    assert got[0]["label"] == body["label"] and got[0]["note"] == body["note"]


@pytest.mark.parametrize("label", ["  ", "\u3000"])
def test_a_blank_label_is_422(client, tokens, label):
    r = client.post("/api/sites/demo/annotations", headers=H(tokens["operator"]),
                    json={"label": label, "drawing_m": [1, 2]})
    assert r.status_code == 422 and "label" in r.text, r.text


def _png_saying(width: int, height: int) -> bytes:
    """A real 1 × 1 PNG whose header is changed to say ``width`` × ``height`` (CRC fixed)."""
    data = bytearray(cv2.imencode(".png", np.zeros((1, 1), np.uint8))[1].tobytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])) & 0xFFFFFFFF)
    return bytes(data)


def test_an_image_saying_gigapixels_is_refused_before_it_is_decoded():
    """A 0.9 MB PNG of 30000 × 30000 passed the byte limit and was decoded: 2.7 GB in memory."""
    big = _png_saying(30000, 30000)
    assert image_size(big) == (30000, 30000)
    with pytest.raises(FormatError, match=r"frame 7: 30000 × 30000 pixels is over the limit of 64 megapixels"):
        decode_image(big, what="frame 7", max_pixels=64_000_000)
    # a size that cannot be read from the header is no size within the limit: a chunk Pillow
    # refuses to read let the header go unchecked, and formats OpenCV alone decodes (Radiance
    # HDR: 130 MP of float32 in 8 MiB) had no header read at all
    ztxt = b"zTXtc\x00\x00" + zlib.compress(b"x" * 2_000_000)
    bomb = big[:33] + struct.pack(">I", len(ztxt) - 4) + ztxt + struct.pack(">I", zlib.crc32(ztxt)) + big[33:]
    hdr = cv2.imencode(".hdr", np.ones((4, 4, 3), np.float32))[1].tobytes()
    for data in (bomb, hdr):
        with pytest.raises(FormatError, match=r"over the limit|not a readable image \(no JPEG or PNG header giving its size\)"):
            decode_image(data, what="frame 8", max_pixels=64_000_000)
    assert decode_image(hdr, what="a photo").shape == (4, 4, 3)          # without a limit: as before
    ok = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    assert image_size(ok) == (64, 48) and decode_image(ok, what="f", max_pixels=64 * 48).shape == (48, 64, 3)
    with pytest.raises(FormatError, match="64 × 48 pixels is over"):
        decode_image(ok, what="f", max_pixels=64 * 48 - 1)


def _conn(ws):
    tokens = 0
    hello = None
    while tokens == 0:
        m = ws.receive_json()
        hello = m if m["type"] == "hello" else hello
        tokens += m.get("count", 0) if m["type"] == "token" else 0
    return hello


def _answer(ws):
    while True:
        m = ws.receive_json()
        if m["type"] in ("result", "error", "dropped"):
            return m


def test_the_stream_refuses_a_frame_over_the_pixel_limit_and_goes_on(client, tokens, jpegs):
    url = f"/api/sites/demo/stream?token={tokens['operator']}&flight=px"
    with client.websocket_connect(url) as ws:
        hello = _conn(ws)
        assert hello["max_frame_pixels"] == 64_000_000
        ws.send_bytes(pack_frame({"frame": 0, "name": "pano"}, _png_saying(30000, 30000)))
        m = _answer(ws)
        assert m["type"] == "error" and m["frame"] == 0 and "over the limit of 64 megapixels" in m["reason"], m
        ws.send_bytes(pack_frame({"frame": 1, "name": "f1"}, jpegs[0]))
        m = _answer(ws)
        assert m["type"] == "result" and m["frame"] == 1, m


def test_a_png_frame_is_served_as_png(client, tokens, flight):
    png = cv2.imencode(".png", flight.frames[0])[1].tobytes()
    url = f"/api/sites/demo/stream?token={tokens['operator']}&flight=png"
    with client.websocket_connect(url) as ws:
        _conn(ws)
        ws.send_bytes(pack_frame({"frame": 0, "name": "f0.png"}, png))
        m = _answer(ws)
        assert m["type"] == "result", m
    r = client.get(f"/api/sites/demo/flights/{m['flight_id']}/frames/0.jpg", headers=H(tokens["viewer"]))
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content == png


def test_the_recent_frames_are_bounded_in_bytes_too():
    """90 frames of up to 8 MiB each were kept per site: 720 MiB."""
    rf = RecentFrames(maxlen=90, max_bytes=10_000)
    for i in range(20):
        rf.put(1, i, {"jpeg": b"x" * 3000, "name": f"f{i}"})
    assert rf.get(1, 19) is not None and rf.get(1, 17) is not None and rf.get(1, 16) is None
    rf.put(1, 20, {"jpeg": b"x" * 50_000})           # larger than the bound alone: kept, alone
    assert rf.get(1, 20) is not None and rf.get(1, 19) is None
    rf.put(1, 20, {"jpeg": b"x" * 10})               # a frame stored again is counted once
    for i in range(21, 24):
        rf.put(1, i, {"jpeg": b"x" * 3000})
    assert all(rf.get(1, i) is not None for i in (20, 21, 22, 23))


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sitelens", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def test_tokens_can_be_listed_and_revoked(site):
    a = create_token(site, "operator", label="drone team")
    b = create_token(site, "viewer", label="client")
    listed = run_cli("token", "list", str(site.root), "--json")
    assert listed.returncode == 0, listed.stderr
    got = json.loads(listed.stdout)
    assert [(t["role"], t["label"]) for t in got] == [("operator", "drone team"), ("viewer", "client")]
    assert a not in listed.stdout and b not in listed.stdout and all(len(t["id"]) == 12 for t in got)
    assert [t.id for t in list_tokens(site)] == [t["id"] for t in got]
    # by its id
    r = run_cli("token", "revoke", str(site.root), got[1]["id"])
    assert r.returncode == 0 and "revoked viewer token" in r.stderr, r.stderr
    assert token_role(site, b) is None and token_role(site, a) == "operator"
    # by the token itself; then it names none
    assert revoke_token(site, a).label == "drone team" and token_role(site, a) is None
    for key, says in ((a, "no token"), ("zz", "expected a token"), ("abc", "expected a token")):
        with pytest.raises(InputError, match=says) as e:
            revoke_token(site, key)
        assert a[4:] not in str(e.value) and a[4:16] not in str(e.value)      # none of the token shown
    r = run_cli("token", "revoke", str(site.root), got[0]["id"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no token" in r.stderr, r.stderr


def test_a_revoked_token_is_refused_by_the_server(client, site, tokens):
    assert client.get("/api/sites/demo/annotations", headers=H(tokens["viewer"])).status_code == 200
    revoke_token(site, tokens["viewer"])
    assert client.get("/api/sites/demo/annotations", headers=H(tokens["viewer"])).status_code == 403


@pytest.mark.parametrize("args, says", [
    (["--max-frame-mib", "0"], "--max-frame-mib"), (["--max-frame-mib", "nan"], "--max-frame-mib"),
    (["--max-frame-megapixels", "-1"], "--max-frame-megapixels"), (["--tokens-per-stream", "0"], "--tokens-per-stream"),
])
def test_serve_limits_are_checked(site, args, says):
    r = run_cli("serve", str(site.root), "--port", "0", *args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and says in r.stderr, r.stderr


def test_serve_passes_its_limits_to_the_server(site, monkeypatch):
    import sitelens.server.runner as runner
    from sitelens.cli import main

    seen = {}
    monkeypatch.setattr(runner, "serve", lambda sites, host, port, settings: seen.update(s=settings))
    assert main(["serve", str(site.root), "--max-frame-mib", "20", "--max-frame-megapixels", "100",
                 "--tokens-per-stream", "3"]) == 0
    s = seen["s"]
    assert (s.max_frame_bytes, s.max_frame_pixels, s.tokens_per_stream) == (20 * 1024 * 1024, 100_000_000, 3)


def test_a_revoked_token_closes_its_open_stream(client, site, tokens, jpegs, monkeypatch):
    """A revoked operator token was refused on new requests, but a stream opened with it ran on."""
    from starlette.websockets import WebSocketDisconnect

    import sitelens.server.stream as stream

    monkeypatch.setattr(stream, "TOKEN_CHECK_S", 0.1)
    other = create_token(site, "operator")
    with client.websocket_connect(f"/api/sites/demo/stream?token={other}&flight=kept") as kept, \
            client.websocket_connect(f"/api/sites/demo/stream?token={tokens['operator']}&flight=revoked") as ws:
        _conn(ws)
        _conn(kept)
        ws.send_bytes(pack_frame({"frame": 0, "name": "f0"}, jpegs[0]))
        assert _answer(ws)["type"] == "result"
        revoke_token(site, tokens["operator"])
        with pytest.raises(WebSocketDisconnect) as e:
            for _ in range(50):
                ws.receive_json()
        assert e.value.code == 1008 and "revoked" in (e.value.reason or "")
        kept.send_bytes(pack_frame({"frame": 0, "name": "f0"}, jpegs[0]))      # the other stream goes on
        assert _answer(kept)["type"] == "result"
