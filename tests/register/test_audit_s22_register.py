"""Defects of the registration commands found by the review of stop 24: points far off the
drawing stored, names that could not be stored found after the work, a half-built scene site
taken by the next run, damaged scene files as tracebacks, a frame-numbered telemetry CSV that
could not be timed, runs on a site that cannot register, joined SRT logs, and outputs replaced
before a later one failed."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import FormatError, InputError
from sitelens.register.site_setup import add_markers, add_reference
from sitelens.site import Site

PAIRS = [{"px": [10, 10], "drawing_m": [2.0, 8.0]}, {"px": [600, 10], "drawing_m": [7.0, 8.0]},
         {"px": [600, 400], "drawing_m": [7.0, 4.0]}, {"px": [10, 400], "drawing_m": [2.0, 4.0]},
         {"px": [300, 200], "drawing_m": [4.5, 6.0]}]
CAMERA = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}


def _one_line(capsys, *parts):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sitelens: error: "), err
    for p in parts:
        assert p in err[0], err[0]
    return err[0]


def _markers(path: Path, dx: float = 0.0) -> Path:
    path.write_text(json.dumps({"dictionary": "DICT_4X4_50", "markers": [
        {"id": 1, "corners_drawing_m": [[1 + dx, 2], [1.4 + dx, 2], [1.4 + dx, 1.6], [1 + dx, 1.6]]}]}))
    return path


def test_pairs_and_markers_far_off_the_drawing_are_refused(tmp_path, blank_drawing, textured_photo, capsys):
    """Pairs shifted 500 m off a 20 × 10 m drawing were stored, and frames then registered "ok"
    500 m away with a 2 cm error estimate."""
    site = Site.init(tmp_path / "s", blank_drawing, 50.0)
    far = tmp_path / "far.json"
    far.write_text(json.dumps([{**p, "drawing_m": [p["drawing_m"][0] + 500, p["drawing_m"][1] + 300]} for p in PAIRS]))
    with pytest.raises(InputError, match=r"far\.json: pair 0: drawing_m: \(502, 308\) m lies far off the 20 x 10 m"):
        add_reference(site, textured_photo, far, extract=False)
    with pytest.raises(InputError, match=r"m\.json: marker 1: corner 0: \(101, 2\) m lies far off"):
        add_markers(site, _markers(tmp_path / "m.json", dx=100))
    with site.store.session() as s:
        from sitelens.store import MarkerRow, ReferenceRow

        assert s.query(ReferenceRow).count() == 0 and s.query(MarkerRow).count() == 0
    # within one drawing's size of it (a marker on the next wall) is taken
    assert add_markers(site, _markers(tmp_path / "near.json", dx=25)) == 1
    near = tmp_path / "near_pairs.json"
    near.write_text(json.dumps(PAIRS))
    assert add_reference(site, textured_photo, near, extract=False).id == "ref"


@pytest.fixture
def marker_site(tmp_path, blank_drawing):
    site = Site.init(tmp_path / "s", blank_drawing, 50.0)
    add_markers(site, _markers(tmp_path / "m.json"))
    site.close()
    frame = tmp_path / "f0.jpg"
    cv2.imwrite(str(frame), np.full((48, 64, 3), 128, np.uint8))
    return tmp_path / "s", frame


def test_a_name_that_cannot_be_stored_is_refused_before_any_work(marker_site, capsys):
    """A Latin-1 frame name (from a camera card) registered every frame, wrote --out, then ended
    in a UnicodeEncodeError traceback with no flight stored; control characters went into the store."""
    site, frame = marker_site
    bad = frame.parent / "fr\udce9me.jpg"          # the bytes fr\xe9me.jpg, as Python gives them
    shutil.copy(frame, bad)
    out = frame.parent / "o.jsonl"
    assert main(["register", str(site), str(bad), "--method", "fiducial", "--out", str(out)]) == 2
    _one_line(capsys, "is not valid UTF-8 (rename it)")
    assert not out.exists()
    for flight, says in (("a\x01b", "U+0001"), ("a\udcffb", "not valid UTF-8"), ("  ", "blank"),
                         ("a\uffffb", "U+FFFF is not a character")):
        assert main(["register", str(site), str(frame), "--method", "fiducial", "--flight", flight]) == 2
        _one_line(capsys, "--flight", says)
    with Site.open(site).store.session() as s:
        from sitelens.store import FlightRow

        assert s.query(FlightRow).count() == 0


def test_a_site_that_cannot_register_by_the_method_is_refused(tmp_path, blank_drawing, capsys):
    """Every frame failed ("the site has no reference images"), exit 0, and a flight of failures was stored."""
    Site.init(tmp_path / "e", blank_drawing, 50.0).close()
    frame = tmp_path / "f.jpg"
    cv2.imwrite(str(frame), np.full((48, 64, 3), 128, np.uint8))
    for method, says in (("features", "no reference photos"), ("fiducial", "no marker map"),
                         ("auto", "neither reference photos")):
        assert main(["register", str(tmp_path / "e"), str(frame), "--method", method]) == 2
        _one_line(capsys, f"--method {method}", says)


def test_an_unreadable_store_is_found_before_any_work(marker_site, capsys):
    site, frame = marker_site
    (site / "camera.json").write_text(json.dumps(CAMERA))
    tel = frame.parent / "tel.csv"
    tel.write_text("t_s,lat,lon\n0,55.7,13.19\n1,55.7,13.19\n")
    (site / "store.sqlite").write_bytes(np.random.default_rng(0).bytes(5000))
    out = frame.parent / "g.jsonl"
    assert main(["register", str(site), str(frame), "--method", "gps", "--telemetry", str(tel),
                 "--out", str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "not a store sitelens can read" in cap.err and not out.exists()


def test_a_frame_numbered_telemetry_csv_is_timed_by_fps(marker_site, capsys):
    """`register` read the telemetry without --fps: a CSV with a frame column but no t_s was
    refused, asking for the option the user had given."""
    site, frame = marker_site
    (site / "camera.json").write_text(json.dumps(CAMERA))
    cfg = json.loads((site / "site.json").read_text())     # the gps method needs the facade's georeference
    cfg["geo"] = {"lat": 55.7, "lon": 13.19, "alt": 20.0, "azimuth_deg": 0.0}
    (site / "site.json").write_text(json.dumps(cfg))
    tel = frame.parent / "frames.csv"
    tel.write_text("frame,lat,lon,rel_alt_m,gimbal_pitch_deg,gimbal_yaw_deg\n0,55.7,13.19,20,-90,0\n"
                   "1,55.7,13.19,20,-90,0\n")
    assert main(["register", str(site), str(frame), "--method", "gps", "--telemetry", str(tel), "--fps", "1",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res[0]["method"] == "gps" and "t_s" not in res[0].get("reason", "")


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs Linux's /sys (a folder nobody may write in)")
def test_a_failed_footprints_picture_replaces_nothing(marker_site, capsys):
    """--out was replaced, then the picture failed, with a message naming a temp file and an
    OpenCV log line; the flight was not stored."""
    site, frame = marker_site
    out = frame.parent / "o.jsonl"
    out.write_text("the last run's\n")
    rc = main(["register", str(site), str(frame), "--method", "fiducial", "--out", str(out),
               "--footprints", "/sys/sitelens-footprints.png"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("sitelens: error: /sys/sitelens-footprints.png: the footprints picture "
                                          "cannot be written"), err
    assert ".tmp" not in err[-1] and not any("WARN" in e for e in err)
    assert out.read_text() == "the last run's\n" and not list(frame.parent.glob("*.tmp*"))
    with Site.open(site).store.session() as s:
        from sitelens.store import FlightRow

        assert s.query(FlightRow).count() == 0


def test_joined_srt_logs_are_refused(tmp_path):
    """Two flights' logs in one file were sorted together: frames got either flight's position."""
    from sitelens.io.telemetry import read_telemetry

    cue = ("{n}\n00:00:0{a},000 --> 00:00:0{b},000\n<font size=\"28\">FrameCnt: {n}, DiffTime: 1000ms\n"
           "[iso: 100] [latitude: {lat}] [longitude: 13.19] [rel_alt: 20.0 abs_alt: 80.0]</font>\n\n")
    one = "".join(cue.format(n=i + 1, a=i, b=i + 1, lat=55.7) for i in range(3))
    two = "".join(cue.format(n=i + 1, a=i, b=i + 1, lat=55.8) for i in range(3))
    ok = tmp_path / "one.srt"
    ok.write_text(one)
    assert len(read_telemetry(ok)) == 3
    joined = tmp_path / "joined.srt"
    joined.write_text(one + two)
    with pytest.raises(FormatError, match=r"joined\.srt: block 4 \(line 17\): its cue starts at 0\.000 s, before"):
        read_telemetry(joined)


def test_a_scene_site_stopped_half_way_leaves_nothing_behind(small_scene, tmp_path, monkeypatch):
    """The scene's site was built in place: stopped after two references (SIGTERM), the next
    `eval register` took the half-built site (9/12 frames, p50 3.9 cm) or failed on its missing
    marker map with an AttributeError."""
    import sitelens.register.site_setup as setup
    from sitelens.register.scene import site_from_scene

    seen = []

    def stopped(*a, **k):      # half-way: killed here, nothing may stand at the site's place yet
        seen.append((tmp_path / "site").exists())
        raise KeyboardInterrupt
    monkeypatch.setattr(setup, "add_markers", stopped)
    with pytest.raises(KeyboardInterrupt):
        site_from_scene(small_scene, tmp_path / "site")
    assert seen == [False] and list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    site = site_from_scene(small_scene, tmp_path / "site", references=False)
    assert site.root == tmp_path / "site" and [p.name for p in tmp_path.iterdir()] == ["site"]
    site.close()


@pytest.mark.parametrize("name, text, says", [
    ("scene.json", "{bad", "scene.json: not valid JSON"),
    ("scene.json", '{"drawing": "drawing.png"}', "scene.json: 'px_per_m': expected a positive number"),
    ("truth.json", '{"frames": [', "truth.json: not valid JSON"),
    ("truth.json", '{"frames": [{"name": 1}]}', "truth.json: frames[0]: expected an object with its 'frame'"),
])
def test_a_damaged_scene_is_one_line(small_scene, tmp_path, capsys, name, text, says):
    scene = tmp_path / "scene"
    shutil.copytree(small_scene, scene, ignore=shutil.ignore_patterns("site"))
    (scene / name).write_text(text)
    assert main(["eval", "register", str(scene), "--method", "gps"]) == 2
    _one_line(capsys, says)


def test_a_reference_too_plain_to_match_is_warned_of(tmp_path, blank_drawing, textured_photo, capsys, caplog):
    site = Site.init(tmp_path / "s", blank_drawing, 50.0)
    pairs = tmp_path / "p.json"
    pairs.write_text(json.dumps(PAIRS))
    grey = tmp_path / "grey.jpg"
    cv2.imwrite(str(grey), np.full((480, 640, 3), 128, np.uint8))
    caplog.set_level("WARNING", logger="sitelens.register.site_setup")
    r = add_reference(site, grey, pairs)
    assert r.keypoints is not None and r.keypoints < 100
    assert "grey.jpg: only" in caplog.text and "rarely, if ever, register" in caplog.text
    caplog.clear()
    good = add_reference(site, textured_photo, pairs)
    assert good.keypoints > 1000 and "only" not in caplog.text
    again = add_reference(site, textured_photo, pairs, ref_id="again", extract=False)
    assert again.id == "again" and "the same photo as reference 'ref'" in caplog.text


def test_a_store_that_fails_leaves_the_last_runs_outputs(marker_site, capsys, monkeypatch):
    """The outputs were renamed into place, then the flight's store write failed: the new files
    stood beside a store without their flight (and a rerun stored it twice)."""
    import sitelens.store as store

    site, frame = marker_site
    out, fp = frame.parent / "o.jsonl", frame.parent / "fp.png"
    out.write_text("the last run's\n")
    fp.write_bytes(b"the last run's picture")

    class Failing(store.FlightRow):
        def __init__(self, **kw):
            raise OSError(28, "No space left on device")
    monkeypatch.setattr(store, "FlightRow", Failing)
    rc = main(["register", str(site), str(frame), "--method", "fiducial", "--out", str(out), "--footprints", str(fp)])
    assert rc != 0 and "No space left on device" in capsys.readouterr().err
    assert out.read_text() == "the last run's\n" and fp.read_bytes() == b"the last run's picture"
    assert sorted(p.name for p in frame.parent.iterdir()) == ["f0.jpg", "fp.png", "m.json", "o.jsonl", "s"]
    monkeypatch.undo()
    assert main(["register", str(site), str(frame), "--method", "fiducial", "--out", str(out),
                 "--footprints", str(fp)]) == 0
    assert out.read_text() != "the last run's\n" and fp.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in frame.parent.iterdir()) == ["f0.jpg", "fp.png", "m.json", "o.jsonl", "s"]


def test_an_output_that_cannot_be_renamed_in_stores_no_flight(marker_site, capsys, monkeypatch):
    """The flight was stored before the outputs were renamed in: a rename that failed (a viewer
    holding the picture open) left a stored flight, a new --out and an old picture."""
    site, frame = marker_site
    out, fp = frame.parent / "o.jsonl", frame.parent / "fp.png"
    out.write_text("the last run's\n")
    fp.write_bytes(b"the last run's picture")
    real = Path.replace

    def replace(self, target):
        if Path(target) == fp and ".tmp" in self.name:
            raise OSError(16, "Device or resource busy", str(target))
        return real(self, target)
    monkeypatch.setattr(Path, "replace", replace)
    rc = main(["register", str(site), str(frame), "--method", "fiducial", "--out", str(out), "--footprints", str(fp)])
    assert rc != 0 and "busy" in capsys.readouterr().err
    assert out.read_text() == "the last run's\n" and fp.read_bytes() == b"the last run's picture"
    monkeypatch.undo()
    with Site.open(site).store.session() as s:
        from sitelens.store import FlightRow

        assert s.query(FlightRow).count() == 0


def test_site_init_says_a_dxfs_offset_origin_only_when_it_has_one(tmp_path, capsys):
    import ezdxf

    for name, x0, says in (("at_zero", 0.0, False), ("away", 1000.0, True)):
        doc = ezdxf.new()
        doc.header["$INSUNITS"] = 6        # metres
        doc.modelspace().add_lwpolyline([(x0, 0), (x0 + 10, 0), (x0 + 10, 5), (x0, 5)], close=True)
        doc.saveas(tmp_path / f"{name}.dxf")
        assert main(["site", "init", str(tmp_path / name), "--drawing", str(tmp_path / f"{name}.dxf"),
                     "--px-per-m", "20"]) == 0
        out = capsys.readouterr().out
        assert ("drawing metres count from" in out) == says, out
        if says:
            assert "the DXF's (1000.000, -0.050) m" in out


def test_a_scene_site_over_a_folder_of_the_users_is_refused_before_the_work(small_scene, tmp_path):
    from sitelens.errors import SiteError
    from sitelens.register.scene import site_from_scene

    (tmp_path / "site").mkdir()
    (tmp_path / "site" / ".DS_Store").write_bytes(b"")
    site_from_scene(small_scene, tmp_path / "site", references=False).close()     # litter: fine
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(SiteError, match="already exists and is not empty"):
        site_from_scene(small_scene, mine, references=False)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_small_messages_say_what_is_wrong(marker_site, tmp_path, blank_drawing, capsys):
    site, frame = marker_site
    assert main(["register", str(site), str(frame.parent), "--method", "fiducial"]) == 2     # a folder
    _one_line(capsys, "a folder, not a frame file")
    drawing = tmp_path / "d.png"
    cv2.imwrite(str(drawing), np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8))
    assert main(["site", "init", str(tmp_path / "site#2"), "--drawing", str(drawing), "--px-per-m", "50"]) == 2
    err = _one_line(capsys, "the folder's name 'site#2' is the site's name", "give another with --name")
    assert not err.startswith("sitelens: error: --name")


def test_the_footprints_picture_has_a_key(tmp_path, blank_drawing):
    from sitelens.register.footprints import METHOD_COLOURS, draw_footprints
    from sitelens.register.result import Registration

    H = [[0.01, 0, 2], [0, -0.01, 8], [0, 0, 1]]       # a 640 × 480 frame onto 6.4 × 4.8 m
    reg = Registration.from_json({"frame": "f", "method": "fiducial", "ok": True, "status": "ok",
                                  "H_drawing_from_frame": H, "frame_size": [640, 480]})
    img = draw_footprints(blank_drawing, 50.0, [reg])
    bare = draw_footprints(blank_drawing, 50.0, [reg], legend=False)
    key = img[4:40, 4:200]
    assert (key != bare[4:40, 4:200]).any()
    green = np.all(np.abs(key.astype(int) - METHOD_COLOURS["fiducial"]) < 30, axis=2)
    assert green.sum() > 20            # the method's colour in the key


def test_every_picture_gives_a_method_the_live_pages_colour():
    """The footprints took the live page's RGB values for BGR: features came out blue and GPS
    red beside the live page's orange and blue, and the CDF had a third set."""
    import re

    from sitelens.register.footprints import METHOD_COLOURS, METHOD_RGB

    css = (Path(__file__).resolve().parents[2] / "sitelens" / "web" / "live.css").read_text()
    for m in ("features", "fiducial", "track", "gps"):
        hexv = re.search(rf"--{m}:\s*(#[0-9a-fA-F]{{6}})", css).group(1).lower()
        assert METHOD_RGB[m] == hexv, m
        r, g, b = (int(hexv[i:i + 2], 16) for i in (1, 3, 5))
        assert METHOD_COLOURS[m] == (b, g, r), m
    assert METHOD_COLOURS["features"][2] > METHOD_COLOURS["features"][0]       # orange: red over blue


def test_the_cdf_draws_each_method_in_its_colour(tmp_path):
    import matplotlib.colors as mcolors

    from sitelens.register.evaluate import plot_cdf
    from sitelens.register.footprints import METHOD_RGB

    drawn = {}

    class Res:
        def __init__(self, m):
            self.method, self.errors_cm, self.registered, self.frames = m, np.linspace(0.1, 5, 50), 5, 6
            self.registered_fraction = 5 / 6
            self.total = type("T", (), {"p95_cm": 4.8})()
    import matplotlib.axes
    real = matplotlib.axes.Axes.plot

    def plot(self, *a, **k):
        drawn[k.get("label", "").split(" ")[0]] = mcolors.to_hex(k["color"])
        return real(self, *a, **k)
    matplotlib.axes.Axes.plot = plot
    try:
        plot_cdf([Res(m) for m in ("gps", "fiducial", "features", "auto")], tmp_path / "c.png")
    finally:
        matplotlib.axes.Axes.plot = real
    assert drawn == {m: METHOD_RGB[m] for m in ("gps", "fiducial", "features", "auto")}
