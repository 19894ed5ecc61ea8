"""``sitelens register`` refuses a bad --fps or --out up front, in one line, exit 2."""
import json

import cv2
import numpy as np
import pytest

from sitelens.cli import main
from sitelens.site import FacadeGeo, Site

GEO = FacadeGeo(lat=55.7, lon=13.19, alt=20.0, azimuth_deg=0.0)


@pytest.fixture
def site_and_frame(tmp_path, blank_drawing):
    from sitelens.register.site_setup import add_markers

    site = Site.init(tmp_path / "s", blank_drawing, 50.0, geo=GEO)
    mm = tmp_path / "markers.json"          # a site that can register: `register` refuses one that cannot
    mm.write_text(json.dumps({"dictionary": "DICT_4X4_50", "markers": [
        {"id": 1, "corners_drawing_m": [[1, 2], [1.4, 2], [1.4, 1.6], [1, 1.6]]}]}))
    add_markers(site, mm)
    site.close()
    frame = tmp_path / "f0.jpg"
    cv2.imwrite(str(frame), np.full((48, 64, 3), 128, np.uint8))
    tel = tmp_path / "tel.csv"
    tel.write_text("t_s,lat,lon\n0,55.7,13.19\n1,55.7,13.19\n")
    return tmp_path / "s", frame, tel


