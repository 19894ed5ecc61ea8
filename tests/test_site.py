import json

import numpy as np
import pytest

from testutil import H_DRAWING_FROM_REF, write_pairs
from sitelens.errors import InputError, SiteError, SitelensError
from sitelens.geo.homography import apply_homography
from sitelens.register.site_setup import add_markers, add_reference, load_site_marker_map
from sitelens.site import FacadeGeo, Site
from sitelens.store import ReferenceRow

PX = np.array([[40, 30], [600, 50], [610, 450], [30, 440], [320, 240], [200, 100]], float)


@pytest.fixture
def site(tmp_path, blank_drawing):
    return Site.init(tmp_path / "s", blank_drawing, 50.0, geo=FacadeGeo(55.7, 13.19, 60.0, 67.0))


def test_init_and_open(site):
    s2 = Site.open(site.root)
    assert s2.config.px_per_m == 50.0 and s2.config.width_px == 1000 and s2.config.height_px == 500
    assert s2.drawing_size_m == (20.0, 10.0)
    assert s2.config.geo.azimuth_deg == 67.0
    assert s2.drawing().shape == (500, 1000, 3)


def test_open_errors(tmp_path):
    with pytest.raises(SiteError, match="does not exist"):
        Site.open(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SiteError, match="not a site folder"):
        Site.open(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "site.json").write_text(json.dumps({"name": "x", "colour": 1}))
    with pytest.raises(SiteError, match="unknown key"):
        Site.open(tmp_path / "bad")


def test_init_refuses_nonempty_and_bad_scale(tmp_path, blank_drawing):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(SiteError, match="not empty"):
        Site.init(tmp_path / "full", blank_drawing, 50.0)
    with pytest.raises(InputError, match="px-per-m"):
        Site.init(tmp_path / "neg", blank_drawing, -1.0)
    assert not (tmp_path / "neg").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temp folder left


def test_reference_add_fits_homography(site, textured_photo, tmp_path):
    pairs = write_pairs(tmp_path / "p.json", PX)
    res = add_reference(site, textured_photo, pairs, extract=False)
    assert res.residuals_cm.max() < 1e-3
    np.testing.assert_allclose(apply_homography(res.H_drawing_from_ref, PX), apply_homography(H_DRAWING_FROM_REF, PX), atol=1e-6)
    with site.store.session() as s:
        row = s.get(ReferenceRow, res.id)
        assert row.width == 640 and row.height == 480
        assert (site.root / row.image).is_file()


def _nothing_written(site):
    with site.store.session() as s:
        assert s.query(ReferenceRow).count() == 0
    assert list((site.root / "references").iterdir()) == []


@pytest.mark.parametrize("px,msg", [
    (PX[:3], "at least 4"),
    (np.array([[10, 10], [20, 20], [30, 30], [40, 40], [50, 50]], float), "collinear"),
    (np.vstack([PX[:5], [[700, 10]]]), "outside"),
])
def test_reference_add_refuses_bad_pairs(site, textured_photo, tmp_path, px, msg):
    with pytest.raises(InputError, match=msg):
        add_reference(site, textured_photo, write_pairs(tmp_path / "p.json", px), extract=False)
    _nothing_written(site)


def test_reference_add_refuses_inconsistent_pairs(site, textured_photo, tmp_path):
    noise = np.zeros((len(PX), 2))
    noise[2] = [0.0, 1.5]       # one drawing coordinate off by 1.5 m
    with pytest.raises(InputError, match="inconsistent.*pair"):
        add_reference(site, textured_photo, write_pairs(tmp_path / "p.json", PX, noise_m=noise), extract=False)
    _nothing_written(site)


@pytest.mark.parametrize("text,msg", [
    ("not json", "not valid JSON"),
    ('{"px": [1, 2]}', "JSON list"),
    ('[{"px": [1, 2], "drawing_m": [1, "a"]}]', "drawing_m"),
    ('[{"px": [1, NaN], "drawing_m": [1, 2]}]', "NaN"),
])
def test_reference_add_refuses_bad_files(site, textured_photo, tmp_path, text, msg):
    p = tmp_path / "p.json"
    p.write_text(text)
    with pytest.raises(SitelensError, match=msg) as e:
        add_reference(site, textured_photo, p, extract=False)
    assert str(p) in str(e.value)
    _nothing_written(site)


def test_reference_add_refuses_truncated_image(site, textured_photo, tmp_path):
    data = textured_photo.read_bytes()
    bad = tmp_path / "trunc.jpg"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(Exception, match="truncated"):
        add_reference(site, bad, write_pairs(tmp_path / "p.json", PX), extract=False)
    _nothing_written(site)


def test_markers_roundtrip(site, tmp_path):
    m = {"dictionary": "DICT_4X4_50", "markers": [
        {"id": 3, "corners_drawing_m": [[1, 2], [1.4, 2], [1.4, 1.6], [1, 1.6]]},
        {"id": 9, "corners_drawing_m": [[5, 2], [5.4, 2], [5.4, 1.6], [5, 1.6]]}]}
    p = tmp_path / "m.json"
    p.write_text(json.dumps(m))
    assert add_markers(site, p) == 2
    mm = load_site_marker_map(site)
    assert set(mm.corners_drawing_m) == {3, 9}
    np.testing.assert_allclose(mm.corners_drawing_m[9], m["markers"][1]["corners_drawing_m"])
    assert add_markers(site, p) == 2            # replaces, no duplicates


