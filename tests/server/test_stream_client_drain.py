"""The replay client accounts for every offered frame: sent, or dropped as stale; none lost.

A scripted WebSocket server (no sitelens server) answers each frame with a token first and the
result later, while the client's last frame is slow to read: an answer then arrives while the
client has taken the last frame but not yet sent it. Before the fix the client then took the
stream for finished at the previous result and abandoned that frame (seen as a flaky
``frames_sent + dropped_client == offered`` in the live-server test).
"""
from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest

from sitelens.errors import FormatError
from sitelens.server.settings import Settings
from sitelens.server.stream import parse_message
from sitelens.stream_client import SourceFrame, replay


def _frame(i: int, load_s: float) -> SourceFrame:
    def load() -> bytes:
        time.sleep(load_s)
        return b"\xff\xd8 not decoded by this server \xff\xd9"     # the server's parser checks the header only
    return SourceFrame(index=i, name=f"f{i}.jpg", t_s=i / 100, load=load)


async def _scripted_server(answer_delay_s: float, token_first: bool):
    from websockets.asyncio.server import serve

    settings = Settings(site_dirs=(Path("no-site"),))   # the parser reads only its size limits

    async def handler(ws):
        await ws.send(json.dumps({"type": "token", "count": 1}))
        async for raw in ws:
            frame = parse_message(raw, settings, time.monotonic()).index
            result = json.dumps({"type": "result", "frame": frame, "latency_ms": 1.0,
                                 "registration": {"ok": True, "method": "scripted"}})
            token = json.dumps({"type": "token", "count": 1})
            if token_first:
                await ws.send(token)
                await asyncio.sleep(answer_delay_s)
                await ws.send(result)
            else:
                await asyncio.sleep(answer_delay_s)
                await ws.send(result)
                await ws.send(token)

    return await serve(handler, "127.0.0.1", 0)


def _run(frames: list[SourceFrame], token_first: bool, *, fps: float = 100.0, answer_delay_s: float = 0.05,
         drain_timeout_s: float = 10.0):
    async def main():
        server = await _scripted_server(answer_delay_s, token_first)
        port = server.sockets[0].getsockname()[1]
        try:
            return await replay(f"ws://127.0.0.1:{port}/stream", frames, fps=fps,
                                drain_timeout_s=drain_timeout_s, keep_results=True)
        finally:
            server.close()
            await server.wait_closed()
    return asyncio.run(main())


def test_last_frame_still_being_read_is_sent_and_answered():
    # frame 1 is offered 50 ms in, taken at once (the token came before frame 0's result) and read
    # for 0.5 s; frame 0's result comes at 0.2 s, while frame 1 is still being read
    s, results = _run([_frame(0, 0.0), _frame(1, 0.5)], token_first=True, fps=20.0, answer_delay_s=0.2)
    assert 1 in [r["frame"] for r in results], s
    assert s.frames_sent + s.dropped_client == 2 and s.answered == s.frames_sent, s


def test_every_offered_frame_is_sent_or_dropped():
    # 30 frames offered at 100 fps to a server that answers each in 50 ms: most go stale
    frames = [_frame(i, 0.02 if i % 7 else 0.2) for i in range(30)]
    for token_first in (True, False):
        s, _ = _run(frames, token_first)
        assert s.frames_sent + s.dropped_client == len(frames), s
        assert s.answered == s.frames_sent and s.dropped_client > 0, s


def test_a_frame_never_sent_by_the_drain_deadline_is_counted_dropped():
    # the last frame takes longer to read than the drain allows: it is dropped, not lost
    s, results = _run([_frame(0, 0.0), _frame(1, 1.5)], token_first=True, fps=20.0, answer_delay_s=0.2,
                      drain_timeout_s=0.3)
    assert s.frames_sent + s.dropped_client == 2 and s.dropped_client >= 1, s
    assert 1 not in [r["frame"] for r in results], s


def test_a_frame_that_cannot_be_read_fails_the_replay_at_once():
    # a FormatError naming the frame (an OSError escaping replay was reported as "cannot connect")
    def broken() -> bytes:
        raise OSError("frame file gone")
    frames = [_frame(0, 0.0), SourceFrame(index=1, name="f1.jpg", t_s=0.05, load=broken)]
    t = time.perf_counter()
    with pytest.raises(FormatError, match="frame f1.jpg: cannot be read: frame file gone"):
        _run(frames, token_first=True, fps=20.0, answer_delay_s=0.2)
    assert time.perf_counter() - t < 5.0        # not after the 10 s drain timeout


def test_a_video_shorter_than_it_said_ends_the_replay_there():
    """A video whose header says more frames than it holds (a count from duration × fps): the
    frame past its end failed the whole replay (exit 2) after every frame had been streamed."""
    from sitelens.stream_client import SourceEnded

    def ended(i):
        def load() -> bytes:
            raise SourceEnded(8, "v.mkv: the video ends after 8 frames (its header said more)")
        return load
    frames = [_frame(i, 0.0) for i in range(8)] + [SourceFrame(index=i, name=f"f{i}.jpg", t_s=i / 100, load=ended(i))
                                                    for i in range(8, 12)]
    summary, results = _run(frames, token_first=True, fps=50.0)
    assert summary.frames_in_source == 8 and summary.frames_offered == 8, summary
    assert summary.answered == summary.frames_sent == len(results) > 0          # every frame sent was answered
    assert max(r["frame"] for r in results) <= 7 and summary.closed_reason is None
    assert "ends after 8 frames" in summary.source_ended and "of the 12 it said" in summary.source_ended
