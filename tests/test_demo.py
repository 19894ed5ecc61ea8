"""`sitelens demo` (what `make demo` runs) end to end on a short flight, live and extra stages aside
(they have their own tests): every stage ok, the report shows the figures it names."""
import json
import os
import subprocess
import sys

from sitelens.cli import main


def test_demo_writes_a_report(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--frames", "8", "--no-live", "--no-extras"])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "results.json").read_text())
    assert all(s["ok"] for s in doc["stages"]), doc["stages"]
    assert {"gps", "fiducial", "features", "auto"} <= set(doc["results"])
    feats = doc["results"]["features"]
    assert feats["registered"] >= 6 and feats["total"]["p95_cm"] < 20
    html = (out / "report.html").read_text()
    for name in ("cdf.png", "footprints-features.png", "footprints-fiducial.png"):
        assert (out / name).stat().st_size > 10_000 and name in html


def _demo_without_stages(monkeypatch):
    """The demo's flow, fast: the scene is a stand-in (a file naming where it was written) and
    every later stage fails, as it would on a scene it cannot read."""
    import sitelens.synth.facade as facade

    def synth_facade(out, **kw):
        out.mkdir()
        (out / "where.json").write_text(json.dumps({"scene": str(out), "resolved": str(out.resolve())}))
        (out / "photo.jpg").write_bytes(b"jpeg")
        (out / "link.jpg").symlink_to((out / "photo.jpg").resolve())   # as a model's images/ link its photos
    monkeypatch.setattr(facade, "synth_facade", synth_facade)


def test_demo_never_deletes_a_folder_that_merely_holds_a_report_html(tmp_path, capsys, monkeypatch):
    """It took any folder with a report.html for its own and deleted it, user's files and all."""
    _demo_without_stages(monkeypatch)
    mine = tmp_path / "u"
    (mine / "sub").mkdir(parents=True)
    (mine / "report.html").write_text("x")
    (mine / "precious.txt").write_text("keep")
    assert main(["demo", "--out", str(mine), "--no-live", "--no-extras"]) == 2
    assert "is not a sitelens demo folder" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == ["precious.txt", "report.html", "sub"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u"]


def test_demo_options_are_checked_before_anything_is_touched(tmp_path, capsys):
    mine = tmp_path / "u"
    mine.mkdir()
    (mine / "report.html").write_text("x")
    for frames in ("-1", "1", "2000000000"):
        for out in (mine, tmp_path / "new"):
            assert main(["demo", "--out", str(out), "--frames", frames, "--no-live", "--no-extras"]) == 2
            err = capsys.readouterr().err.strip()
            assert err.startswith("sitelens: error: --frames") and "\n" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u"] and [p.name for p in mine.iterdir()] == ["report.html"]


def test_demo_replaces_its_own_folder_through_a_symlink(tmp_path, capsys, monkeypatch):
    """An earlier demo's folder (its marker), reached through a symlink, is replaced whole: the
    link stays, the old files go, paths the stages wrote name the folder, not the temp one it
    was built in; a killed run's temp folder beside it is tidied."""
    from sitelens.demo import MARKER

    _demo_without_stages(monkeypatch)
    old = tmp_path / "old-demo"
    old.mkdir()
    (old / MARKER).write_text("written by `sitelens demo`\n")
    (old / "stale.png").write_bytes(b"old")
    link = tmp_path / "demo"
    link.symlink_to(old)
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    left = tmp_path / f".old-demo.tmp-{p.pid}-abcd1234"
    left.mkdir()
    mask = os.umask(0o022)
    try:
        assert main(["demo", "--out", str(link), "--frames", "8", "--no-live", "--no-extras"]) == 1  # stages failed
    finally:
        os.umask(mask)
    capsys.readouterr()
    assert link.is_symlink() and link.resolve() == old.resolve()
    assert (old / MARKER).is_file() and (old / "report.html").is_file() and not (old / "stale.png").exists()
    assert (old.stat().st_mode & 0o777) == 0o755
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo", "old-demo"]
    where = json.loads((old / "scene" / "where.json").read_text())
    assert where == {"scene": str(old / "scene"), "resolved": str(old.resolve() / "scene")}
    doc = json.loads((old / "results.json").read_text())
    assert doc["stages"][0]["ok"] and doc["stages"][0]["summary"]["scene"] == str(old / "scene")
    assert not doc["stages"][1]["ok"]
    assert ".tmp-" not in (old / "report.html").read_text()
    # links into the build folder (a model's images/) point where it now is, not dangle
    assert (old / "scene" / "link.jpg").is_symlink() and (old / "scene" / "link.jpg").read_bytes() == b"jpeg"


def test_the_report_shows_result_pictures_not_a_stages_inputs(tmp_path):
    """report.html showed the volume stage's 16-bit depth frames (its input) as black boxes,
    captioned with their paths."""
    import cv2
    import numpy as np

    from sitelens.demo import _find_images, _img

    vol = tmp_path / "volume"
    (vol / "scan" / "depth").mkdir(parents=True)
    for name in ("scan/depth/000001.5.png", "scan/depth/000002.5.png", "height_map.png", "extra.png"):
        cv2.imwrite(str(vol / name), np.zeros((4, 4), np.uint16 if "depth" in name else np.uint8))
    assert _find_images(tmp_path, "volume") == ["volume/height_map.png", "volume/extra.png"]
    fig = _img(tmp_path, "volume/height_map.png", "the map")
    assert '<a href="volume/height_map.png"><img src="volume/height_map.png" alt="the map"' in fig