def _edited(site, **fields):
    """site.json of ``site`` with ``fields`` changed; returns the site folder."""
    p = site.root / "site.json"
    d = json.loads(p.read_text())
    d.update(fields)
    p.write_text(json.dumps(d))
    return site.root


@pytest.mark.parametrize("fields, msg", [
    ({"px_per_m": 0}, "px_per_m"),                 # a 500 (ZeroDivisionError) in the server's site answer
    ({"px_per_m": float("nan")}, "px_per_m"),      # NaN drawing sizes
    ({"width_px": 0}, "width_px"),
    ({"version": 99}, "newer sitelens"),
    ({"drawing": "../../../etc/passwd"}, "outside the site folder"),
    ({"store_url": 5}, "store_url"),               # an AttributeError traceback
])
def test_a_bad_site_json_is_one_line(site, fields, msg):
    site.close()
    with pytest.raises(SiteError, match=msg):
        Site.open(_edited(site, **fields)).store


def test_site_json_not_utf8_and_a_bogus_store_url(site):
    site.close()
    (site.root / "site.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(SiteError, match="cannot read site config"):
        Site.open(site.root)


def test_store_url_that_is_no_url(tmp_path, blank_drawing):
    s = Site.init(tmp_path / "u", blank_drawing, 10.0)
    s.close()
    with pytest.raises(SiteError, match="store_url"):
        Site.open(_edited(s, store_url="bogus")).store


def test_a_store_that_is_not_a_database_or_of_another_version(site):
    """Both were SQLAlchemy tracebacks from any command that touched the store."""
    import sqlite3

    site.close()
    db = site.root / "store.sqlite"
    con = sqlite3.connect(db)
    con.execute("ALTER TABLE tokens RENAME TO tokens_old")
    con.execute("CREATE TABLE tokens (id INTEGER PRIMARY KEY, role TEXT)")
    con.commit()
    con.close()
    with pytest.raises(SiteError, match=r"store.sqlite: its table tokens lacks column\(s\) .*another sitelens version"):
        Site.open(site.root).store
    for f in site.root.glob("store.sqlite*"):
        f.unlink()
    db.write_bytes(b"garbage, not SQLite" * 100)
    with pytest.raises(SiteError, match="store.sqlite: not a store sitelens can read"):
        Site.open(site.root).store


@pytest.mark.parametrize("name", ["a/b", "lot #7", "what?", "50%", ".."])
def test_init_refuses_names_no_url_can_carry(tmp_path, blank_drawing, name):
    """site init took them, then the server refused the site ('a/b') or its live page asked for
    another one ('lot #7' → /api/sites/lot%20)."""
    with pytest.raises(InputError, match="--name"):
        Site.init(tmp_path / "n", blank_drawing, 10.0, name=name)
    assert not (tmp_path / "n").exists() and not list(tmp_path.glob(".n*"))


def test_init_tidies_a_killed_init_and_makes_a_readable_folder(tmp_path, blank_drawing):
    """A killed init left its hidden temp folder for good, and a site was made mode 0700."""
    import os
    import stat
    import subprocess

    dead = subprocess.Popen(["true"])
    dead.wait()
    left = tmp_path / f".s.init-{dead.pid}-abcd1234"
    left.mkdir()
    (left / "drawing.png").write_bytes(b"half")
    mask = os.umask(0o022)
    try:
        s = Site.init(tmp_path / "s", blank_drawing, 10.0, name="lot 7")
    finally:
        os.umask(mask)
    assert not left.exists()
    assert stat.S_IMODE((tmp_path / "s").stat().st_mode) == 0o755
    assert s.config.name == "lot 7" and not [p for p in tmp_path.iterdir() if p.name != "s"]


def test_site_init_stopped_by_sigterm_leaves_nothing(tmp_path, blank_drawing, monkeypatch, capsys):
    """site init did not turn SIGTERM into a stop: the process died with its temp folder there."""
    import os
    import signal

    import cv2

    from sitelens.cli import main

    cv2.imwrite(str(tmp_path / "d.png"), blank_drawing)
    real = cv2.imwrite

    def slow_disk(path, img, *a):
        if path.endswith("drawing.png") and "/.s.init-" in path:
            os.kill(os.getpid(), signal.SIGTERM)     # lands while the drawing is written
        return real(path, img, *a)

    monkeypatch.setattr(cv2, "imwrite", slow_disk)
    before = signal.getsignal(signal.SIGTERM)
    try:
        assert main(["site", "init", str(tmp_path / "s"), "--drawing", str(tmp_path / "d.png"), "--px-per-m", "10"]) == 143
    finally:
        signal.signal(signal.SIGTERM, before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.png"]


def test_site_init_writes_its_camera_file_inside_the_atomic_step(tmp_path, monkeypatch, capsys):
    """camera.json was copied after the site folder was renamed into place: a failure there left
    a site without the camera it was given, with exit 1."""
    import json

    import cv2
    import numpy as np

    from sitelens.cli import main

    drawing = tmp_path / "d.png"
    cv2.imwrite(str(drawing), np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8))
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}))
    assert main(["site", "init", str(tmp_path / "s"), "--drawing", str(drawing), "--px-per-m", "50",
                 "--camera", str(cam)]) == 0
    assert json.loads((tmp_path / "s" / "camera.json").read_text())["fx"] == 50.0
    import shutil

    def broken(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(shutil, "copyfile", broken)
    assert main(["site", "init", str(tmp_path / "s2"), "--drawing", str(drawing), "--px-per-m", "50",
                 "--camera", str(cam)]) == 2
    assert "cannot copy the camera file (Permission denied)" in capsys.readouterr().err
    assert not (tmp_path / "s2").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".s2")]
