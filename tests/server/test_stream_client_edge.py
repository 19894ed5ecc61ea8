"""Edge cases of the replay client (``sitelens stream``): a server that closes mid-stream, bad
sources and URLs, Ctrl-C, ``--max-frames``, and the source's own frame rate against ``--fps``.

A scripted WebSocket server (no sitelens server) answers each frame at once; it runs in a thread
so that the CLI, in a subprocess, can stream to it.
"""
from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.stream_client import open_source, replay

REPO = Path(__file__).resolve().parents[2]
TOKEN = "slt_secretsecretsecret"


def run_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "sitelens", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def one_line_error(r, *parts):
    """Exit 2, one ``sitelens: error:`` line naming ``parts``, no traceback, never the token."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stderr.startswith("sitelens: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert "Traceback" not in r.stderr and TOKEN not in r.stderr, r.stderr
    for p in parts:
        assert p in r.stderr, r.stderr


def frame_folder(folder: Path, n: int, suffix: str = ".jpg") -> Path:
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        ok, buf = cv2.imencode(suffix, img)
        assert ok
        (folder / f"f{i:03d}{suffix}").write_bytes(buf.tobytes())
    return folder


def scene_folder(root: Path, n: int = 12, fps: float = 10.0) -> Path:
    """A minimal scene: ``n`` frames at ``fps``, and telemetry whose lat is the time in µdeg."""
    root.mkdir()
    frame_folder(root / "frames", n)
    root.joinpath("scene.json").write_text(json.dumps({
        "fps": fps, "frames": [f"frames/f{i:03d}.jpg" for i in range(n)], "telemetry": ["flight.csv"]}))
    rows = ["t_s,lat,lon,abs_alt_m,rel_alt_m,gimbal_yaw_deg,gimbal_pitch_deg,gimbal_roll_deg"]
    rows += [f"{i * 0.05:.2f},{47 + i * 0.05 * 1e-6:.9f},8.0,500,60,0,-90,0" for i in range(int(4 * n / fps * 20))]
    root.joinpath("flight.csv").write_text("\n".join(rows) + "\n")
    return root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ScriptedServer:
    """A stream endpoint in a thread: a token at once, then per frame a result and a token; after
    ``close_after`` frames it closes the stream with ``close_code`` (and an empty reason);
    ``text`` is sent instead of the first token when given."""

    def __init__(self, close_after: int | None = None, close_code: int = 1012, text: str | None = None):
        self.close_after, self.close_code, self.text = close_after, close_code, text
        self.frames: list[int] = []
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> str:
        self._thread.start()
        assert self._ready.wait(10)
        return f"ws://127.0.0.1:{self.port}/api/sites/demo/stream"

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()

        async def handler(ws):
            await ws.send(self.text if self.text is not None else json.dumps({"type": "token", "count": 1}))
            async for raw in ws:
                n = int.from_bytes(raw[:4], "big")
                frame = json.loads(raw[4:4 + n])["frame"]
                self.frames.append(frame)
                await ws.send(json.dumps({"type": "result", "frame": frame, "latency_ms": 1.0,
                                          "registration": {"ok": True, "method": "scripted"}}))
                if self.close_after is not None and len(self.frames) >= self.close_after:
                    await ws.close(self.close_code)          # a server shutting down: no reason
                    return
                await ws.send(json.dumps({"type": "token", "count": 1}))

        async with serve(handler, "127.0.0.1", 0) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()


def _replay(url, frames, fps=20.0, **kw):
    return asyncio.run(replay(url, frames, fps, **kw))


# 2. a server that closes mid-stream ------------------------------------------------------------

@pytest.mark.parametrize("code, text", [(1012, "1012 (service restart)"), (1001, "1001 (going away)"),
                                        (1000, "1000 (OK)")])    # 1000 too, when it comes before the end
def test_a_server_closing_mid_stream_is_recorded_and_ends_the_offering(tmp_path, code, text):
    # 5 fps: the close (on frame 1, at ~0.2 s) is seen long before frame 2 is due (0.4 s)
    frames, _ = open_source(frame_folder(tmp_path / "frames", 30), fps=5.0)
    with ScriptedServer(close_after=2, close_code=code) as url:
        t = time.perf_counter()
        s, _ = _replay(url, frames, fps=5.0)
        took = time.perf_counter() - t
    assert s.closed_reason == text, s
    # the offering stopped when the stream closed: no frame offered (and counted dropped) after it
    assert s.frames_in_source == 30 and s.frames_offered <= 3 and s.answered == 2, s
    assert s.frames_sent + s.dropped_client == s.frames_offered and s.dropped_client <= 1, s
    assert took < 3.0, took             # not the 6 s of offering all 30 frames


def test_cli_exits_1_and_says_so_when_the_server_closes_mid_stream(tmp_path):
    folder = frame_folder(tmp_path / "frames", 30)
    with ScriptedServer(close_after=5, close_code=1012) as url:
        r = run_cli("stream", url, str(folder), "--fps", "20", "--token", TOKEN)
        j = run_cli("stream", url, str(folder), "--fps", "20", "--token", TOKEN, "--json")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "closed by the server: 1012 (service restart)" in r.stdout
    assert "did not complete: the server closed the stream: 1012 (service restart)" in r.stderr
    assert "Traceback" not in r.stderr and TOKEN not in r.stderr + r.stdout
    assert j.returncode == 1 and json.loads(j.stdout)["closed_reason"] == "1012 (service restart)"


def test_a_full_replay_has_no_closed_reason_and_exits_0(tmp_path):
    folder = frame_folder(tmp_path / "frames", 6)
    with ScriptedServer() as url:
        r = run_cli("stream", url, str(folder), "--fps", "30", "--token", TOKEN, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["closed_reason"] is None and s["answered"] == s["frames_offered"] == s["frames_in_source"] == 6


# 3. a scene frame missing, a frame that goes missing -----------------------------------------

def test_a_scene_frame_missing_is_named_before_connecting(tmp_path):
    scene = scene_folder(tmp_path / "scene")
    (scene / "frames" / "f005.jpg").unlink()
    with pytest.raises(FormatError, match=r"scene\.json: frame 'frames/f005\.jpg': .*f005\.jpg does not exist"):
        open_source(scene)
    # nothing listens on that port: the source is checked first, it is not "cannot connect"
    r = run_cli("stream", f"ws://127.0.0.1:{free_port()}/api/sites/demo/stream", str(scene), "--token", TOKEN)
    one_line_error(r, "frames/f005.jpg", "does not exist")


def test_a_frame_gone_during_the_replay_is_a_format_error_naming_it(tmp_path):
    folder = frame_folder(tmp_path / "frames", 10)
    frames, _ = open_source(folder, fps=20.0)
    (folder / "f004.jpg").unlink()
    with ScriptedServer() as url:
        with pytest.raises(FormatError, match=r"frame f004\.jpg: cannot be read: .*f004\.jpg: No such file"):
            _replay(url, frames)


# 4. bad sources, bad URLs, not a stream endpoint: one line, exit 2 -----------------------------

def test_an_unreadable_png_is_found_when_the_folder_is_opened(tmp_path):
    folder = frame_folder(tmp_path / "frames", 3, ".png")
    (folder / "f001.png").write_bytes(b"garbage\n")
    with pytest.raises(FormatError, match=r"f001\.png: not a JPEG or PNG image"):
        open_source(folder)
    r = run_cli("stream", f"ws://127.0.0.1:{free_port()}/api/sites/demo/stream", str(folder), "--token", TOKEN)
    one_line_error(r, "f001.png")
    # a good PNG is decoded when offered (its header is checked when opened) and sent as JPEG
    (folder / "f001.png").unlink()
    frames, _ = open_source(folder)
    assert [f.load()[:3] for f in frames] == [b"\xff\xd8\xff"] * 2


def test_a_png_cut_short_is_named_when_it_is_offered(tmp_path):
    folder = frame_folder(tmp_path / "frames", 3, ".png")
    data = (folder / "f001.png").read_bytes()
    (folder / "f001.png").write_bytes(data[: len(data) // 3])     # the header is whole
    frames, _ = open_source(folder)
    assert frames[0].load()[:3] == b"\xff\xd8\xff"
    with pytest.raises(FormatError, match=r"f001\.png: not an image"):
        frames[1].load()


def test_a_frame_folder_is_in_the_order_of_its_frame_numbers(tmp_path):
    """ffmpeg's ``%d.jpg`` and many exports do not pad their numbers: 10.jpg comes after 3.jpg, so
    each frame keeps its own time and telemetry (text order put 10.jpg second)."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in (1, 2, 3, 10, 11):
        ok, buf = cv2.imencode(".jpg", np.full((8, 8, 3), i, np.uint8))
        (folder / f"{i}.jpg").write_bytes(buf.tobytes())
    frames, _ = open_source(folder, fps=10.0)
    assert [f.name for f in frames] == ["1.jpg", "2.jpg", "3.jpg", "10.jpg", "11.jpg"]
    assert frames[3].t_s == pytest.approx(0.3)