@pytest.mark.parametrize("fps", ["nan", "inf", "-inf", "0", "-5"])
def test_register_refuses_a_non_finite_or_non_positive_fps(site_and_frame, capsys, fps):
    site, frame, tel = site_and_frame
    rc = main(["register", str(site), str(frame), "--telemetry", str(tel), f"--fps={fps}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("sitelens: error: --fps:") and "Traceback" not in err[0]


def test_register_refuses_an_out_that_is_a_folder_before_any_work(site_and_frame, capsys):
    site, frame, _ = site_and_frame
    folder = site.parent / "results"
    folder.mkdir()
    rc = main(["register", str(site), str(frame), "--out", str(folder)])
    cap = capsys.readouterr()
    assert rc == 2
    assert cap.out == ""  # refused before any frame was registered or printed
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sitelens: error: --out:") and str(folder) in err[0]
    assert ".tmp" not in err[0]
    assert list(folder.iterdir()) == []


def test_frames_spanning_a_sliver_of_the_telemetry_at_the_default_fps_are_warned_of(tmp_path, blank_drawing, caplog):
    """Frames taken from a video at 1 a second, registered at the default --fps 30: all of them
    would get the first second's position without a word."""
    Site.init(tmp_path / "s", blank_drawing, 50.0, geo=GEO)   # the gps method needs the facade's georeference
    (tmp_path / "s" / "camera.json").write_text(json.dumps(        # and the intrinsics
        {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}))
    frames = []
    for i in range(20):
        f = tmp_path / f"f{i:02d}.jpg"
        cv2.imwrite(str(f), np.full((48, 64, 3), 128, np.uint8))
        frames.append(str(f))
    tel = tmp_path / "tel.csv"
    tel.write_text("t_s,lat,lon\n" + "".join(f"{t},55.7,{13.19 + 1e-5 * t}\n" for t in range(20)))
    caplog.set_level("WARNING", logger="sitelens.commands.register")
    main(["register", str(tmp_path / "s"), *frames, "--telemetry", str(tel), "--method", "gps"])
    err = caplog.text
    caplog.clear()
    assert "--fps: 20 frames at 30 frames/s span 0.6 s of the 19.0 s" in err and str(tel) in err
    main(["register", str(tmp_path / "s"), *frames, "--telemetry", str(tel), "--method", "gps", "--fps", "1"])
    assert "--fps:" not in caplog.text and "--telemetry:" not in caplog.text          # the frames' true rate: they span the log
    main(["register", str(tmp_path / "s"), *frames, "--telemetry", str(tel), "--method", "gps", "--fps", "0.5"])
    err = caplog.text                                         # 2 s a frame: the last ten run past the log's end
    assert "--telemetry: 9 of 20 frames have no record" in err and "run to 38.0 s, the telemetry to 19.0 s" in err


def test_a_registration_without_an_error_estimate_prints_n_a(site_and_frame, capsys, monkeypatch):
    """A fiducial fit from one marker has no error estimate (None, on purpose): the plain-text
    line said so with a traceback (format of None), and --out and the store were never written."""
    import sitelens.register.batch as batch

    site, frame, _ = site_and_frame
    row = {"frame": str(frame), "method": "fiducial", "ok": True, "status": "ok", "center_drawing_m": [3.0, 2.0],
           "inliers": 4, "error_estimate_cm": None, "latency_ms": 12.0}
    monkeypatch.setattr(batch, "register_batch", lambda *a, **k: batch.BatchResult([row], [], 0.1, 1, "in process"))
    out = site.parent / "r.jsonl"
    rc = main(["register", str(site), str(frame), "--method", "fiducial", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0 and "Traceback" not in cap.err
    assert "fiducial ok, centre (3.00, 2.00) m, 4 inliers, est. error n/a, 12 ms" in cap.out
    assert out.read_text().count("\n") == 1


def _refused(capsys, argv: list[str], starts: str) -> str:
    rc = main(argv)
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc == 2 and cap.out == "", (rc, cap)
    assert len(err) == 1 and err[0].startswith(f"sitelens: error: {starts}"), err
    return err[0]


def test_register_refuses_an_out_that_would_replace_what_it_reads(site_and_frame, capsys):
    """--out naming the site's store replaced it by JSON lines (every registration and token
    lost); naming a frame or the telemetry replaced that input, with exit 0."""
    site, frame, tel = site_and_frame
    store = next(p for p in site.iterdir() if p.suffix in (".sqlite", ".db"))
    kept = {p: p.read_bytes() for p in (store, frame, tel)}
    _refused(capsys, ["register", str(site), str(frame), "--out", str(store)], "--out:")
    _refused(capsys, ["register", str(site), str(frame), "--out", str(site / "results.jsonl")], "--out:")
    msg = _refused(capsys, ["register", str(site), str(frame), "--out", str(frame)], "--out:")
    assert f"is the frame {frame}" in msg
    msg = _refused(capsys, ["register", str(site), str(frame), "--telemetry", str(tel), "--out", str(tel)], "--out:")
    assert "is the --telemetry" in msg
    assert {p: p.read_bytes() for p in kept} == kept
    assert not (site / "results.jsonl").exists()


def test_gps_method_without_intrinsics_or_telemetry_is_refused(site_and_frame, capsys):
    """Every frame failed alike ("no camera intrinsics given", "no telemetry record") and the
    run exited 0."""
    site, frame, tel = site_and_frame
    msg = _refused(capsys, ["register", str(site), str(frame), "--method", "gps", "--telemetry", str(tel)],
                   "--method gps: needs the drone camera's intrinsics")
    assert str(site / "camera.json") in msg
    (site / "camera.json").write_text(json.dumps({"width": 64, "height": 48, "fx": 50.0, "fy": 50.0,
                                                  "cx": 31.5, "cy": 23.5}))
    _refused(capsys, ["register", str(site), str(frame), "--method", "gps"], "--method gps: needs the flight's telemetry")


def test_eval_register_checks_plot_and_max_frames_before_evaluating(small_scene, tmp_path, capsys):
    """--plot cdf.txt failed in matplotlib after the whole evaluation (a traceback); --plot cdf
    wrote cdf.png but printed 'CDF plot: cdf'; --max-frames 0 evaluated every frame and -2 all
    but two (a slice)."""
    for bad in ("cdf.txt", "cdf"):
        _refused(capsys, ["eval", "register", str(small_scene), "--method", "gps", "--plot", str(tmp_path / bad)],
                 f"--plot {tmp_path / bad}: give a file name ending .png")
    _refused(capsys, ["eval", "register", str(small_scene), "--method", "gps", "--plot", str(tmp_path)],
             f"--plot {tmp_path}: a folder")
    for n in ("0", "-2"):
        _refused(capsys, ["eval", "register", str(small_scene), "--method", "gps", "--max-frames", n], "--max-frames:")
    assert list(tmp_path.iterdir()) == []
    plot = tmp_path / "cdf.svg"
    assert main(["eval", "register", str(small_scene), "--method", "gps", "--max-frames", "2", "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    assert "gps: " in out and "/2 frames registered" in out and f"CDF plot: {plot}" in out
    assert plot.read_text().lstrip().startswith(("<?xml", "<svg"))


def test_gps_method_on_a_site_without_its_georeference_is_refused(tmp_path, blank_drawing, capsys):
    """Every frame failed alike ("the site has no facade georeference") and the run exited 0."""
    Site.init(tmp_path / "s", blank_drawing, 50.0).close()
    frame = tmp_path / "f0.jpg"
    cv2.imwrite(str(frame), np.full((48, 64, 3), 128, np.uint8))
    assert main(["register", str(tmp_path / "s"), str(frame), "--method", "gps"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no facade georeference (sitelens site init --geo" in err[0], err
