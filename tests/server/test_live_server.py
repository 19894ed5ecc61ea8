"""A real uvicorn on 127.0.0.1: replayed streams, faults, and a SIGKILL crash-recovery test."""
from __future__ import annotations

import base64
import http.client
import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from synthetic import live_factory
from sitelens.server.runner import serve_in_background
from sitelens.server.settings import Settings
from sitelens.stream_client import open_source, pack_frame, replay

REPO = Path(__file__).resolve().parents[2]


def get_json(url, token):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def post_json(url, token, body):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.status, json.loads(r.read())


def write_frames(folder: Path, jpegs) -> Path:
    folder.mkdir()
    for i, j in enumerate(jpegs):
        (folder / f"frame_{i:04d}.jpg").write_bytes(j)
    with open(folder.parent / "flight.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "t_s", "lat", "lon", "abs_alt_m", "rel_alt_m", "gimbal_yaw_deg", "gimbal_pitch_deg",
                    "gimbal_roll_deg"])
        for i in range(len(jpegs)):
            w.writerow([i, i / 30, 47.0 + i * 1e-6, 8.0, 420.0, 20.0, 180.0, -5.0, 0.0])
    return folder


class RawWS:
    """A hand-made WebSocket client over a plain socket, to misbehave at the frame level."""

    def __init__(self, port: int, path: str, rcvbuf: int | None = None):
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert b" 101 " in head.split(b"\r\n")[0], head

    @staticmethod
    def frame(payload: bytes, opcode: int = 2) -> bytes:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + n.to_bytes(2, "big")
        else:
            head += bytes([0x80 | 127]) + n.to_bytes(8, "big")
        return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


@pytest.fixture
def server(site, flight, tokens):
    settings = Settings(site_dirs=(site.root,), registrar_factory=live_factory(flight), send_queue_max=8,
                        send_timeout_s=1.0)
    url, stop = serve_in_background([site.root], settings=settings)
    yield url
    stop()


def test_replay_through_a_real_server(server, tokens, jpegs, tmp_path):
    frames, fps = open_source(write_frames(tmp_path / "frames", jpegs), tmp_path / "flight.csv", fps=30)
    assert frames[3].telemetry is not None and abs(frames[3].telemetry.lat - 47.000003) < 1e-9
    ws_url = server.replace("http://", "ws://") + "/api/sites/demo/stream"
    import asyncio

    # the frames of a 30 fps video (their telemetry by that time) offered at 10 fps, as in the flood
    # test below: at 30 fps a loaded 2-core runner leaves frames unanswered
    summary, results = asyncio.run(replay(ws_url, frames, 10.0, token=tokens["operator"], keep_results=True))
    assert summary.closed_reason is None and summary.errors == 0
    assert summary.answered == summary.frames_sent and summary.frames_sent + summary.dropped_client == len(jpegs)
    assert summary.registered == summary.answered and summary.registered_fraction > 0.5
    assert summary.methods.get("track", 0) >= summary.answered - 4
    assert results[2]["registration"]["frame"] == results[2]["name"]
    # every answered registration reaches the store (batched, at most ~0.5 s late), none is lost
    deadline = time.monotonic() + 10
    while True:
        doc = get_json(server + "/api/sites/demo/streams", tokens["viewer"])
        if doc["registrations_stored"] >= summary.answered or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert doc["registrations_not_stored"] == 0 and doc["registrations_stored"] >= summary.answered