def _video(path: Path, n: int, fps: float = 10.0) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (64, 48))
    assert vw.isOpened()
    for i in range(n):
        vw.write(np.full((48, 64, 3), i * 6, np.uint8))
    vw.release()
    return path


def test_a_video_is_decoded_frame_by_frame_when_offered_not_held(tmp_path, monkeypatch):
    """Opening a video reads its length, not its frames: a long flight is never held in memory as
    JPEGs (it was: a 20-minute 1080p flight needed gigabytes before the first frame went out)."""
    import sitelens.stream_client as sc

    path = _video(tmp_path / "v.mp4", 37)
    cap = cv2.VideoCapture(str(path))
    want = []
    while (got := cap.read())[0]:
        want.append(cv2.imencode(".jpg", got[1], [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    encoded = []
    real = sc._jpeg
    monkeypatch.setattr(sc, "_jpeg", lambda img, quality=90: encoded.append(1) or real(img, quality))
    frames, _ = open_source(path)
    assert len(frames) == len(want) == 37 and not encoded
    # in a replay's order (frames skipped are only grabbed), and out of it (the video reopened)
    for i in (0, 3, 4, 20, 36, 2):
        assert frames[i].load() == want[i], i
    assert len(encoded) == 6
    assert len(open_source(path, max_frames=5)[0]) == 5 and len(open_source(path, max_frames=99)[0]) == 37


@pytest.mark.parametrize("text, says", [
    ("{nope", "not valid JSON"),
    ('{"fps": 10}', "'frames': expected a non-empty list"),
    ('{"frames": "frames/f000.jpg"}', "'frames': expected a non-empty list"),
    ('{"frames": ["frames/f000.jpg"], "fps": "fast"}', "'fps': must be a positive number"),
    ("[1, 2]", "expected a JSON object"),
])
def test_a_broken_scene_json_is_one_line_naming_it(tmp_path, text, says):
    scene = scene_folder(tmp_path / "scene")
    (scene / "scene.json").write_text(text)
    with pytest.raises(FormatError, match="scene.json"):
        open_source(scene)
    r = run_cli("stream", f"ws://127.0.0.1:{free_port()}/api/sites/demo/stream", str(scene), "--token", TOKEN)
    one_line_error(r, "scene.json", says)


@pytest.mark.parametrize("url, says", [
    ("ws://127.0.0.1:99999/x", "Port out of range"),
    ("ws://[::1/x", "Invalid IPv6 URL"),
    ("ws://", "hostname isn't provided"),
    ("ws://127.0.0.1:0/x", "port 0"),
])
def test_a_bad_url_is_one_line_without_the_token(tmp_path, url, says):
    folder = frame_folder(tmp_path / "frames", 2)
    r = run_cli("stream", url, str(folder), "--token", TOKEN)
    one_line_error(r, "URL", says)


def test_a_server_that_is_not_a_websocket_endpoint_is_one_line(tmp_path):
    folder = frame_folder(tmp_path / "frames", 2)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]

    def garbage():       # answers any request with garbage (as would a non-HTTP service)
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            with c:
                c.recv(65536)
                c.sendall(b"garbage\r\n\r\n")

    threading.Thread(target=garbage, daemon=True).start()
    try:
        r = run_cli("stream", f"ws://127.0.0.1:{port}/api/sites/demo/stream", str(folder), "--token", TOKEN)
    finally:
        srv.close()
    one_line_error(r, f"ws://127.0.0.1:{port}/api/sites/demo/stream", "not a WebSocket stream endpoint")


def test_a_server_message_that_is_not_json_is_a_format_error(tmp_path):
    frames, _ = open_source(frame_folder(tmp_path / "frames", 3), fps=20.0)
    with ScriptedServer(text="hello") as url:
        with pytest.raises(FormatError, match="not a JSON object"):
            _replay(url, frames)


# 5. Ctrl-C ------------------------------------------------------------------------------------

def test_ctrl_c_ends_both_tasks_and_prints_the_partial_summary(tmp_path):
    folder = frame_folder(tmp_path / "frames", 100)
    server = ScriptedServer()
    with server as url:
        p = subprocess.Popen([sys.executable, "-m", "sitelens", "stream", url, str(folder), "--fps", "20",
                              "--token", TOKEN], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.monotonic() + 30        # well into the 5 s replay: 10 frames answered
            while len(server.frames) < 10 and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
    assert p.returncode == 130, err
    assert "never retrieved" not in err and "Traceback" not in err and TOKEN not in err, err
    assert "the replay stopped early (interrupted); so far:" in err and "frames offered" in err, err
    assert err.rstrip().endswith("sitelens: interrupted"), err


# 6. --max-frames ------------------------------------------------------------------------------

@pytest.mark.parametrize("n", ["0", "-35"])
def test_max_frames_must_be_at_least_1(tmp_path, n):
    folder = frame_folder(tmp_path / "frames", 40)
    r = run_cli("stream", f"ws://127.0.0.1:{free_port()}/api/sites/demo/stream", str(folder),
                f"--max-frames={n}", "--token", TOKEN)
    one_line_error(r, "--max-frames", "at least 1")
    with pytest.raises(InputError, match="--max-frames"):
        open_source(folder, max_frames=int(n))


# 7. frame times from the source's own rate; --fps paces the offering --------------------------

def test_fps_paces_a_scene_but_its_times_and_telemetry_stay_the_scenes(tmp_path):
    scene = scene_folder(tmp_path / "scene", fps=10.0)
    for fps in (None, 5.0, 20.0):
        frames, rate = open_source(scene, fps=fps)
        assert rate == (fps or 10.0)
        assert frames[10].t_s == pytest.approx(1.0)
        assert frames[10].telemetry.t_s == pytest.approx(1.0)
        assert frames[10].telemetry.lat == pytest.approx(47 + 1e-6)


def test_fps_paces_a_video_but_its_times_stay_the_videos(tmp_path):
    path = tmp_path / "v.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    assert vw.isOpened()
    for i in range(12):
        vw.write(np.full((48, 64, 3), i * 20, np.uint8))
    vw.release()
    frames, rate = open_source(path, fps=5.0)
    assert rate == 5.0 and frames[10].t_s == pytest.approx(1.0)


def test_a_frame_folder_has_no_rate_of_its_own_fps_is_both(tmp_path):
    frames, rate = open_source(frame_folder(tmp_path / "frames", 12), fps=5.0)
    assert rate == 5.0 and frames[10].t_s == pytest.approx(2.0)
    frames, rate = open_source(tmp_path / "frames")
    assert rate == 30.0 and frames[3].t_s == pytest.approx(0.1)


def test_fps_help_says_what_it_sets():
    r = run_cli("stream", "--help")
    text = " ".join(r.stdout.split())
    assert "Frame times, and so telemetry matching, always come from the source's own rate" in text, r.stdout


def test_a_video_whose_header_says_a_wrong_length_is_counted_and_ends_where_it_ends(tmp_path, monkeypatch):
    """The frame count of a video's header (a Matroska file's is duration × fps) is checked by a
    seek; where it is wrong the frames are counted, and a reader asked past the real end says
    where the source ends (the replay stops there) instead of failing the replay."""
    import types

    import sitelens.stream_client as sc

    path = _video(tmp_path / "v.mp4", 37)
    for said in (50, 0, 36):
        class Capture:
            def __init__(self, *a):
                self._c = cv2.VideoCapture(*a)

            def get(self, prop):
                return float(said) if prop == cv2.CAP_PROP_FRAME_COUNT else self._c.get(prop)

            def __getattr__(self, name):
                return getattr(self._c, name)
        shim = types.SimpleNamespace(**{k: getattr(cv2, k) for k in dir(cv2) if not k.startswith("__")})
        shim.VideoCapture = Capture
        monkeypatch.setattr(sc, "cv2", shim)
        assert len(open_source(path)[0]) == 37, said
    monkeypatch.undo()
    reader = sc._VideoReader(path)
    with pytest.raises(sc.SourceEnded) as e:
        reader.jpeg(40)
    assert e.value.index == 37 and "ends after 37 frames" in str(e.value)
    assert reader.jpeg(36)[:3] == b"\xff\xd8\xff"        # reopened for an earlier frame
