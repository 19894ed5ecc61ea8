"""KLT tracking between keyframes (sitelens.register.track) on a planar synthetic flight with exact truth."""
from __future__ import annotations

import numpy as np
import pytest

from synthetic import DRAWING_M, KnownKeyframes, drawing_error_cm, make_flight
from sitelens.register.track import EveryFrameRegistrar, LiveRegistrar, TrackConf, Tracker, to_gray

W, H = 640, 360


@pytest.fixture(scope="module")
def fl():
    return make_flight(n=30, width=W, height=H, seed=5)


def test_tracker_recovers_frame_from_keyframe_homography(fl):
    t = Tracker(TrackConf(), DRAWING_M)
    n = t.start(to_gray(fl.frames[0]), "f0", fl.H_drawing_from_frame[0], error_cm=0.0)  # exact keyframe
    assert n > 200
    for i in range(1, 10):
        step = t.track(to_gray(fl.frames[i]))
        assert step.ok, step
        reg = t.registration(step, f"f{i}", W, H)
        assert reg.method == "track" and reg.references[0] == "keyframe:f0"
        assert drawing_error_cm(reg.H_drawing_from_frame, fl.H_drawing_from_frame[i], W, H) < 2.0
        assert step.rms_px < 0.5
        # the estimate is honest: a few cm at most, not zero
        assert 0 < reg.error_estimate_cm < 5


def test_unknown_keyframe_error_is_not_reported_as_exact(fl):
    t = Tracker(TrackConf(), DRAWING_M)
    t.start(to_gray(fl.frames[0]), "f0", fl.H_drawing_from_frame[0], error_cm=float("inf"))
    step = t.track(to_gray(fl.frames[1]))
    assert step.ok
    assert t.registration(step, "f1", W, H).error_estimate_cm is None


@pytest.mark.parametrize("background", [False, True])
def test_live_registrar_tracks_with_keyframes_on_the_interval(fl, background):
    base = KnownKeyframes(fl)
    live = LiveRegistrar(base, TrackConf(keyframe_interval=10, background=background), DRAWING_M)
    errs, methods = [], []
    for i, f in enumerate(fl.frames):
        reg = live.register(f, name=f"f{i}")
        assert reg.ok, reg
        methods.append(reg.method)
        errs.append(drawing_error_cm(reg.H_drawing_from_frame, fl.H_drawing_from_frame[i], W, H))
    live.close()
    assert max(errs) < 3.0, errs
    assert base.calls[0] == "f0" and len(base.calls) in (3, 4)   # f0, then every 10 frames
    assert live.stats["keyframes"] == len(base.calls)
    if background:   # interval keyframes run aside: every frame after the first is a tracked one
        assert methods[0] == "features" and set(methods[1:]) == {"track"}
        assert live.stats["background_keyframes"] >= 2
    else:
        assert methods.count("features") == len(base.calls)


def test_lost_track_is_relocalised_on_the_same_frame(fl):
    base = KnownKeyframes(fl)
    live = LiveRegistrar(base, TrackConf(keyframe_interval=100), DRAWING_M)
    for i in range(5):
        assert live.register(fl.frames[i], name=f"f{i}").ok
    # a jump: frame 25 is far away from frame 4, the tracks cannot follow
    reg = live.register(fl.frames[25], name="f25")
    assert reg.ok and reg.method == "features" and base.calls == ["f0", "f25"]
    assert live.stats["relocalisations"] == 1
    assert live.register(fl.frames[26], name="f26").method == "track"


def test_a_blank_frame_is_not_registered_and_says_why(fl):
    base = KnownKeyframes(fl, fail={"f3"})
    live = LiveRegistrar(base, TrackConf(keyframe_interval=100), DRAWING_M)
    for i in range(3):
        live.register(fl.frames[i], name=f"f{i}")
    blank = np.full_like(fl.frames[0], 128)
    reg = live.register(blank, name="f3")
    assert not reg.ok and "tracking lost" in reg.reason
    # the next good frame is localised again
    reg = live.register(fl.frames[4], name="f4")
    assert reg.ok and reg.method == "features"


def test_failed_background_keyframe_keeps_tracking(fl):
    base = KnownKeyframes(fl, fail={"f6"})
    live = LiveRegistrar(base, TrackConf(keyframe_interval=6), DRAWING_M)
    regs = [live.register(fl.frames[i], name=f"f{i}") for i in range(14)]
    live.close()
    assert all(r.ok for r in regs)
    assert live.stats["keyframe_failures"] >= 1 and "f6" in base.calls and len(base.calls) >= 3


def test_every_frame_registrar_runs_the_base_on_each_frame(fl):
    base = KnownKeyframes(fl)
    every = EveryFrameRegistrar(base)
    regs = [every.register(fl.frames[i], name=f"f{i}") for i in range(4)]
    assert base.calls == ["f0", "f1", "f2", "f3"] and all(r.method == "features" for r in regs)


def test_a_lost_track_waits_for_the_background_keyframe_before_relocalising(fl):
    """Tracking lost while a background keyframe still ran: the frame was localised by the same
    base registrar at once, from two threads (it serves one at a time)."""
    import threading
    import time

    class Slow(KnownKeyframes):
        def __init__(self, flight):
            super().__init__(flight)
            self.active, self.most = 0, 0
            self.lock = threading.Lock()

        def register(self, image, *, name, telemetry=None):
            with self.lock:
                self.active += 1
                self.most = max(self.most, self.active)
            try:
                time.sleep(0.3 if name != "f0" else 0.0)
                return super().register(image, name=name, telemetry=telemetry)
            finally:
                with self.lock:
                    self.active -= 1

    base = Slow(fl)
    live = LiveRegistrar(base, TrackConf(keyframe_interval=3, background=True), DRAWING_M)
    for i in range(4):                        # f3 starts a background keyframe (0.3 s)
        assert live.register(fl.frames[i], name=f"f{i}").ok
    reg = live.register(fl.frames[25], name="f25")    # a jump: lost at once, relocalised
    live.close()
    assert reg.ok and reg.method == "features" and "f25" in base.calls
    assert base.most == 1, "the base registrar ran in two threads at once"
