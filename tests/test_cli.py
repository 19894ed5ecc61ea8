"""Every set-up verb end to end through ``sitelens.cli.main``; bad input → one line, exit 2."""
import json
import os
import signal

import cv2
import numpy as np
import pytest

from testutil import write_pairs
from sitelens.cli import main
from sitelens.site import Site

PX = np.array([[40, 30], [600, 50], [610, 450], [30, 440], [320, 240]], float)


@pytest.fixture
def drawing_png(tmp_path, blank_drawing):
    p = tmp_path / "elev.png"
    cv2.imwrite(str(p), blank_drawing)
    return p


def one_error_line(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sitelens: error:"), err
    for n in needles:
        assert n in err[0], err[0]


def test_site_init_reference_markers(tmp_path, drawing_png, textured_photo, capsys):
    site = tmp_path / "site"
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"width": 1280, "height": 720, "fx": 900.0, "fy": 900.0, "cx": 639.5, "cy": 359.5}))
    assert main(["site", "init", str(site), "--drawing", str(drawing_png), "--px-per-m", "50",
                 "--geo", "55.7,13.19,60", "--azimuth", "67", "--camera", str(cam)]) == 0
    cfg = Site.open(site).config
    assert cfg.geo.lat == 55.7 and cfg.width_px == 1000
    assert Site.open(site).intrinsics().fx == 900.0
    pairs = write_pairs(tmp_path / "pairs.json", PX)
    capsys.readouterr()
    assert main(["reference", "add", str(site), str(textured_photo), "--pairs", str(pairs), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["id"] == "ref" and len(out["residuals_cm"]) == 5 and out["residual_max_cm"] < 0.01
    mp = tmp_path / "markers.json"
    mp.write_text(json.dumps({"dictionary": "DICT_4X4_50", "markers": [
        {"id": 1, "corners_drawing_m": [[1, 2], [1.4, 2], [1.4, 1.6], [1, 1.6]]}]}))
    assert main(["markers", "add", str(site), str(mp)]) == 0


def test_missing_site_is_one_line_exit_2(tmp_path, textured_photo, capsys):
    assert main(["reference", "add", str(tmp_path / "nosite"), str(textured_photo), "--pairs", "x.json"]) == 2
    one_error_line(capsys, "nosite", "does not exist")


def test_bad_geo_is_refused(tmp_path, drawing_png, capsys):
    assert main(["site", "init", str(tmp_path / "s"), "--drawing", str(drawing_png), "--px-per-m", "50",
                 "--geo", "95,13,60", "--azimuth", "10"]) == 2
    one_error_line(capsys, "--geo")
    assert not (tmp_path / "s").exists()


def test_unreadable_drawing(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG garbage")
    assert main(["site", "init", str(tmp_path / "s"), "--drawing", str(bad), "--px-per-m", "50"]) == 2
    one_error_line(capsys, "bad.png")
    assert not (tmp_path / "s").exists()


def test_too_few_pairs_exit_2(tmp_path, drawing_png, textured_photo, capsys):
    site = tmp_path / "site"
    assert main(["site", "init", str(site), "--drawing", str(drawing_png), "--px-per-m", "50"]) == 0
    capsys.readouterr()
    pairs = write_pairs(tmp_path / "pairs.json", PX[:3])
    assert main(["reference", "add", str(site), str(textured_photo), "--pairs", str(pairs)]) == 2
    one_error_line(capsys, "pairs.json", "at least 4")


def test_bad_camera_file_is_refused_before_anything_is_written(tmp_path, drawing_png, capsys):
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"width": 1280, "height": 720, "fx": 900.0}))
    assert main(["site", "init", str(tmp_path / "s"), "--drawing", str(drawing_png), "--px-per-m", "50",
                 "--camera", str(cam)]) == 2
    one_error_line(capsys, "camera.json")
    assert not (tmp_path / "s").exists()


