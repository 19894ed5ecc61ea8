"""The synth verbs' output folders and options: built beside and swapped in (``sitelens.outdir``),
through a symlink, with the umask's permissions, tidied after a killed run, ended by SIGTERM in
one line; out-of-range options are one-line errors naming the option, with nothing written."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import InputError

SMALL = {"photos": ["--views", "3", "--width", "96", "--height", "64"],
         "facade": ["--frames", "2", "--size", "160x90"],
         "scan": ["--frames", "2", "--size", "48x32"]}


@pytest.mark.parametrize("verb, args, option", [
    ("photos", ["--width", "1000000", "--height", "1000000"], "--width"),
    ("photos", ["--height", "9000"], "--height"),
    ("photos", ["--gps-sigma-m", "1e9"], "--gps-sigma-m"),
    ("photos", ["--gps-sigma-m", "1e308"], "--gps-sigma-m"),
    ("photos", ["--gps-sigma-m", "inf"], "--gps-sigma-m"),
    ("photos", ["--views", "2000000000"], "--views"),
    ("facade", ["--frames", "2000000000"], "--frames"),
    ("facade", ["--size", "64x64"], "--size"),
    ("facade", ["--size", "128x72"], "--size"),
    ("facade", ["--size", "1280x300"], "--size"),
    ("facade", ["--size", "99999x99999"], "--size"),
    ("facade", ["--duration", "1e300"], "--duration"),
    ("scan", ["--size", "99999x99999"], "--size"),
    ("scan", ["--frames", "2000000000"], "--frames"),
    ("scan", ["--site", "99999x99999"], "--site"),
])
def test_an_option_out_of_range_is_one_line_naming_it(verb, args, option, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["synth", verb, str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"sitelens: error: {option}") and "\n" not in err, err
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_a_gps_sigma_of_100_m_is_written(tmp_path):
    from sitelens.synth.photos import write_photo_site

    s = write_photo_site(tmp_path / "p", n_views=3, width=96, height=64, gps_sigma_m=100.0)
    assert len(list(Path(s["images"]).glob("*.jpg"))) == 3


def test_facade_frames_too_small_for_the_references_are_an_input_error(tmp_path, monkeypatch):
    """Should the size check let a size through whose reference photos see too few pair points,
    that is the user's --size, not a RuntimeError; and nothing is left."""
    from sitelens.synth import facade

    monkeypatch.setattr(facade, "check_args", lambda *a: None, raising=False)
    with pytest.raises(InputError, match=r"^--size: 128x72 frames are too small"):
        facade.synth_facade(tmp_path / "f", frames=2, size=(128, 72), progress=False)
    assert not list(tmp_path.iterdir())


def test_facade_seeds_past_32_bits_are_other_scenes(tmp_path):
    """--seed 4294967296 wrote seed 0's scene (the seed was masked to 32 bits); seeds below
    2**32 keep the streams they had (the scenes of tests and benchmarks)."""
    from sitelens.synth.facade import _rng, synth_facade

    for s in (0, 1, 5, 2**32 - 1):
        for stream in (1, 6):
            assert (_rng(s, stream).integers(0, 2**63, 4) == np.random.default_rng([s, stream]).integers(0, 2**63, 4)).all()
    a = synth_facade(tmp_path / "a", seed=0, frames=2, size=(160, 90), progress=False)
    b = synth_facade(tmp_path / "b", seed=2**32, frames=2, size=(160, 90), progress=False)
    assert a.frames[0].read_bytes() != b.frames[0].read_bytes()
    assert (tmp_path / "a" / "truth.json").read_text() != (tmp_path / "b" / "truth.json").read_text()


@pytest.mark.parametrize("verb", ["photos", "facade", "scan"])
def test_written_through_a_symlink_with_the_umasks_permissions(verb, tmp_path, capsys):
    """A symlinked output folder failed after all the work ("Cannot call rmtree on a symbolic
    link", or rmdir on the link); the folder came out 0700 whatever the umask."""
    target = tmp_path / "target"
    if verb == "photos":            # a site written before: the command's own, replaced
        assert main(["synth", verb, str(target), *SMALL[verb]]) == 0
    else:                           # an empty folder
        target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target)
    mask = os.umask(0o022)
    try:
        assert main(["synth", verb, str(link), *SMALL[verb]]) == 0, capsys.readouterr().err
    finally:
        os.umask(mask)
    assert link.is_symlink() and link.resolve() == target.resolve()
    assert (target / ("scene.json" if verb == "facade" else "truth.json")).is_file()
    assert (target.stat().st_mode & 0o777) == 0o755
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "target"]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("verb", ["photos", "facade", "scan"])
def test_a_killed_runs_temp_folder_is_tidied_by_the_next(verb, tmp_path):
    left = tmp_path / f".out.tmp-{_dead_pid()}-abcd1234"
    (left / "images").mkdir(parents=True)
    (left / "images" / "half.jpg").write_bytes(b"half")
    assert main(["synth", verb, str(tmp_path / "out"), *SMALL[verb]]) == 0
    assert not left.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize("verb, args, ready", [
    ("photos", ["--views", "300", "--width", "320", "--height", "240"], ".out*/images/view_001.jpg"),
    ("facade", ["--frames", "300", "--size", "320x180"], ".out*/frames/frame_0001.jpg"),
    ("scan", ["--frames", "3000", "--size", "424x240"], ".out*/depth/*.png"),
])
def test_sigterm_mid_render_ends_in_one_line_and_leaves_nothing(verb, args, ready, tmp_path):
    """SIGTERM while the photos render: glog's stack dump and the temp folder left, before."""
    p = subprocess.Popen([sys.executable, "-m", "sitelens", "synth", verb, str(tmp_path / "out"), *args],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    t0 = time.time()
    while not list(tmp_path.glob(ready)) and time.time() - t0 < 120 and p.poll() is None:
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it was signalled"
    p.send_signal(signal.SIGTERM)
    err = p.communicate(timeout=60)[1].decode(errors="replace")
    assert p.returncode == 143 and err.strip().splitlines()[-1] == "sitelens: terminated", (p.returncode, err[-800:])
    assert "Traceback" not in err and "SIGTERM" not in err, err[-800:]
    assert not list(tmp_path.iterdir())
