"""The stream endpoint through FastAPI's TestClient: protocol, flow control, bad input."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from starlette.testclient import WebSocketDenialResponse

from synthetic import drawing_error_cm
from sitelens.geo.homography import apply_homography
from sitelens.stream_client import pack_frame

W, H = 640, 360


def frame_msg(i, jpeg, **tel):
    return pack_frame({"frame": i, "name": f"f{i}", "t_s": i / 30, **tel}, jpeg)


class Conn:
    """A stream socket with the token bookkeeping of a well-behaved client."""

    def __init__(self, ws):
        self.ws = ws
        self.tokens = 0
        self.hello = None
        while self.tokens == 0:
            self._take(ws.receive_json())

    def _take(self, m):
        if m["type"] == "hello":
            self.hello = m
        elif m["type"] == "token":
            self.tokens += m["count"]
        return m

    def next(self, kinds=("result", "error", "dropped")):
        """The next message of one of ``kinds`` (tokens are counted on the way)."""
        while True:
            m = self._take(self.ws.receive_json())
            if m["type"] in kinds:
                return m

    def send_bytes(self, data):
        assert self.tokens > 0, "a well-behaved client sends only with a token"
        self.tokens -= 1
        self.ws.send_bytes(data)


def stream_url(tokens, role="operator"):
    return f"/api/sites/demo/stream?token={tokens[role]}&flight=test-flight"


def test_stream_needs_an_operator_token(client, tokens):
    for url, status in (("/api/sites/demo/stream", 401), (stream_url(tokens, "viewer"), 403),
                        ("/api/sites/demo/stream?token=slt_nope", 403), ("/api/sites/other/stream", 404)):
        with pytest.raises(WebSocketDenialResponse) as e:
            with client.websocket_connect(url):
                pass
        assert e.value.status_code == status, url


def test_flight_is_registered_tracked_stored_and_viewers_see_it(client, tokens, jpegs, flight):
    with client.websocket_connect(f"/api/sites/demo/live?token={tokens['viewer']}") as viewer, \
            client.websocket_connect(stream_url(tokens)) as ws:
        assert viewer.receive_json()["type"] == "hello"
        c = Conn(ws)
        assert c.hello["tokens"] == 2 and c.tokens == 2
        results = []
        for i, jpeg in enumerate(jpegs):
            c.send_bytes(frame_msg(i, jpeg, lat=47.0, lon=8.0, rel_alt_m=12.0, gimbal_pitch_deg=-5.0))
            m = c.next()
            assert m["type"] == "result", m
            results.append(m)
        events = [viewer.receive_json() for _ in jpegs]
    assert [m["frame"] for m in results] == list(range(len(jpegs)))
    methods = [m["registration"]["method"] for m in results]
    assert methods[0] == "features" and methods.count("track") >= len(jpegs) - 4
    errs = [drawing_error_cm(np.array(m["registration"]["H_drawing_from_frame"]), flight.H_drawing_from_frame[i], W, H)
            for i, m in enumerate(results)]
    assert max(errs) < 3.0, errs   # 80 px/m drawing, 640x360 frames: tracking keeps within a few cm
    assert all(m["latency_ms"] > 0 and m["dropped_total"] == 0 for m in results)
    assert [e["type"] for e in events] == ["registration"] * len(jpegs)
    assert events[5]["registration"] == results[5]["registration"]
    assert events[-1]["stream"] == {"received": len(jpegs), "answered": len(jpegs), "dropped_by_server": 0,
                                    "skipped_by_client": 0, "refused": 0}
    fid = results[0]["flight_id"]
    # the frame image is served while buffered
    img = client.get(events[-1]["frame_url"], params={"token": tokens["viewer"]})
    assert img.status_code == 200 and img.content == jpegs[-1]
    # registrations reach the store (batched, within a second)
    deadline = time.monotonic() + 5
    while True:
        fl = client.get(f"/api/sites/demo/flights/{fid}", params={"token": tokens["viewer"]}).json()
        if fl["frames"] == len(jpegs) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert fl["name"] == "test-flight" and fl["source"] == "stream"
    assert fl["frames"] == len(jpegs) and fl["registered"] == len(jpegs)
    assert fl["registrations"][3]["result"]["telemetry"]["lat"] == 47.0


def test_frames_the_sender_skipped_are_counted_for_viewers(client, tokens, jpegs):
    """A sender that skips stale frames (token flow control) leaves gaps in its frame numbers;
    viewers are told how many frames of the flight they did not get."""
    with client.websocket_connect(f"/api/sites/demo/live?token={tokens['viewer']}") as viewer, \
            client.websocket_connect(stream_url(tokens)) as ws:
        assert viewer.receive_json()["type"] == "hello"
        c = Conn(ws)
        for k, i in enumerate([0, 3, 4, 9]):
            c.send_bytes(frame_msg(i, jpegs[k]))
            assert c.next()["type"] == "result"
        events = [viewer.receive_json() for _ in range(4)]
    assert [e["stream"]["skipped_by_client"] for e in events] == [0, 2, 2, 6]
    assert events[-1]["stream"]["received"] == 4


def test_frames_refused_for_their_header_are_not_counted_as_skipped(client, tokens, jpegs):
    """Frames 1 and 2 were sent, and refused (an unknown header key, a latitude of 95°): they are
    counted as refused, not as frames the sender skipped for want of a token."""
    with client.websocket_connect(f"/api/sites/demo/live?token={tokens['viewer']}") as viewer, \
            client.websocket_connect(stream_url(tokens)) as ws:
        assert viewer.receive_json()["type"] == "hello"
        c = Conn(ws)
        c.send_bytes(frame_msg(0, jpegs[0]))
        assert c.next()["type"] == "result"
        c.send_bytes(frame_msg(1, jpegs[1], colour="red"))
        assert c.next()["type"] == "error"
        c.send_bytes(frame_msg(2, jpegs[2], lat=95.0))
        assert c.next()["type"] == "error"
        c.send_bytes(frame_msg(3, jpegs[3]))
        assert c.next()["type"] == "result"
        events = [viewer.receive_json() for _ in range(2)]
    assert events[-1]["stream"]["skipped_by_client"] == 0          # was 2
    assert events[-1]["stream"]["refused"] == 2 and events[-1]["stream"]["received"] == 4


def test_annotation_at_frame_pixel_maps_through_its_homography(client, tokens, jpegs, flight):
    with client.websocket_connect(f"/api/sites/demo/live?token={tokens['viewer']}") as viewer, \
            client.websocket_connect(stream_url(tokens)) as ws:
        viewer.receive_json()
        c = Conn(ws)
        for i in range(6):
            c.send_bytes(frame_msg(i, jpegs[i]))
            res = c.next()
        fid = res["flight_id"]
        r = client.post("/api/sites/demo/annotations", headers={"Authorization": f"Bearer {tokens['operator']}"},
                        json={"label": "spalling", "flight_id": fid, "frame_index": 5, "px": [320.0, 180.0]})
        assert r.status_code == 201, r.text
        a = r.json()
        evs = [viewer.receive_json() for _ in range(7)]
    truth = apply_homography(flight.H_drawing_from_frame[5], np.array([[320.0, 180.0]]))[0]
    assert np.hypot(a["x_m"] - truth[0], a["y_m"] - truth[1]) < 0.03
    assert a["frame"] == "f5" and a["frame_px"] == [320.0, 180.0]
    assert [e for e in evs if e["type"] == "annotation"][0]["annotation"]["id"] == a["id"]
    snap = client.get(a["snapshot_url"], params={"token": tokens["viewer"]})
    assert snap.status_code == 200 and snap.content[:2] == b"\xff\xd8"
    # outside the frame → 422
    r = client.post("/api/sites/demo/annotations", headers={"Authorization": f"Bearer {tokens['operator']}"},
                    json={"label": "x", "flight_id": fid, "frame_index": 5, "px": [900.0, 10.0]})
    assert r.status_code == 422


def _raw_header(header: bytes, jpeg: bytes) -> bytes:
    return len(header).to_bytes(4, "big") + header + jpeg


def _bad_cases(jpeg):
    big = b"\xff\xd8" + b"\0" * (300_000) + b"\xff\xd9"
    return {
        "corrupt_jpeg": (frame_msg(1, b"\xff\xd8\xff\xe0garbage-garbage\xff\xd9"), "not a readable image"),
        "truncated_jpeg": (frame_msg(2, jpeg[: len(jpeg) // 2]), "truncated JPEG"),
        "over_size_limit": (frame_msg(3, big), "over the limit"),
        "non_json_header": (len(b"{nope").to_bytes(4, "big") + b"{nope" + jpeg, "not UTF-8 JSON"),
        "header_length_past_end": ((10_000).to_bytes(4, "big") + b"{}", "runs past the end"),
        "header_length_too_big": ((1 << 30).to_bytes(4, "big") + b"{}", "out of range"),
        "lat_out_of_range": (frame_msg(4, jpeg, lat=123.0, lon=8.0), "header.lat"),
        "alt_not_a_number": (pack_frame({"frame": 5, "abs_alt_m": "high"}, jpeg), "header.abs_alt_m"),
        "negative_counter": (pack_frame({"frame": -1}, jpeg), "header.frame"),
        "counter_past_sqlite": (pack_frame({"frame": 2**70}, jpeg), "header.frame"),
        "header_nested_deep": (len(b"[" * 15000).to_bytes(4, "big") + b"[" * 15000 + jpeg, "nested too deeply"),
        "header_huge_integer": (_raw_header(b'{"frame": 1' + b"0" * 5000 + b"}", jpeg), "does not read"),
        "unknown_header_key": (pack_frame({"frame": 6, "speed": 3}, jpeg), "unknown key"),
        "no_image": (pack_frame({"frame": 7}, b""), "no image bytes"),
    }


@pytest.mark.parametrize("case", list(_bad_cases(b"\xff\xd8x\xff\xd9")))
def test_bad_frame_gets_an_error_and_the_stream_goes_on(client, tokens, jpegs, site, flight, case):
    from fastapi.testclient import TestClient

    from sitelens.server.app import create_app
    from sitelens.server.settings import Settings
    from synthetic import live_factory

    settings = Settings(site_dirs=(site.root,), max_frame_bytes=200_000, registrar_factory=live_factory(flight))
    msg, reason = _bad_cases(jpegs[0])[case]
    with TestClient(create_app(settings)) as tc, tc.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        c.send_bytes(msg)
        err = c.next()
        assert err["type"] == "error" and reason in err["reason"], err
        assert ws.receive_json() == {"type": "token", "count": 1}   # the token comes back
        c.send_bytes(frame_msg(10, jpegs[10]))
        ok = c.next()
        assert ok["type"] == "result" and ok["registration"]["ok"]


def test_text_message_is_the_wrong_type(client, tokens, jpegs):
    with client.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        c.tokens -= 1
        ws.send_text(json.dumps({"frame": 0}))
        err = c.next()
        assert err["type"] == "error" and "wrong message type" in err["reason"]
        c.send_bytes(frame_msg(0, jpegs[0]))
        assert c.next()["registration"]["ok"]


def test_freshest_frame_wins_when_a_client_ignores_its_tokens(client, tokens, jpegs):
    with client.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        for i in range(12):        # a burst, far beyond the 2 tokens it holds
            ws.send_bytes(frame_msg(i, jpegs[i]))
        seen_results, seen_dropped, last = [], [], None
        while len(seen_results) + len(seen_dropped) < 12:
            m = c.next()
            if m["type"] == "result":
                seen_results.append(m["frame"])
                last = m
            elif m["type"] == "dropped":
                seen_dropped += m["frames"]
    assert sorted(seen_results + seen_dropped) == list(range(12))
    assert seen_dropped, "a burst must drop stale frames"
    assert 11 in seen_results, "the freshest frame is never the one dropped"
    assert last["dropped_total"] == len(seen_dropped)


def test_worker_exception_is_a_per_frame_error(site, tokens, jpegs, flight):
    from fastapi.testclient import TestClient

    from sitelens.server.app import create_app
    from sitelens.server.settings import Settings
    from synthetic import live_factory

    inner = live_factory(flight)

    class Flaky:
        def __init__(self, s):
            self.r = inner(s)

        def register(self, image, *, name, telemetry=None):
            if name == "f2":
                raise ZeroDivisionError("boom")
            return self.r.register(image, name=name, telemetry=telemetry)

    settings = Settings(site_dirs=(site.root,), registrar_factory=Flaky)
    with TestClient(create_app(settings)) as tc, tc.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        out = []
        for i in range(5):
            c.send_bytes(frame_msg(i, jpegs[i]))
            out.append(c.next())
    assert [m["type"] for m in out] == ["result", "result", "error", "result", "result"]
    assert "ZeroDivisionError: boom" in out[2]["reason"]
    assert all(m["registration"]["ok"] for m in out if m["type"] == "result")


def test_site_without_references_answers_each_frame_with_its_reason(site, tokens, jpegs):
    """The default registrar (features + tracking) on a site with no references: not ok, with a reason."""
    from fastapi.testclient import TestClient

    from sitelens.server.app import create_app
    from sitelens.server.settings import Settings

    with TestClient(create_app(Settings(site_dirs=(site.root,), registration="features"))) as tc, \
            tc.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        c.send_bytes(frame_msg(0, jpegs[0]))
        m = c.next()
    assert m["type"] == "result" and not m["registration"]["ok"]
    assert "reference" in m["registration"]["reason"]


def test_non_finite_numbers_in_a_registration_do_not_break_the_stream(site, tokens, jpegs):

    from fastapi.testclient import TestClient

    from sitelens.register.result import Registration
    from sitelens.server.app import create_app
    from sitelens.server.settings import Settings

    class Unbounded:
        def __init__(self, s):
            pass

        def register(self, image, *, name, telemetry=None):
            return Registration(frame=name, method="features", status="ok", width=image.shape[1],
                                height=image.shape[0], H_drawing_from_frame=np.eye(3), inliers=4,
                                error_estimate_cm=float("inf"))

    with TestClient(create_app(Settings(site_dirs=(site.root,), registrar_factory=Unbounded))) as tc, \
            tc.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        for i in range(2):
            c.send_bytes(frame_msg(i, jpegs[i]))
            m = c.next()
            assert m["type"] == "result" and m["registration"]["error_estimate_cm"] is None


def test_a_row_the_store_refuses_costs_only_itself(site, tokens, jpegs, flight, monkeypatch):
    """The site's writer stores rows of all its streams in one transaction; one row SQLite
    refused (a frame counter past its INTEGER, before the header check) lost every row of that
    batch, of every stream. Now the batch is stored again row by row."""
    from fastapi.testclient import TestClient

    from sitelens.server import stream as stream_mod
    from sitelens.server.app import create_app
    from sitelens.server.settings import Settings
    from synthetic import live_factory

    monkeypatch.setattr(stream_mod, "MAX_FRAME_COUNTER", 2**80)   # let the bad counter through
    settings = Settings(site_dirs=(site.root,), registrar_factory=live_factory(flight))
    with TestClient(create_app(settings)) as tc:
        with tc.websocket_connect(stream_url(tokens)) as a, \
                tc.websocket_connect(f"/api/sites/demo/stream?token={tokens['operator']}&flight=bad") as b:
            ca, cb = Conn(a), Conn(b)
            for i in range(3):
                ca.send_bytes(frame_msg(i, jpegs[i]))
                assert ca.next()["type"] == "result"
            cb.send_bytes(pack_frame({"frame": 2**70, "name": "f3"}, jpegs[3]))
            assert cb.next()["type"] == "result"
            for i in range(3, 6):
                ca.send_bytes(frame_msg(i, jpegs[i]))
                assert ca.next()["type"] == "result"
        deadline = time.monotonic() + 10
        while True:
            st = tc.get(f"/api/sites/demo/streams?token={tokens['viewer']}").json()
            if st["registrations_stored"] + st["registrations_not_stored"] >= 7 or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        flights = {f["name"]: f for f in tc.get(f"/api/sites/demo/flights?token={tokens['viewer']}").json()}
    assert st["registrations_stored"] == 6 and st["registrations_not_stored"] == 1, st
    assert flights["test-flight"]["frames"] == 6 and flights["bad"]["frames"] == 0


def test_frame_index_and_frame_naming_two_frames_is_422(client, tokens, jpegs):
    """Given both, the annotation went on frame_index's frame and the named frame was dropped
    without a word."""
    with client.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        for i in range(2):
            c.send_bytes(frame_msg(i, jpegs[i]))
            res = c.next()
        fid = res["flight_id"]
        op = {"Authorization": f"Bearer {tokens['operator']}"}
        r = client.post("/api/sites/demo/annotations", headers=op,
                        json={"label": "x", "px": [10, 10], "flight_id": fid, "frame_index": 0, "frame": "f1"})
        assert r.status_code == 422 and "frame_index 0 is frame 'f0', not frame 'f1'" in r.json()["detail"], r.text
        r = client.post("/api/sites/demo/annotations", headers=op,
                        json={"label": "x", "px": [10, 10], "flight_id": fid, "frame_index": 1, "frame": "f1"})
        assert r.status_code == 201 and r.json()["frame"] == "f1", r.text


def test_a_flight_name_with_a_control_character_is_refused(client, tokens):
    """Every other stored name goes through plain_text; ?flight= was stored with a newline."""
    with pytest.raises(WebSocketDenialResponse) as e:
        with client.websocket_connect(f"/api/sites/demo/stream?token={tokens['operator']}&flight=f%0Aone"):
            pass
    assert e.value.status_code == 422
    assert client.get("/api/sites/demo/flights", headers={"Authorization": f"Bearer {tokens['viewer']}"}).json() == []