def test_sigterm_raises_terminated_within_and_puts_the_handler_back():
    """Within ``sigterm_raises`` SIGTERM is an exception (the run's temp folder then goes as on
    Ctrl-C), whatever pycolmap's glog installed when it loaded; after it, the handler before."""
    import os
    import signal
    import time

    from sitelens.cli import sigterm_raises
    from sitelens.errors import Terminated

    def before(signum, frame):
        raise AssertionError("the handler from before ran inside the block")
    old = signal.signal(signal.SIGTERM, before)
    try:
        with pytest.raises(Terminated):
            with sigterm_raises():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(2)                     # the handler raises at once, within this
        assert signal.getsignal(signal.SIGTERM) is before
    finally:
        signal.signal(signal.SIGTERM, old)


@pytest.mark.parametrize("signal_name, code, said", [("KeyboardInterrupt", 130, "interrupted"),
                                                      ("Terminated", 143, "terminated")])
@pytest.mark.parametrize("wrapped_as", ["ImportError", "RuntimeError"])
def test_ctrl_c_or_sigterm_while_a_module_loads_ends_the_run_not_a_traceback(monkeypatch, capsys, signal_name,
                                                                             code, said, wrapped_as):
    """Ctrl-C in the first half second, while open3d loads, came out as ImportError
    ("initialization failed") and a traceback, exit 1; so does a SIGTERM there, now that the heavy
    imports load inside ``sigterm_raises`` (so that glog's handler, which dumps a stack, is
    replaced at once). A SIGTERM while a class is built at import (narwhals, loaded by plotly)
    came out as Python 3.11's RuntimeError "Error calling __set_name__" and a traceback, exit 1
    (CI, stop 17)."""
    import argparse

    import sitelens.cli as cli
    from sitelens.errors import Terminated
    raised = {"KeyboardInterrupt": KeyboardInterrupt, "Terminated": Terminated}[signal_name]

    class Descriptor:
        def __set_name__(self, owner, name):
            raise raised

    def loading(args):
        if wrapped_as == "RuntimeError":
            class Frame:                      # Python wraps what __set_name__ raises
                implementation = Descriptor()
        try:
            raise raised
        except raised:
            raise ImportError("initialization failed")
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=loading, verbose=0)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main([]) == code
    assert capsys.readouterr().err.strip() == f"sitelens: {said}"


def test_an_error_that_is_no_stop_still_raises(monkeypatch):
    """Only an exception raised from Ctrl-C or SIGTERM is taken as a stop; any other still shows."""
    import argparse

    import sitelens.cli as cli

    def failing(args):
        try:
            raise ValueError("inner")
        except ValueError:
            raise RuntimeError("outer")
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=failing, verbose=0)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    with pytest.raises(RuntimeError, match="outer"):
        cli.main([])


def test_a_sigterm_soon_after_start_ends_without_a_stack_dump(tmp_path):
    """SIGTERM within the first second (while pycolmap, cv2 and open3d load) printed glog's
    35-line "*** SIGTERM (@…) received by PID …; stack trace" dump: the handler was installed
    after those imports; and still, on a slower machine, at 0.3 s: between glog putting its
    handler in place during pycolmap's import and ours replacing it (SIGTERM is now held back
    over that import). Stopped while open3d loaded, the process said "terminated" and then
    exited 1 on about a third of tries from 1.1 s (``cli.run`` now ends it at once)."""
    import subprocess
    import sys
    import time
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    for delay in (0.15, 0.2, 0.25, 0.3, 0.35, 0.45, 0.6, 0.8, 1.1, 1.2, 1.3):
        p = subprocess.Popen([sys.executable, "-m", "sitelens", "add-photos", str(tmp_path / "none"),
                              str(tmp_path / "x.jpg")], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env)
        time.sleep(delay)
        p.send_signal(signal.SIGTERM)
        err = p.communicate(timeout=60)[1].decode(errors="replace")
        assert "*** SIGTERM" not in err and "stack trace" not in err and "Traceback" not in err, (delay, err[-800:])
        # terminated (143), killed outside the handler (-15), or done before the signal came (2,
        # the model is missing); not 1: the teardown of a half-loaded open3d after "terminated"
        assert p.returncode in (143, -signal.SIGTERM, 2), (delay, p.returncode, err[-300:])


