"""Bad input found by a third bad-input campaign: a poor run over a good model, the user's files
in a model folder, models inside photo folders, photos without GPS under the spatial matcher,
GPS heights alone wrong, odd EXIF and control-point files, a database of another model."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sitelens.errors import FormatError, InputError
from sitelens.reconstruct import sfm
from testutil import add_photos   # one thread: the same model every run
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions, scan_photos

from testutil import FIRST6 as FIRST
from testutil import PHOTOS_SMALL as FIX
from testutil import copy_model as _copy
from testutil import one_model_opts, photos_folder

OPTS = one_model_opts()                 # the same model every run


def _photos(folder: Path, names=FIRST) -> Path:
    return photos_folder(folder, names, FIX)


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.is_symlink()}


def test_a_run_registering_under_half_does_not_replace_a_better_model(model6, tmp_path):
    """A run gone wrong (here: 7 photos of nothing beside 6) wrote a 6-of-13 model over a good
    one of 8 with exit 0; it is refused there, and written (with a warning) into a new folder or
    over a model that registered no more."""
    photos = _photos(tmp_path / "photos")
    rng = np.random.default_rng(0)
    for k in range(7):
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).resize((640, 480)).save(
            photos / f"noise{k}.jpg")
    all8 = sorted(p.name for p in FIX.glob("*.jpg"))
    m = tmp_path / "m"
    assert reconstruct(_photos(tmp_path / "photos8", all8), m, OPTS).report["images_registered"] == 8
    before = _tree(m)
    with pytest.raises(InputError, match=r"only 6 of 13 photos registered .*\(8 photos\) is kept as it was"):
        reconstruct(photos, m, OPTS)
    assert _tree(m) == before
    r = reconstruct(photos, tmp_path / "new", OPTS).report           # nothing to lose: written
    assert r["images_registered"] == 6 and len(r["unregistered"]) == 7
    m6 = _copy(model6, tmp_path / "m6")                               # as good a model: replaced
    assert reconstruct(photos, m6, OPTS).report["images_total"] == 13


def test_a_model_folder_holding_the_users_files_is_not_replaced(model6, tmp_path):
    """reconstruct --out MODEL deleted notes.txt and the --gcp file inside MODEL with it."""
    m = _copy(model6, tmp_path / "m")
    (m / "notes.txt").write_text("mine")
    (m / ".DS_Store").write_bytes(b"\0")                 # a file browser's: not the user's work
    photos = _photos(tmp_path / "photos")
    with pytest.raises(InputError, match=r"holds notes.txt, which sitelens did not write"):
        reconstruct(photos, m, OPTS)
    (m / "notes.txt").unlink()
    shutil.copy(m / "report.json", m / "gcp.json")
    with pytest.raises(InputError, match=r"--gcp .*gcp.json: lies inside the model folder"):
        reconstruct(photos, m, OPTS, gcp_path=m / "gcp.json")
    assert (m / "gcp.json").is_file()


def test_a_model_folder_is_no_photo_folder(model6, tmp_path):
    """Its thumbnails (and images/) became 30 more "photos" of the model."""
    root = tmp_path / "log"
    _photos(root / "day1")
    _copy(model6, root / "day1_model")
    scan = scan_photos(root)
    assert all(not f.startswith("day1_model/") for f in scan.files)
    assert ("day1_model/", "a sitelens model folder: not searched") in scan.ignored
    with pytest.raises(InputError, match="a sitelens model folder, not a folder of photos"):
        scan_photos(model6)


def test_photos_without_gps_get_pairs_under_the_spatial_matcher():
    """COLMAP's spatial matcher pairs photos by their GPS priors only: one without GPS got no
    pair and was listed as "another place"."""
    import dataclasses
    from sitelens.io.exif import read_photo_meta
    metas = [read_photo_meta(FIX / n) for n in FIRST]
    metas[2] = dataclasses.replace(metas[2], lat_deg=None, lon_deg=None, alt_m=None)
    scan = sfm.PhotoScan(FIX, tuple(metas), tuple(FIRST), (), (), tuple(FIRST), ())
    pairs = sfm.no_gps_pairs(scan, overlap=2)
    assert pairs and all("07.jpg" in p for p in pairs)
    assert {b for p in pairs for b in p if b != "07.jpg"} == {"05.jpg", "06.jpg", "08.jpg", "09.jpg"}
    assert len(pairs) == len(set(pairs))


def test_a_photo_whose_gps_height_alone_is_wrong_stays_in_the_model(tmp_path):
    """A GPS altitude of 0 (a phone without a vertical fix) 300 m under the others made its
    well-placed camera a "mis-registration", removed; only the horizontal distance counts."""
    import piexif
    photos = _photos(tmp_path / "photos")
    ex = piexif.load(str(photos / "08.jpg"))
    ex["GPS"][piexif.GPSIFD.GPSAltitude] = (300, 1)          # the others: about 35 m
    piexif.insert(piexif.dump(ex), str(photos / "08.jpg"))
    r = reconstruct(photos, tmp_path / "m", OPTS).report
    assert r["images_registered"] == 6, r["unregistered"]
    assert "08.jpg" in r["georegistration"]["outliers"]        # an outlier of the fit, listed


def test_a_capture_time_of_another_type_in_the_description_is_no_time(tmp_path):
    import piexif

    from sitelens.io.exif import read_photo_meta
    for k, desc in enumerate(('{"MAPCaptureTime": 5}', '{"MAPCaptureTime": [1]}', "{" * 20_000)):
        p = tmp_path / f"d{k}.jpg"
        shutil.copy(FIX / "05.jpg", p)
        ex = piexif.load(str(p))
        ex["0th"][piexif.ImageIFD.ImageDescription] = desc.encode()
        piexif.insert(piexif.dump(ex), str(p))
        assert read_photo_meta(p).capture_time is None


def test_add_photos_with_the_database_of_another_model_names_it(model6, tmp_path):
    """Same photo names, other image ids: COLMAP's check failed as a ValueError traceback."""
    import piexif
    m = _copy(model6, tmp_path / "m")
    photos = _photos(tmp_path / "photos")
    shutil.copy(FIX / "11.jpg", photos / "04.jpg")        # taken first: every id is one on
    ex = piexif.load(str(photos / "04.jpg"))
    ex["0th"][piexif.ImageIFD.ImageDescription] = b'{"MAPCaptureTime": "2014_06_07_00_00_00_000"}'
    piexif.insert(piexif.dump(ex), str(photos / "04.jpg"))
    other = reconstruct(photos, tmp_path / "other", OPTS)
    shutil.copy(other.model_dir / "database.db", m / "database.db")
    before = _tree(m)
    with pytest.raises(FormatError, match=r"database.db: holds \d of the model's 6 photos under their ids"):
        add_photos(m, [FIX / "11.jpg"])
    assert _tree(m) == before


