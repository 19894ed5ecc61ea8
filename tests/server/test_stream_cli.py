"""``sitelens stream`` / ``token create`` end to end, replay sources, and follow-ups down the stream."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from synthetic import live_factory
from test_live_server import write_frames
from test_stream import Conn, frame_msg, stream_url
from sitelens.server.runner import serve_in_background
from sitelens.server.settings import Settings
from sitelens.stream_client import open_source

REPO = Path(__file__).resolve().parents[2]


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "sitelens", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_token_create_cli(site):
    r = run_cli("token", "create", str(site.root), "--role", "viewer", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["role"] == "viewer" and out["token"].startswith("slt_")
    from sitelens.server.auth import token_role

    assert token_role(site, out["token"]) == "viewer"
    bad = run_cli("token", "create", str(site.root / "nope"), "--role", "viewer")
    assert bad.returncode == 2 and "does not exist" in bad.stderr and bad.stderr.count("\n") == 1


def test_stream_cli_replays_a_frame_folder_with_telemetry(site, flight, tokens, jpegs, tmp_path):
    folder = write_frames(tmp_path / "frames", jpegs)
    url, stop = serve_in_background([site.root], settings=Settings(site_dirs=(site.root,),
                                                                   registrar_factory=live_factory(flight)))
    try:
        r = run_cli("stream", url.replace("http://", "ws://") + "/api/sites/demo/stream", str(folder),
                    "--telemetry", str(tmp_path / "flight.csv"), "--fps", "30", "--token", tokens["operator"], "--json")
        denied = run_cli("stream", url + "/sites/demo", str(folder), "--token", tokens["viewer"])
    finally:
        stop()
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["frames_offered"] == len(jpegs) and s["answered"] == s["frames_sent"] > 10
    assert s["registered"] == s["answered"] and s["errors"] == 0 and s["rtt_latency_ms_p95"] > 0
    assert "registered" in r.stderr      # live progress goes to stderr
    assert denied.returncode == 2 and "HTTP 403" in denied.stderr


def test_open_source_reads_an_mp4(tmp_path, flight):
    path = tmp_path / "flight.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (640, 360))
    assert vw.isOpened()
    for f in flight.frames[:6]:
        vw.write(f)
    vw.release()
    frames, fps = open_source(path)
    assert fps == 25.0 and len(frames) == 6 and frames[2].name == "flight_000002"
    img = cv2.imdecode(np.frombuffer(frames[2].load(), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 640, 3)


def test_followup_goes_down_the_stream_and_is_closed_by_a_covering_frame(client, tokens, jpegs, flight):
    from sitelens.geo.homography import apply_homography

    auth = {"Authorization": f"Bearer {tokens['operator']}"}
    with client.websocket_connect(stream_url(tokens)) as ws:
        c = Conn(ws)
        c.send_bytes(frame_msg(0, jpegs[0]))
        assert c.next()["registration"]["ok"]
        # a small region in the middle of frame 1's view, asked at a resolution it already has
        centre = apply_homography(flight.H_drawing_from_frame[1], np.array([[320.0, 180.0]]))[0]
        region = [centre[0] - 0.5, centre[1] - 0.5, centre[0] + 0.5, centre[1] + 0.5]
        r = client.post("/api/sites/demo/followups", headers=auth,
                        json={"region_drawing_m": region, "gsd_cm_per_px": 5.0, "note": "look closer"})
        assert r.status_code == 201, r.text
        fid = r.json()["id"]
        opened = c.next(kinds=("followup",))
        assert opened["action"] == "opened" and opened["followup"]["id"] == fid
        assert opened["followup"]["plan"] is not None
        c.send_bytes(frame_msg(1, jpegs[1]))
        got = [c.next(kinds=("result", "followup")) for _ in range(2)]
    closed = [m for m in got if m["type"] == "followup"]
    assert closed and closed[0]["action"] == "closed" and closed[0]["followup"]["closed_by_frame"] == "f1"
    listed = client.get("/api/sites/demo/followups", headers=auth).json()
    assert [(f["id"], f["status"]) for f in listed] == [(fid, "closed")]
