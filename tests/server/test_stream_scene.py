"""The stream endpoint with the site's real registration pipeline on a synthetic scene with exact truth."""
from __future__ import annotations

import json

import numpy as np

from sitelens.geo.homography import apply_homography
from test_stream import Conn
from sitelens.server.auth import create_token
from sitelens.server.settings import Settings
from sitelens.stream_client import open_source, telemetry_header, pack_frame


def test_scene_frames_are_registered_onto_the_drawing_within_10_cm(small_scene, tmp_path):
    from fastapi.testclient import TestClient

    from sitelens.server.app import create_app
    from sitelens.register.scene import site_from_scene

    site = site_from_scene(small_scene, tmp_path / "site")
    token = create_token(site, "operator")
    name = site.config.name
    frames, fps = open_source(small_scene, max_frames=3)
    assert frames[1].telemetry is not None and frames[1].telemetry.lat is not None
    truth = {f["frame"]: f for f in json.loads((small_scene / "truth.json").read_text())["frames"]}
    with TestClient(create_app(Settings(site_dirs=(site.root,)))) as tc, \
            tc.websocket_connect(f"/api/sites/{name}/stream?token={token}") as ws:
        c = Conn(ws)
        got = []
        for f in frames:
            c.send_bytes(pack_frame(telemetry_header(f.index, f.name, f.t_s, f.telemetry), f.load()))
            got.append(c.next())
    site.close()
    for m in got:
        assert m["type"] == "result", m
        reg = m["registration"]
        assert reg["ok"], reg
        t = truth[m["name"]]
        pts = [p for p in t["eval_points"] if p["on_main_plane"]]
        err = 100 * np.linalg.norm(apply_homography(np.array(reg["H_drawing_from_frame"]), np.array([p["px"] for p in pts]))
                                   - np.array([p["drawing_m"] for p in pts]), axis=1)
        assert np.percentile(err, 95) < 10.0, (m["name"], reg["method"], np.percentile(err, 95))