def test_control_point_files_odd_but_readable_or_refused_in_a_line(tmp_path):
    from sitelens.reconstruct.gcp import load_gcp
    pt = {"name": "A", "lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30.0,
          "observations": [{"image": "05.jpg", "px": [10, 20]}, {"image": "06.jpg", "px": [30, 40]}]}
    doc = {"crs": "wgs84", "points": [pt, {**pt, "name": "B"}, {**pt, "name": "C"}]}
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + json.dumps(doc).encode())
    assert len(load_gcp(bom).control) == 3                            # an editor's BOM is fine
    big = tmp_path / "big.json"
    big.write_text(json.dumps(doc).replace('"alt_m": 30.0', '"alt_m": 1' + "0" * 400, 1))
    with pytest.raises(FormatError, match="expected a number"):
        load_gcp(big)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(FormatError, match="nested too deep"):
        load_gcp(deep)
    twice = dict(pt, observations=pt["observations"] + [{"image": "05.jpg", "px": [10, 20]}])
    g = load_gcp_doc(tmp_path / "twice.json", {**doc, "points": [twice, {**pt, "name": "B"}, {**pt, "name": "C"}]})
    assert [n for n, _ in g.control[0].observations] == ["05.jpg", "06.jpg"]     # a line given twice: once
    moved = dict(pt, observations=pt["observations"] + [{"image": "05.jpg", "px": [200, 20]}])
    with pytest.raises(FormatError, match="control point A is observed twice in 05.jpg"):
        load_gcp_doc(tmp_path / "moved.json", {**doc, "points": [moved, {**pt, "name": "B"}, {**pt, "name": "C"}]})
    latin = tmp_path / "gcp_list.txt"
    latin.write_bytes("WGS84 UTM 33N\n383000 6172000 30 10 20 05.jpg Pünkt\n".encode("latin-1"))
    with pytest.raises(FormatError, match="not UTF-8 text"):
        load_gcp(latin)


def load_gcp_doc(path: Path, doc: dict):
    from sitelens.reconstruct.gcp import load_gcp
    path.write_text(json.dumps(doc))
    return load_gcp(path)


def test_empty_path_options_are_errors_not_left_out(tmp_path, capsys):
    from sitelens.cli import main
    photos = _photos(tmp_path / "photos", FIRST[:2])
    for argv in (["reconstruct", str(photos), "--out", str(tmp_path / "m"), "--gcp", ""],
                 ["reconstruct", str(photos), "--out", str(tmp_path / "m"), "--masks", " "],
                 ["reconstruct", "", "--out", str(tmp_path / "m")]):
        assert main(argv) == 2
        assert "an empty path" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_a_screenshot_needs_a_picture_file_name(model6, tmp_path):
    from sitelens.server.model_viewer import check_model_dir, screenshot
    for bad in (tmp_path / "shot", tmp_path / "shot.gif", tmp_path):
        with pytest.raises(InputError, match="--screenshot .*give a file name ending .png or .jpg"):
            screenshot(model6, bad)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="a file, not a model folder"):
        check_model_dir(f)


def test_a_photo_without_gps_is_registered_under_the_spatial_matcher(tmp_path):
    import piexif
    photos = _photos(tmp_path / "photos")
    ex = piexif.load(str(photos / "07.jpg"))
    ex["GPS"] = {}
    piexif.insert(piexif.dump(ex), str(photos / "07.jpg"))
    r = reconstruct(photos, tmp_path / "m", SfmOptions(**{**OPTS.__dict__, "matcher": "spatial"})).report
    assert r["matcher"] == "spatial" and r["photos_without_gps"] == ["07.jpg"]
    assert r["images_registered"] == 6, r["unregistered"]


def test_a_photos_gps_height_far_from_the_others_is_judged_horizontally():
    import dataclasses

    from sitelens.reconstruct.georegister import none_registration
    from sitelens.reconstruct.pipeline import _doubtful_heights
    fixes = {"a": np.array([0.0, 0, 35]), "b": np.array([5.0, 0, 36]), "c": np.array([9.0, 0, 34]),
             "d": np.array([14.0, 0, -265])}                        # a phone's altitude 0 under a 300 m site
    geo = dataclasses.replace(none_registration("x"), method="gps", fixes_enu=fixes)
    assert _doubtful_heights(geo, 50.0) == {"d"}
    assert _doubtful_heights(dataclasses.replace(geo, method="gcp"), 50.0) == set(fixes)