@pytest.mark.parametrize("verb", [["synth", "photos"], ["synth", "scan"], ["synth", "facade"]])
def test_a_negative_seed_is_an_argument_error_not_a_traceback(verb, tmp_path, capsys):
    """numpy's generators refuse a negative seed with a ValueError traceback."""
    with pytest.raises(SystemExit) as e:
        main([*verb, str(tmp_path / "out"), "--seed", "-1"])
    assert e.value.code == 2 and "--seed: expected a whole number of 0 or more, got '-1'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("signal_name, code", [("KeyboardInterrupt", 130), ("Terminated", 143)])
def test_a_stop_raised_where_python_cannot_raise_is_not_lost(monkeypatch, capsys, signal_name, code):
    """A SIGTERM 0.3 s after start came out in a weakref callback of the import machinery: Python
    printed "Exception ignored in: … Terminated", and the run went on to its end (exit 2). The
    signal is now raised again, and ends the run where Python next can raise."""
    import argparse
    import gc
    import time
    import weakref

    import sitelens.cli as cli
    from sitelens.errors import Terminated
    raised = {"KeyboardInterrupt": KeyboardInterrupt, "Terminated": Terminated}[signal_name]

    class Thing:
        pass

    def callback(ref):
        raise raised

    def running(args):
        with cli.sigterm_raises():
            thing = Thing()
            ref = weakref.ref(thing, callback)      # noqa: F841 (held, so that the callback runs)
            del thing
            gc.collect()
            for _ in range(50):                     # the stop lands within 10 ms; 5 s for a loaded machine
                time.sleep(0.1)
        return 0
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=running, verbose=0)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    # a new process has Python's own SIGINT handler, which interrupt_main needs (with SIG_DFL or
    # SIG_IGN it does nothing); a test run's earlier tests may have left another in place
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        got = cli.main([])
    finally:
        signal.signal(signal.SIGINT, before)
    assert got == code, f"SIGINT handler before the test: {before!r}"
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"sitelens: {'interrupted' if code == 130 else 'terminated'}"], err


def test_a_stop_lost_as_the_command_ends_does_not_land_in_its_caller(monkeypatch, capsys):
    """A stop lost in a callback in a command's last moments was raised again 10 ms later in
    whatever called ``main`` (a KeyboardInterrupt in the caller: a traceback at ``sys.exit``, or
    the end of a test session). What is still to come is cancelled as the command ends."""
    import argparse
    import gc
    import time
    import weakref

    import sitelens.cli as cli

    class Thing:
        pass

    def callback(ref):
        raise KeyboardInterrupt

    def ending(args):
        thing = Thing()
        ref = weakref.ref(thing, callback)      # noqa: F841
        del thing
        gc.collect()
        return 0                                # at once: before the stop is raised again
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=ending, verbose=0)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main([]) == 0
    time.sleep(20 * cli.REDELIVER_S)            # nothing lands here
    assert capsys.readouterr().err == ""


def test_a_stop_whose_clean_up_fails_says_both(monkeypatch, capsys):
    """A stop whose clean-up then failed (a folder that could not be put back) was shown only as
    "terminated": the error that says what was left is printed too."""
    import argparse
    import errno

    import sitelens.cli as cli
    from sitelens.errors import Terminated

    def stopped(args):
        try:
            raise Terminated()
        except Terminated:
            raise OSError(errno.EACCES, "Permission denied", "/data/.model.old-1")
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=stopped, verbose=0)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main([]) == 143
    assert capsys.readouterr().err.splitlines() == ["sitelens: error: /data/.model.old-1: Permission denied",
                                                    "sitelens: terminated"]


def test_serve_names_the_option_it_cannot_take(tmp_path, capsys):
    """--keyframe-interval 0 was refused as "settings.keyframe_interval", a name no option has."""
    assert main(["serve", str(tmp_path), "--keyframe-interval", "0"]) == 2
    assert "--keyframe-interval: must be at least 1, got 0" in capsys.readouterr().err