def test_disconnect_mid_frame_and_a_slow_reader_do_not_hurt_other_streams(server, tokens, jpegs, tmp_path):
    port = int(server.rsplit(":", 1)[1])
    path = f"/api/sites/demo/stream?token={tokens['operator']}"
    # 1. a client that dies half-way through a frame
    half = RawWS(port, path)
    msg = RawWS.frame(pack_frame({"frame": 0}, jpegs[0]))
    half.sock.sendall(msg[: len(msg) // 2])
    half.sock.close()
    # 2. a client that floods bad frames and never reads: its answers pile up until it is closed
    slow = RawWS(port, path, rcvbuf=4096)
    flood = RawWS.frame(b"\x00\x00\x00\x05{nope")
    stop_flood = threading.Event()

    def do_flood():
        try:
            for _ in range(400):          # 20 000 bad frames, 2 answers each, none read
                if stop_flood.is_set():
                    return
                slow.sock.sendall(flood * 50)
                time.sleep(0.002)
        except OSError:
            pass

    t = threading.Thread(target=do_flood, daemon=True)
    t.start()
    # 3. meanwhile a well-behaved stream is served in full; offered at 10 fps, each frame has 100 ms,
    # a loaded 2-core registration (at 30 fps, three busy loops beside the test left 11 of 24 answered)
    frames, fps = open_source(write_frames(tmp_path / "frames", jpegs), None, fps=10)
    import asyncio

    ws_url = server.replace("http://", "ws://") + "/api/sites/demo/stream"
    summary, _ = asyncio.run(replay(ws_url, frames, fps, token=tokens["operator"]))
    # served, and every answer a registration; on 2 cores beside the flood some frames go stale on
    # the client (live: dropped, not queued), so at least half of them are asked of it; every
    # frame is sent or dropped (tests/server/test_stream_client_drain.py pins that down)
    assert summary.errors == 0 and summary.closed_reason is None and summary.registered == summary.answered
    assert summary.frames_sent + summary.dropped_client == len(jpegs) and summary.answered >= len(jpegs) // 2
    deadline = time.monotonic() + 20
    while True:
        ended = get_json(server + "/api/sites/demo/streams", tokens["viewer"])["ended"]
        reasons = [e["ended"] for e in ended]
        if any("not reading" in (r or "") for r in reasons) or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    stop_flood.set()
    slow.sock.close()
    assert any("not reading" in (r or "") for r in reasons), reasons
    assert "client disconnected" in reasons or "client closed" in reasons, reasons
    assert get_json(server + "/api/health", tokens["viewer"])["ok"]


def _start(site_dir: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "sitelens", "serve", str(site_dir), "--port", "0"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    m = re.search(r"http://127\.0\.0\.1:(\d+)", line)
    assert m, line
    url = m.group(0)
    deadline = time.monotonic() + 30
    while True:
        try:
            urllib.request.urlopen(url + "/api/health", timeout=1)
            return proc, url
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                proc.kill()
                raise
            time.sleep(0.1)


def test_sigkill_loses_no_acknowledged_annotation(site, tokens):
    site.close()
    proc, url = _start(site.root)
    acked = []
    try:
        stop = threading.Event()

        def writer(k):
            i = 0
            while not stop.is_set():
                try:
                    status, a = post_json(url + "/api/sites/demo/annotations", tokens["operator"],
                                          {"label": f"w{k}-{i}", "drawing_m": [float(i % 20), 1.0 + k]})
                except (OSError, http.client.HTTPException):
                    return  # the server died mid-request: not acknowledged
                assert status == 201
                acked.append(a["label"])
                i += 1

        threads = [threading.Thread(target=writer, args=(k,)) for k in range(3)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 60      # writers that stopped early (an error answer) end the wait
        while len(acked) < 40 and any(t.is_alive() for t in threads) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(acked) >= 40, f"only {len(acked)} annotations acknowledged before the writers stopped"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        stop.set()
        for t in threads:
            t.join(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    proc2, url2 = _start(site.root)
    try:
        stored = {a["label"] for a in get_json(url2 + "/api/sites/demo/annotations", tokens["viewer"])}
    finally:
        proc2.send_signal(signal.SIGTERM)
        proc2.wait(10)
    assert len(acked) >= 40
    missing = set(acked) - stored
    assert not missing, f"{len(missing)} acknowledged annotations lost: {sorted(missing)[:5]}"
