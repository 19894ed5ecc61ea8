"""The Gabriel adapter: one loopback round trip speaking gabriel-protocol over the engine's WebSocket.

Gabriel's own client (``gabriel-client``) is deliberately not installed (it would replace the
contrib cv2); the test speaks the protocol with ``websockets`` and the protobuf messages.
"""
from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.geo.homography import H_drawingpx_from_drawing, apply_homography, normalize
from sitelens.site import Site

gabriel_pb2 = pytest.importorskip("gabriel_protocol.v1.gabriel_pb2")
from websockets.asyncio.client import connect  # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidHandshake  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PX_PER_M = 60.0


def _texture(w: int, h: int, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for scale, amp in ((3, 40), (12, 50), (48, 60)):
        n = rng.normal(0, 1, (h // scale + 2, w // scale + 2)).astype(np.float32)
        img += amp * cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w]
    g = np.clip(img + 128, 0, 255).astype(np.uint8)
    return cv2.merge([g, g, g])


def _view(drawing: np.ndarray, corners_m: np.ndarray, size=(640, 360)) -> tuple[np.ndarray, np.ndarray]:
    """A frame looking at the drawing quadrilateral ``corners_m`` (TL, TR, BR, BL): (image, H_drawing_from_frame)."""
    w, h = size
    px = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
    H = normalize(cv2.getPerspectiveTransform(px, corners_m.astype(np.float32)))
    A = H_drawingpx_from_drawing(PX_PER_M, drawing.shape[0])
    img = cv2.warpPerspective(drawing, np.linalg.inv(A @ H), (w, h), flags=cv2.INTER_LINEAR)
    return img, H


@pytest.fixture(scope="module")
def gabriel_site(tmp_path_factory):
    from sitelens.register.site_setup import add_reference

    root = tmp_path_factory.mktemp("gabriel")
    drawing = _texture(int(16 * PX_PER_M), int(9 * PX_PER_M))
    site = Site.init(root / "site", drawing, PX_PER_M, name="gab")
    ref, H_ref = _view(drawing, np.array([[3, 7.5], [11, 7.5], [11, 3], [3, 3]], float))
    cv2.imwrite(str(root / "ref.jpg"), ref, [cv2.IMWRITE_JPEG_QUALITY, 95])
    gx, gy = np.meshgrid(np.linspace(40, 600, 4), np.linspace(30, 330, 3))
    px = np.column_stack([gx.ravel(), gy.ravel()])
    pairs = [{"px": p.tolist(), "drawing_m": d.tolist()} for p, d in zip(px, apply_homography(H_ref, px))]
    (root / "ref.pairs.json").write_text(json.dumps(pairs))
    add_reference(site, root / "ref.jpg", root / "ref.pairs.json")
    site.close()
    query, H_true = _view(drawing, np.array([[4.2, 7.0], [11.5, 7.3], [11.8, 3.2], [4.0, 3.0]], float))
    ok, jpeg = cv2.imencode(".jpg", query, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return root / "site", jpeg.tobytes(), H_true


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _input(frame_id: int, payload: bytes, kind) -> bytes:
    m = gabriel_pb2.FromClient()
    m.input.frame_id = frame_id
    m.input.producer_id = "drone"
    m.input.target_engine_ids.append("sitelens-register")
    m.input.input_frame.payload_type = kind
    m.input.input_frame.byte_payload = payload
    return m.SerializeToString()


class _EngineGone(Exception):
    """The engine ended before it answered: the port picked free was taken before it bound it."""


async def _round_trips(port: int, jpeg: bytes, proc: subprocess.Popen) -> list:
    deadline = time.monotonic() + 40
    while True:
        if proc.poll() is not None:
            raise _EngineGone(port)
        try:
            ws = await connect(f"ws://localhost:{port}", max_size=None, open_timeout=2)
            reg = gabriel_pb2.FromClient()
            reg.registration.client_info.Pack(gabriel_pb2.Status(message="sitelens test client"))
            await ws.send(reg.SerializeToString())
            hello = gabriel_pb2.ToClient.FromString(await asyncio.wait_for(ws.recv(), 30))
            break
        except (OSError, EOFError, ValueError, asyncio.TimeoutError, ConnectionClosed, InvalidHandshake):
            # not listening yet, or another program's server on that port (then the engine ends)
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        assert hello.WhichOneof("message_type") == "registered"
        assert "sitelens-register" in hello.registered.engine_ids
        header = json.dumps({"name": "frames/q.jpg", "telemetry": {"t_s": 1.5, "lat": 40.0, "lon": -79.9}}).encode()
        sends = [
            _input(1, jpeg, gabriel_pb2.PayloadType.IMAGE),
            _input(2, jpeg[: len(jpeg) // 2], gabriel_pb2.PayloadType.IMAGE),  # truncated JPEG
            _input(3, header + b"\n" + jpeg, gabriel_pb2.PayloadType.OTHER),
            _input(4, b'{"telemetry": {"lat": 123}}\n' + jpeg, gabriel_pb2.PayloadType.OTHER),
        ]
        results = []
        for msg in sends:  # one at a time: each waits for its token back
            await ws.send(msg)
            while True:
                to = gabriel_pb2.ToClient.FromString(await asyncio.wait_for(ws.recv(), 60))
                if to.WhichOneof("message_type") == "result_wrapper":
                    break
            assert to.result_wrapper.return_token
            results.append(to.result_wrapper.result)
        return results


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # whatever is left of the group this test started
    except ProcessLookupError:
        pass
    proc.wait(timeout=10)


def _engine_round_trips(site_dir: Path, jpeg: bytes, log: Path, tries: int = 5) -> list:
    """The engine started on a free port and the round trips through it; a port picked free can
    be taken by another program before the engine binds it, and then another port is tried."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for _ in range(tries):
        port = _free_port()
        with open(log, "wb") as logf:
            # its own process group: Gabriel forks the engine into a second process
            proc = subprocess.Popen([sys.executable, "-m", "sitelens.server.gabriel_engine", str(site_dir),
                                     "--port", str(port), "--method", "features"],
                                    cwd=REPO, env=env, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            return asyncio.run(_round_trips(port, jpeg, proc))
        except _EngineGone:
            continue
        finally:
            _stop(proc)
    raise AssertionError(f"the engine ended before answering on {tries} ports: "
                         + log.read_bytes().decode(errors="replace")[-2000:])


def test_gabriel_round_trip(gabriel_site):
    site_dir, jpeg, H_true = gabriel_site
    log = site_dir.parent / "engine.log"
    results = _engine_round_trips(site_dir, jpeg, log)
    out = log.read_bytes()
    ok, truncated, with_tel, bad_tel = results
    S = gabriel_pb2.StatusCode
    assert ok.status.code == S.SUCCESS, (ok.status.message, out.decode(errors="replace")[-2000:])
    reg = json.loads(ok.string_result)
    assert reg["ok"] and reg["method"] == "features", reg
    grid = np.array([[x, y] for x in (0, 320, 640) for y in (0, 180, 360)], float)
    err_cm = 100 * np.linalg.norm(apply_homography(np.array(reg["H_drawing_from_frame"]), grid)
                                  - apply_homography(H_true, grid), axis=1).max()
    assert err_cm < 5.0, err_cm
    assert truncated.status.code == S.WRONG_INPUT_FORMAT and "truncated" in truncated.status.message
    assert with_tel.status.code == S.SUCCESS and json.loads(with_tel.string_result)["frame"] == "frames/q.jpg"
    assert bad_tel.status.code == S.WRONG_INPUT_FORMAT and "lat" in bad_tel.status.message
    assert [r.frame_id for r in results] == [1, 2, 3, 4]


def test_a_port_in_use_is_one_line_and_an_exit(gabriel_site):
    """Gabriel's server failing to bind left its engine process running, and the command hung at
    exit behind a traceback; now the port is checked first."""
    site_dir, _, _ = gabriel_site
    with socket.socket() as held:
        held.bind(("localhost", 0))
        held.listen()
        port = held.getsockname()[1]
        t = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "sitelens.server.gabriel_engine", str(site_dir), "--port", str(port)],
                           cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                           timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.strip() == f"sitelens: error: --port {port}: already in use on 127.0.0.1 (Address already in use)"
    assert time.monotonic() - t < 60


@pytest.mark.parametrize("camera", ["folder", "missing.json", "partial.json"])
def test_a_bad_camera_file_is_one_line_and_an_exit(gabriel_site, camera):
    """The camera file was first read inside Gabriel's engine process: a traceback there, and
    the server went on running without an engine."""
    site_dir, _, _ = gabriel_site
    cam = site_dir.parent / camera
    if camera == "folder":
        cam.mkdir(exist_ok=True)
    elif camera == "partial.json":
        cam.write_text('{"width": 10}')
    r = subprocess.run([sys.executable, "-m", "sitelens.server.gabriel_engine", str(site_dir), "--port",
                        str(_free_port()), "--camera", str(cam)],
                       cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sitelens: error: {cam}"), err


def test_a_header_json_cannot_read_is_a_wrong_format_answer_not_the_engines_end():
    """A deeply nested header (RecursionError) or a 4400-digit number (ValueError) escaped
    handle(), and Gabriel's engine loop, which has no try, ended its process for every client."""
    from sitelens.server.gabriel_engine import RegistrationEngine

    class Never:
        def register(self, image, name, telemetry=None):
            raise AssertionError("not reached")

    eng = RegistrationEngine(Never())
    for hdr, says in ((b"[" * 5000, "nested too deeply"), (b'{"name": ' + b"1" * 4400 + b"}", "does not read")):
        f = gabriel_pb2.InputFrame(payload_type=gabriel_pb2.PayloadType.OTHER, byte_payload=hdr + b"\n\xff\xd8junk")
        r = eng.handle(f, None)
        assert r.status.code == gabriel_pb2.StatusCode.WRONG_INPUT_FORMAT and says in r.status.message, r.status


def _gabriel_cli(site_dir: Path, *extra: str, port: int | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitelens", "gabriel", str(site_dir), "--port",
                           str(port or _free_port()), *extra],
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                          timeout=120)


def test_a_site_the_engine_cannot_load_is_one_line_and_an_exit(gabriel_site, tmp_path):
    """A reference photo gone: the engine process died in a traceback while the server went on
    accepting clients and never answered a frame; a site without references (features) or geo
    (gps) answered every frame "not ok"."""
    import shutil

    site_dir, _, _ = gabriel_site
    broken = tmp_path / "site"
    shutil.copytree(site_dir, broken)
    for f in (broken / "references").iterdir():
        f.unlink()
    shutil.rmtree(broken / "cache", ignore_errors=True)
    r = _gabriel_cli(broken, "--method", "features")
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and "reference image is missing" in err[0], r.stderr[-2000:]
    empty = Site.init(tmp_path / "empty", _texture(320, 180), PX_PER_M, name="empty")
    empty.close()
    for method, why in (("features", "has no reference photos"), ("gps", "has no facade georeference")):
        r = _gabriel_cli(tmp_path / "empty", "--method", method)
        assert r.returncode == 2 and why in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]


def test_sigterm_ends_the_engine_process_too(gabriel_site):
    """`sitelens gabriel` stopped by SIGTERM (systemctl stop) left Gabriel's forked engine
    running as an orphan with the site loaded."""
    site_dir, _, _ = gabriel_site
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sitelens", "gabriel", str(site_dir), "--port", str(port),
                             "--method", "features"], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:          # serving: the engine process has been forked
            with socket.socket() as s:
                if s.connect_ex(("localhost", port)) == 0:
                    break
            time.sleep(0.5)
        else:
            raise AssertionError("the engine never listened")
        time.sleep(2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 143 and err.decode().strip().endswith("sitelens: terminated"), err   # not "interrupted"
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            try:
                os.killpg(proc.pid, 0)              # anything of the group left?
            except ProcessLookupError:
                break
            time.sleep(0.5)
        else:
            raise AssertionError("a process of the engine outlived SIGTERM")
    finally:
        _stop(proc)
