"""What reconstruct and add-photos do with a user's folders: never replace what is not a model,
never delete photos, never leave a model half-changed; duplicates, odd names, moved photos."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pycolmap
import pytest
from PIL import Image

from sitelens.cli import main
from sitelens.errors import FormatError, InputError
from testutil import add_photos   # one thread: the same model every run
from sitelens.outdir import work_dir
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions, model_image_name, scan_photos

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"
OPTS = SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1)   # one thread: the same model every run
FIRST = ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "09.jpg", "10.jpg"]


def _photos(folder: Path, names=FIRST) -> Path:
    folder.mkdir(parents=True)
    for n in names:
        shutil.copy(FIX / n, folder / n)
    return folder


def _digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("safety")
    photos = _photos(root / "photos")
    reconstruct(photos, root / "model", OPTS)
    return root


def _copy_model(built: Path, dst: Path) -> Path:
    shutil.copytree(built / "model", dst, symlinks=True)
    return dst


def test_out_that_is_not_a_model_is_never_replaced(built, tmp_path):
    notes = tmp_path / "docs"
    notes.mkdir()
    (notes / "thesis.txt").write_text("precious")
    with pytest.raises(InputError, match="is not a sitelens model folder"):
        reconstruct(built / "photos", notes, OPTS)
    assert (notes / "thesis.txt").read_text() == "precious"
    a_file = tmp_path / "out.txt"
    a_file.write_text("also precious")
    with pytest.raises(InputError, match="is a file"):
        reconstruct(built / "photos", a_file, OPTS)
    assert a_file.read_text() == "also precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["docs", "out.txt"]      # nothing left beside


def test_photo_folder_inside_the_model_folder_is_refused(built, tmp_path):
    m = _copy_model(built, tmp_path / "m")
    photos = _photos(m / "photos", FIRST[:3])
    with pytest.raises(InputError, match="lies inside the model folder"):
        reconstruct(photos, m, OPTS)
    assert sorted(p.name for p in photos.iterdir()) == FIRST[:3]


def test_control_points_that_cannot_be_used_fail_and_keep_the_model(built, tmp_path):
    m = _copy_model(built, tmp_path / "m")
    before = _digest(m)
    gcp = tmp_path / "gcp.json"
    gcp.write_text(json.dumps({"crs": "enu", "origin": {"lat_deg": 55.7, "lon_deg": 13.19, "alt_m": 30.0},
                               "points": [{"name": f"G{k}", "enu_m": [k, 0, 0],
                                           "observations": [{"image": FIRST[k], "px": [100, 100]}]}
                                          for k in range(3)]}))
    with pytest.raises(InputError, match=r"only 0 control points are seen in 2 or more of the photos \(need 3"):
        reconstruct(built / "photos", m, OPTS, gcp_path=gcp)      # said before any SfM
    assert _digest(m) == before
    # seen twice each, but at pixels whose rays do not meet: known only after mapping
    gcp.write_text(json.dumps({"crs": "enu", "origin": {"lat_deg": 55.7, "lon_deg": 13.19, "alt_m": 30.0},
                               "points": [{"name": f"G{k}", "enu_m": [k, 0, 0],
                                           "observations": [{"image": FIRST[k], "px": [5, 5]},
                                                            {"image": FIRST[k + 1], "px": [630, 470]}]}
                                          for k in range(3)]}))
    with pytest.raises(InputError, match=r"only 0 control points could be triangulated.*no model written"):
        reconstruct(built / "photos", m, OPTS, gcp_path=gcp)
    assert _digest(m) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".m.")]


def test_a_photo_already_in_the_model_is_not_added_twice(built, tmp_path):
    m = _copy_model(built, tmp_path / "m")
    before = _digest(m)
    copy = tmp_path / "again"
    copy.mkdir()
    shutil.copy(FIX / "06.jpg", copy / "06.jpg")          # same bytes, another folder
    with pytest.raises(InputError, match="none of the 2 new photos can be added") as e:
        add_photos(m, [built / "photos" / "05.jpg", copy / "06.jpg"])
    assert "already in the model as 05.jpg" in str(e.value) and "already in the model as 06.jpg" in str(e.value)
    assert _digest(m) == before
    # a copy with its EXIF edited (re-dated) is the same photo: it was added as a second camera
    # 2 mm from the first; within a batch it is the same photo given twice
    import piexif
    for n in ("06", "11"):
        ex = piexif.load(str(FIX / f"{n}.jpg"))
        ex["Exif"][piexif.ExifIFD.DateTimeOriginal] = b"2020:01:01 10:00:00"
        piexif.insert(piexif.dump(ex), (FIX / f"{n}.jpg").read_bytes(), str(copy / f"{n}_edited.jpg"))
    with pytest.raises(InputError, match=r"06_edited.jpg: already in the model as 06.jpg \(the same picture, with "
                                         r"other metadata\)"):
        add_photos(m, [copy / "06_edited.jpg"])
    assert _digest(m) == before
    notes = [copy / f"note{k:02d}.txt" for k in range(12)]      # each named up to 10, the rest counted
    for n in notes:
        n.write_text("x")
    with pytest.raises(InputError, match=r"none of the 12 new photos can be added: .*note09.txt: not an image "
                                         r"file \(suffix .txt\); and 2 more$"):
        add_photos(m, notes)
    assert _digest(m) == before
    res = add_photos(m, [FIX / "11.jpg", FIX / "11.jpg", built / "photos" / "05.jpg", copy / "11_edited.jpg"])
    assert [a["image"] for a in res.report["added"]] == ["11.jpg"]
    reasons = sorted(a["reason"] for a in res.report["not_added"])
    assert reasons[0] == "already in the model as 05.jpg"
    assert reasons[1:] == [f"given twice (also as {FIX / '11.jpg'})",        # the path given, not the model's name
                           f"given twice (the same picture as {FIX / '11.jpg'}, with other metadata)"]
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_total"] == 7 and rep["images_registered"] == 7
    assert rep["unregistered"] == []          # a duplicate is no unregistered photo
    # a model without its cameras.json (deleted, or written by hand) is still extended
    (m / "cameras.json").unlink()
    res = add_photos(m, [FIX / "12.jpg"])
    assert [a["image"] for a in res.report["added"]] == ["12.jpg"]
    assert len(json.loads((m / "cameras.json").read_text())["images"]) == 8


def test_names_with_spaces_are_added_under_a_model_name(built, tmp_path):
    m = _copy_model(built, tmp_path / "m")
    odd = tmp_path / "new photos"
    odd.mkdir()
    shutil.copy(FIX / "11.jpg", odd / "IMG 11.jpg")
    res = add_photos(m, [odd / "IMG 11.jpg"])
    assert [a["image"] for a in res.report["added"]] == ["IMG_11.jpg"], res.report["not_added"]
    cams = {e["image"]: e for e in json.loads((m / "cameras.json").read_text())["images"]}
    assert cams["IMG_11.jpg"]["file"] == str((odd / "IMG 11.jpg").absolute())
    assert model_image_name("day 1/IMG 11.jpg", {"day_1/IMG_11.jpg"}) == "day_1/IMG_11-2.jpg"


def test_old_photos_keep_their_entries_when_their_files_moved(tmp_path):
    photos = _photos(tmp_path / "photos")
    # one thread: the same (georeferenced) model every run; with two, the 6-photo model came out
    # unregistered to GPS once under a loaded machine and 11.jpg was not added
    reconstruct(photos, tmp_path / "model", SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1))
    before = {e["image"]: e for e in json.loads((tmp_path / "model" / "cameras.json").read_text())["images"]}
    assert {e["frame"] for e in before.values()} == {"enu"}
    photos.rename(tmp_path / "moved")
    add_photos(tmp_path / "model", [FIX / "11.jpg"])
    after = {e["image"]: e for e in json.loads((tmp_path / "model" / "cameras.json").read_text())["images"]}
    assert "11.jpg" in after
    for n, e in before.items():
        assert {k: after[n][k] for k in ("file", "capture_time", "gps", "thumbnail")} == \
               {k: e[k] for k in ("file", "capture_time", "gps", "thumbnail")}
        assert (tmp_path / "model" / e["thumbnail"]).is_file()


def test_a_corrupt_model_is_a_one_line_error(built, tmp_path, capsys):
    m = _copy_model(built, tmp_path / "m")
    (m / "report.json").write_text("{not json")
    assert main(["add-photos", str(m), str(FIX / "11.jpg")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "report.json" in err[0] and "not valid JSON" in err[0], err
    m2 = _copy_model(built, tmp_path / "m2")
    (m2 / "sparse" / "images.bin").write_bytes(b"\x07" * 40)
    with pytest.raises(FormatError, match="sparse/images.bin: truncated or damaged"):
        add_photos(m2, [FIX / "11.jpg"])
    assert not [p for p in tmp_path.iterdir() if ".add-" in p.name]
    m3 = _copy_model(built, tmp_path / "m3")
    (m3 / "sparse" / "points3D.bin").unlink()
    with pytest.raises(FormatError) as e:
        add_photos(m3, [FIX / "11.jpg"])
    assert f"{m3}/sparse: not a readable COLMAP model" in str(e.value) and ".add-" not in str(e.value)   # not the copy


def test_an_output_folder_that_cannot_be_made_is_named_as_given(capsys):
    """--out where no folder can be made: the error names --out, not the temp folder beside it."""
    assert main(["reconstruct", str(FIX), "--out", "/proc/sitelens-model"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sitelens: error: /proc/sitelens-model: cannot write a folder there"), err
    assert ".sitelens-model." not in err[0]
    assert main(["reconstruct", str(FIX), "--out", "/proc/sitelens-no/model"]) == 2     # its parent cannot be made
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sitelens: error: /proc/sitelens-no/model: cannot write a folder there"), err


def test_new_model_folders_get_the_usual_permissions(built):
    mask = os.umask(0)
    os.umask(mask)
    assert (built / "model").stat().st_mode & 0o777 == 0o777 & ~mask


def test_files_that_are_not_photos_are_said_to_be_skipped(tmp_path, caplog):
    """A HEIC or raw photo is a photo the user gave (an iPhone's default): counted and listed
    with its reason, as a corrupt JPEG is (it was skipped as litter: "registered 12/12" of 14);
    beside a JPEG of its own name (an export) it is skipped."""
    d = _photos(tmp_path / "p", FIRST[:2])
    (d / "a.heic").write_bytes(b"\x00" * 10)
    (d / "b.DNG").write_bytes(b"\x00" * 10)
    (d / "05.heic").write_bytes(b"\x00" * 10)
    with caplog.at_level("WARNING"):
        scan = scan_photos(d)
    assert scan.names == ("05.jpg", "06.jpg")
    assert dict(scan.rejected) == {"a.heic": "an HEIC photo (.heic), which sitelens does not read: convert it to JPEG",
                                   "b.DNG": "a camera raw file (.DNG), which sitelens does not read: convert it to JPEG"}
    assert [n for n, _ in scan.ignored] == ["05.heic"] and "1 entries skipped" in caplog.text
    (d / "05.jpg").unlink()
    (d / "05.heic").unlink()
    with pytest.raises(InputError, match=r"found 1 \(a.heic: an HEIC photo \(.heic\), "
                                         r"which sitelens does not read: convert it to JPEG; b.DNG: a camera raw"):
        scan_photos(d)
    (d / "b.DNG").unlink()
    (d / "a.heic").rename(d / "notes.txt")
    with pytest.raises(InputError, match=r"notes.txt: not an image file \(suffix .txt\)"):
        scan_photos(d)
    (d / ".07.jpg").write_bytes((d / "06.jpg").read_bytes())       # hidden: said so, not "not an image"
    (d / "notes.txt").unlink()
    with pytest.raises(InputError, match=r"e.g. .07.jpg: hidden"):
        scan_photos(d)


def test_an_unreadable_folder_is_said_to_be_one(tmp_path, monkeypatch):
    """A subfolder that cannot be searched is listed and the rest used; a photo folder that
    cannot be read is refused as such (not as a folder without photos, nor a model's). The
    tests run as root, who reads every folder: a folder named "locked" is made to answer as
    one without permissions does (scandir, listdir and Path.exists raise EACCES)."""
    import errno
    import pathlib

    d = _photos(tmp_path / "p", FIRST[:2])
    (d / "locked").mkdir()
    shutil.copy(d / "05.jpg", d / "locked" / "x.jpg")

    def guarded(f):
        def g(path=".", *a, **k):
            p = Path(path)
            if "locked" in p.parts and (p.name == "locked" or f is real_exists):
                raise PermissionError(errno.EACCES, "Permission denied", str(path))
            return f(path, *a, **k)
        return g
    real_exists = pathlib.Path.exists
    monkeypatch.setattr(os, "scandir", guarded(os.scandir))
    monkeypatch.setattr(os, "listdir", guarded(os.listdir))
    monkeypatch.setattr(pathlib.Path, "exists", guarded(real_exists))
    scan = scan_photos(d)
    assert scan.names == ("05.jpg", "06.jpg")
    assert ("locked/", "a folder that cannot be read (Permission denied): not searched") in scan.ignored
    with pytest.raises(InputError, match=r"locked: the photo folder cannot be read \(Permission denied\)"):
        scan_photos(d / "locked")


def test_temp_folders_of_killed_runs_are_swept(tmp_path):
    dead = tmp_path / ".model.tmp-4194999-abcd"     # above Linux's largest pid: no such process
    dead.mkdir()
    mine = tmp_path / f".model.tmp-{os.getpid()}-efgh"
    mine.mkdir()
    other = tmp_path / ".model1.tmp-4194999-abcd"   # another output's: not matched by 'model[1]'
    other.mkdir()
    w = work_dir(tmp_path / "model")
    assert not dead.exists() and mine.exists() and w.is_dir() and w.name.startswith(f".model.tmp-{os.getpid()}-")
    work_dir(tmp_path / "model[1]")
    assert other.exists()


def test_a_swap_cut_short_is_put_back(tmp_path):
    """Killed between the two renames of a swap: the previous folder lies hidden, the output gone."""
    hidden = tmp_path / ".model.old-4194999-abcd1234"
    hidden.mkdir()
    (hidden / "report.json").write_text("{}")
    work_dir(tmp_path / "model")
    assert (tmp_path / "model" / "report.json").is_file() and not hidden.exists()
    again = tmp_path / ".model.old-4194999-ffff0000"  # once the output exists, a stale one just goes
    again.mkdir()
    work_dir(tmp_path / "model")
    assert not again.exists() and (tmp_path / "model" / "report.json").is_file()


def _start_and_signal(built: Path, tmp_path: Path, sig: int) -> tuple[subprocess.Popen, float]:
    """A reconstruct run signalled inside pycolmap's feature extraction; (process, seconds to exit)."""
    out = tmp_path / "m"
    proc = subprocess.Popen([sys.executable, "-m", "sitelens", "reconstruct", str(built / "photos"), "--out", str(out),
                             "--max-features", "2500", "--max-image-size", "640"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not list(tmp_path.glob(".m.tmp-*/database.db")) and time.time() - t0 < 60 and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(sig)
    t1 = time.time()
    proc.wait(timeout=60)
    return proc, time.time() - t1


def test_sigterm_stops_a_run_promptly_and_leaves_nothing(built, tmp_path):
    proc, secs = _start_and_signal(built, tmp_path, signal.SIGTERM)
    err = proc.stderr.read()
    assert proc.returncode == 143 and secs < 10, (proc.returncode, secs)
    assert "sitelens: terminated" in err and "stack trace" not in err.lower()   # not glog's crash dump
    assert not list(tmp_path.glob(".m.*")) and not (tmp_path / "m").exists()


def test_a_killed_run_is_tidied_up_by_the_next(built, tmp_path):
    proc, _ = _start_and_signal(built, tmp_path, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    [left] = list(tmp_path.glob(".m.tmp-*"))
    work_dir(tmp_path / "m")
    assert not left.exists() and not (tmp_path / "m").exists()


def test_synth_and_demo_never_replace_a_folder_of_the_users(tmp_path):
    from sitelens.demo import run_demo
    from sitelens.synth.photos import write_photo_site

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("precious")
    with pytest.raises(InputError, match="is not a synthetic photo site folder"):
        write_photo_site(mine, n_views=3, width=64, height=64)
    with pytest.raises(InputError, match="is not a sitelens demo folder"):
        run_demo(mine)
    assert (mine / "keep.txt").read_text() == "precious" and len(list(mine.iterdir())) == 1


def test_cameras_json_names_files_absolutely(tmp_path, monkeypatch):
    _photos(tmp_path / "p", FIRST[:4])
    monkeypatch.chdir(tmp_path)
    reconstruct(Path("p"), Path("m"), OPTS)
    files = [e["file"] for e in json.loads((tmp_path / "m" / "cameras.json").read_text())["images"]]
    assert files and all(Path(f).is_absolute() and Path(f).is_file() for f in files)


def test_renamed_photos_keep_their_own_control_points(tmp_path):
    """'a b.jpg' and 'a_b.jpg' side by side: the real a_b.jpg keeps its name, the other becomes
    a_b-2.jpg, and each control-point observation follows its own file."""
    from sitelens.reconstruct.gcp import load_gcp, with_image_names

    d = tmp_path / "p"
    d.mkdir()
    shutil.copy(FIX / "05.jpg", d / "a b.jpg")
    shutil.copy(FIX / "06.jpg", d / "a_b.jpg")
    scan = scan_photos(d)
    assert scan.name_of_file == {"a b.jpg": "a_b-2.jpg", "a_b.jpg": "a_b.jpg"}
    f = tmp_path / "gcp.json"
    f.write_text(json.dumps({"crs": "enu", "origin": {"lat_deg": 55.7, "lon_deg": 13.19, "alt_m": 30.0},
                             "points": [{"name": "G", "enu_m": [0, 0, 0], "observations": [
                                 {"image": "a b.jpg", "px": [1, 2]}, {"image": "a_b.jpg", "px": [3, 4]}]}]}))
    g = with_image_names(load_gcp(f), scan.name_of_file)
    assert [n for n, _ in g.points[0].observations] == ["a_b-2.jpg", "a_b.jpg"]


def test_a_symlinked_model_folder_is_written_through(tmp_path):
    _photos(tmp_path / "p", FIRST[:4])
    reconstruct(tmp_path / "p", tmp_path / "disk" / "model", OPTS)
    link = tmp_path / "model"
    link.symlink_to(tmp_path / "disk" / "model")
    before = (tmp_path / "disk" / "model" / "report.json").stat().st_mtime_ns
    reconstruct(tmp_path / "p", link, OPTS)
    assert link.is_symlink() and (link / "report.json").stat().st_mtime_ns != before
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]       # nothing hidden left
    assert [p.name for p in (tmp_path / "disk").iterdir()] == ["model"]


def test_symlinked_day_folders_are_read_and_hidden_entries_listed(tmp_path):
    _photos(tmp_path / "store" / "day1", FIRST[:3])
    _photos(tmp_path / "p" / "day0", FIRST[3:5])
    (tmp_path / "p" / "day1").symlink_to(tmp_path / "store" / "day1")     # a day kept on another disk
    (tmp_path / "p" / "loop").symlink_to(tmp_path / "p")                   # a link back up: read once
    _photos(tmp_path / "p" / ".thumbs", FIRST[:1])
    shutil.copy(FIX / FIRST[5], tmp_path / "p" / ".hidden.jpg")
    scan = scan_photos(tmp_path / "p")
    assert sorted(scan.files) == sorted([f"day0/{n}" for n in FIRST[3:5]] + [f"day1/{n}" for n in FIRST[:3]])
    assert dict(scan.ignored).keys() >= {".thumbs/", ".hidden.jpg"}


def test_a_disk_too_full_for_the_database_is_refused_before_colmap_runs(tmp_path, monkeypatch):
    """COLMAP aborts the whole process (SIGABRT, a stack dump, the temp folder left) when the
    disk fills; the estimate refuses first, naming the folder."""
    import collections

    import sitelens.outdir as outdir

    _photos(tmp_path / "p", FIRST[:4])
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(outdir.shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**6, 10**6))
    with pytest.raises(InputError, match=rf"{tmp_path}: 1 MB free on its disk, a model of 4 photos needs about"):
        reconstruct(tmp_path / "p", tmp_path / "m", OPTS)
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m.*"))


def test_the_walk_stays_in_the_photo_folder_and_keeps_the_plain_name_of_copies(tmp_path):
    _photos(tmp_path / "p", FIRST[:3])
    _photos(tmp_path / "sibling", FIRST[3:5])                    # beside the photo folder: not a photo of it
    (tmp_path / "p" / "up").symlink_to(tmp_path)                 # a link to a folder holding it
    shutil.copy(FIX / FIRST[0], tmp_path / "p" / f"{FIRST[0][:-4]} (1).jpg")
    (tmp_path / "p" / "masks").mkdir()
    Image.new("L", (640, 480), 255).save(tmp_path / "p" / "masks" / f"{FIRST[1]}.png")
    scan = scan_photos(tmp_path / "p", mask_dir=tmp_path / "p" / "masks")
    assert sorted(scan.files) == sorted(FIRST[:3])               # the plain name kept, no sibling, no mask
    why = dict(scan.ignored)
    assert why["up/"].startswith("a link to a folder holding") and why["masks/"] == "the --masks folder"
    assert why[f"{FIRST[0][:-4]} (1).jpg"] == f"a copy of {FIRST[0]} (the same bytes)"
    assert list(scan.mask_of) == [FIRST[1]]


def test_a_new_photo_at_a_reused_path_is_added_not_taken_for_the_old_one(tmp_path):
    """A memory card re-used: day 2's DJI_0001.JPG sits where day 1's was (which was moved). Its
    bytes differ from the modelled photo's, so it is a new photo, added under a name of its own;
    the model's link to that path now shows it, and the report says so."""
    card = tmp_path / "card"
    card.mkdir()
    for k, n in enumerate(FIRST[:5]):
        shutil.copy(FIX / n, card / f"DJI_{k + 1:04d}.JPG")
    m = tmp_path / "m"
    reconstruct(card, m, OPTS)
    # a modelled photo edited in place (EXIF written by a photo manager): other bytes, the same
    # capture time: still the model's own
    import piexif
    ex = piexif.load(str(card / "DJI_0005.JPG"))
    ex["0th"][piexif.ImageIFD.Artist] = b"site manager"
    piexif.insert(piexif.dump(ex), str(card / "DJI_0005.JPG"))
    with pytest.raises(InputError, match=r"DJI_0005.JPG: already in the model as DJI_0005.JPG"):
        add_photos(m, [card / "DJI_0005.JPG"])
    archive = tmp_path / "day1"
    card.rename(archive)
    card.mkdir()
    shutil.copy(FIX / "10.jpg", card / "DJI_0001.JPG")
    shutil.copy(FIX / "11.jpg", card / "DJI_0002.JPG")
    r = add_photos(m, sorted(card.glob("*.JPG"))).report
    assert len(r["added"]) == 2 and all(a["image"].endswith(("DJI_0001.JPG", "DJI_0002.JPG")) for a in r["added"]), r
    assert {a["image"] for a in r["added"]}.isdisjoint({"DJI_0001.JPG", "DJI_0002.JPG"})
    assert r["relinked_photos"] == ["DJI_0001.JPG", "DJI_0002.JPG"]
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_registered"] == 7 and rep["images_total"] == 7 and rep["relinked_photos"] == r["relinked_photos"]
    # given again now, they are the model's own (and nothing is taken for relinked again)
    for _ in range(2):
        with pytest.raises(InputError, match="DJI_0001.JPG: already in the model as added-"):
            add_photos(m, [card / "DJI_0001.JPG", card / "DJI_0001.JPG"])
    assert json.loads((m / "report.json").read_text())["relinked_photos"] == ["DJI_0001.JPG", "DJI_0002.JPG"]


def test_a_photo_given_again_after_failing_is_counted_once(built, tmp_path):
    """A photo that did not register (or could not be read), given again in a later batch: one
    unregistered entry (the latest try's), counted once in images_total; the model's lists of
    photos without EXIF or GPS cover the added photos too."""
    import piexif

    m = _copy_model(built, tmp_path / "m")
    elsewhere = tmp_path / "markers.jpg"             # ArUco markers on a desk in Spain (its GPS): not this street
    shutil.copy(Path(FIX).parent / "aruco" / "singlemarkersoriginal.jpg", elsewhere)
    bare = tmp_path / "11_bare.jpg"
    piexif.remove(str(FIX / "11.jpg"), str(bare))
    broken = tmp_path / "broken.jpg"
    broken.write_bytes((FIX / "10.jpg").read_bytes()[:3000])
    r1 = add_photos(m, [elsewhere, bare, broken]).report
    assert [a["image"] for a in r1["added"]] == ["11_bare.jpg"]
    assert sorted(a["image"] for a in r1["not_added"]) == sorted(["markers.jpg", str(broken)])
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_total"] == 9 and sorted(u["image"] for u in rep["unregistered"]) == sorted(["markers.jpg", str(broken)])
    assert "11_bare.jpg" in rep["photos_without_exif"] and "11_bare.jpg" in rep["photos_without_gps"]
    r2 = add_photos(m, [elsewhere, FIX / "12.jpg", broken]).report
    assert [a["image"] for a in r2["added"]] == ["12.jpg"]
    again = next(a["image"] for a in r2["not_added"] if a["image"].endswith("markers.jpg"))
    assert again == "markers.jpg"                  # tried again under its name in the model
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_total"] == 10 and sorted(u["image"] for u in rep["unregistered"]) == sorted([again, str(broken)])
    assert rep["photos_without_gps"] == ["11_bare.jpg"] and rep["photos_without_exif"] == ["11_bare.jpg"]
    assert sorted(rep["photo_sha1"].values()).count(rep["photo_sha1"][again]) == 1


def test_a_photo_tried_again_is_one_photo_of_the_model(tmp_path):
    """A photo that did not register, given again with photos that bridge to it: it is tried
    again under its own name, with its first try's features. It was added under a new name
    (``added-BATCH/NAME``) beside its old database entry, and the continued mapper could register
    both: on full-size Lund 05–10 + 14, then 11–14 added, 14.jpg and added-…/14.jpg were both
    in the model, 11 registered photos of 10 (images_registered > images_total)."""
    photos = _photos(tmp_path / "photos", ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "12.jpg"])
    m = tmp_path / "m"
    first = reconstruct(photos, m, OPTS)
    assert [u["image"] for u in first.report["unregistered"]] == ["12.jpg"], first.report["unregistered"]
    r = add_photos(m, [FIX / n for n in ("09.jpg", "10.jpg", "11.jpg", "12.jpg")]).report
    tried = sorted(a["image"] for a in r["added"] + r["not_added"])
    assert tried == ["09.jpg", "10.jpg", "11.jpg", "12.jpg"], tried
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    names = [rec.images[i].name for i in rec.reg_image_ids()]
    shown = [os.path.realpath(m / "images" / n) for n in names]
    assert len(set(shown)) == len(shown), names            # no photo twice
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_total"] == 8 and rep["images_registered"] == len(names) <= 8
    assert sorted(e["image"] for e in json.loads((m / "cameras.json").read_text())["images"]) == sorted(names)
    db = pycolmap.Database.open(str(m / "database.db"))
    try:
        assert sorted(i.name for i in db.read_all_images()) == [f"{k:02d}.jpg" for k in range(5, 13)]
    finally:
        db.close()


def test_a_photo_tried_again_with_a_mask_it_had_not_is_extracted_again(tmp_path, monkeypatch):
    """A photo that failed (people, sky) and is given again with a mask is described again with
    the mask, as a new image; its old image is kept out of the mapping, so the photo is still in
    the model once at most."""
    import sitelens.reconstruct.extend as extend
    photos = _photos(tmp_path / "photos", ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "12.jpg"])
    m = tmp_path / "m"
    reconstruct(photos, m, OPTS)
    mapped = []
    real_map = extend.sfm.map_incremental

    def map_incremental(db, image_dir, out, mopts, **kw):
        mapped.append(list(mopts.image_names))
        return real_map(db, image_dir, out, mopts, **kw)
    monkeypatch.setattr(extend.sfm, "map_incremental", map_incremental)
    masks = tmp_path / "masks"
    masks.mkdir()
    w, h = Image.open(FIX / "12.jpg").size
    mask = Image.new("L", (w, h), 255)
    mask.paste(0, (0, 0, w, h // 8))                 # the sky band out
    mask.save(masks / "12.jpg.png")
    r = add_photos(m, [FIX / n for n in ("09.jpg", "10.jpg", "11.jpg", "12.jpg")], mask_dir=masks).report
    twelve = next(a["image"] for a in r["added"] + r["not_added"] if a["image"].endswith("12.jpg"))
    assert twelve.startswith("added-") and r["masked_photos"] == [twelve]
    db = pycolmap.Database.open(str(m / "database.db"))
    try:
        ids = {i.name: i.image_id for i in db.read_all_images()}
        kp = db.read_keypoints(ids[twelve])
    finally:
        db.close()
    assert len(kp) and (kp[:, 1] >= h // 8 - 1).all()          # extracted with its mask
    assert mapped == [sorted(["05.jpg", "06.jpg", "07.jpg", "08.jpg", "09.jpg", "10.jpg", "11.jpg", twelve])]
    rec = pycolmap.Reconstruction(str(m / "sparse"))
    names = {rec.images[i].name for i in rec.reg_image_ids()}
    assert "12.jpg" not in names                                 # the old image is out of the mapping
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_total"] == 8 and "12.jpg" not in {u["image"] for u in rep["unregistered"]}


def test_another_photo_at_an_unregistered_photos_path_in_an_older_model_is_a_new_photo(tmp_path):
    """A model written before photo_sha1 was recorded: the bytes of its unregistered photos are
    not known, and what their paths hold now may be another photo (a memory card re-used). That one
    is a new photo with features of its own, not the old one tried again with the old features."""
    photos = _photos(tmp_path / "photos", ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "12.jpg"])
    m = tmp_path / "m"
    reconstruct(photos, m, OPTS)
    rep = json.loads((m / "report.json").read_text())
    assert [u["image"] for u in rep["unregistered"]] == ["12.jpg"]
    del rep["photo_sha1"]
    (m / "report.json").write_text(json.dumps(rep))
    shutil.copy(FIX / "09.jpg", photos / "12.jpg")
    r = add_photos(m, [photos / "12.jpg"]).report
    tried = [a["image"] for a in r["added"] + r["not_added"]]
    assert len(tried) == 1 and tried[0].startswith("added-"), tried
    db = pycolmap.Database.open(str(m / "database.db"))
    try:
        assert len(db.read_all_images()) == 6
    finally:
        db.close()


def _counted(m: Path, leave_out: str = "markers.jpg") -> tuple[int, list[str]]:
    """(images_total, the unregistered photos but ``leave_out``) of the model at m, checking that
    every photo it counts is registered or listed."""
    r = json.loads((m / "report.json").read_text())
    assert r["images_total"] == r["images_registered"] + len(r["unregistered"]), r
    return r["images_total"], sorted(u["image"] for u in r["unregistered"] if u["image"] != leave_out)


def test_an_unreadable_photo_given_again_is_one_photo(tmp_path, monkeypatch):
    """A photo that could not be read has no image in the model: it was known again only by the
    path string as given, so the same file given by another path, a copy of it, or the photo
    mended and given again was a second photo (images_total one more each time) and its old
    "corrupt JPEG" entry stayed, even beside the photo registered."""
    photos = _photos(tmp_path / "photos")
    (photos / "day1").mkdir()
    good = (FIX / "11.jpg").read_bytes()
    (photos / "day1" / "11.jpg").write_bytes(good[:30000])
    m = tmp_path / "m"
    reconstruct(photos, m, OPTS)

    assert _counted(m) == (7, ["day1/11.jpg"])
    # mended where the model first read it, and given from a copy elsewhere: added, its entry gone
    (photos / "day1" / "11.jpg").write_bytes(good)
    (tmp_path / "mended").mkdir()
    shutil.copy(FIX / "11.jpg", tmp_path / "mended" / "11.jpg")
    res = add_photos(m, [tmp_path / "mended" / "11.jpg"]).report
    assert [a["image"] for a in res["added"]] == ["11.jpg"]
    assert _counted(m) == (7, [])
    # a new unreadable photo given by its absolute path, by a relative one, and as a copy: one
    # photo, listed as its latest try (beside it each time a photo of another place, which is
    # tried again each time, one photo too)
    elsewhere = tmp_path / "markers.jpg"
    shutil.copy(Path(FIX).parent / "aruco" / "singlemarkersoriginal.jpg", elsewhere)
    (tmp_path / "new").mkdir()
    bad = tmp_path / "new" / "13.jpg"
    bad.write_bytes((FIX / "10.jpg").read_bytes()[:3000])
    add_photos(m, [bad, elsewhere])
    assert _counted(m) == (9, [str(bad)])
    monkeypatch.chdir(tmp_path)
    add_photos(m, [Path("new/13.jpg"), elsewhere])
    assert _counted(m) == (9, ["new/13.jpg"])
    (tmp_path / "copy").mkdir()
    shutil.copy(bad, tmp_path / "copy" / "13.jpg")
    add_photos(m, [tmp_path / "copy" / "13.jpg", elsewhere])
    assert _counted(m) == (9, [str(tmp_path / "copy" / "13.jpg")])


def test_a_new_model_over_one_that_photos_were_added_to_says_it_leaves_them_out(built, tmp_path, caplog):
    """A model rebuilt in place (to add --gcp, say) dropped the photos add-photos had brought in
    from outside the photo folder, without a word."""
    import logging

    m = _copy_model(built, tmp_path / "m")
    add_photos(m, [FIX / "11.jpg"])
    with caplog.at_level(logging.WARNING, logger="sitelens.reconstruct.pipeline"):
        reconstruct(built / "photos", m, OPTS)
    said = [r.getMessage() for r in caplog.records if "add-photos added" in r.getMessage()]
    assert len(said) == 1 and "1 photo that" in said[0] and str(FIX / "11.jpg") in said[0], said
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sitelens.reconstruct.pipeline"):   # nothing added now
        reconstruct(built / "photos", m, OPTS)
    assert "add-photos added" not in caplog.text


def test_unreadable_photos_apart_are_apart_and_one_given_twice_is_one(tmp_path, monkeypatch):
    """Two other corrupt files given by one relative name (from two folders) are two photos (the
    path string as given merged them); one corrupt file given twice in a batch, or with a byte
    copy, is one; a photo reconstruct refused for its name (not UTF-8), renamed as it was told and
    added, leaves no entry behind (its entry named no file it could be known again by)."""
    photos = _photos(tmp_path / "photos")
    odd = Path(os.fsdecode(os.fsencode(photos) + b"/caf\xe9.jpg"))
    shutil.copy(FIX / "11.jpg", odd)
    m = tmp_path / "m"
    reconstruct(photos, m, OPTS)

    assert _counted(m) == (7, ["caf\\xe9.jpg"])
    renamed = photos / "cafe.jpg"
    os.rename(odd, renamed)
    assert [a["image"] for a in add_photos(m, [renamed]).report["added"]] == ["cafe.jpg"]
    assert _counted(m) == (7, [])
    elsewhere = tmp_path / "markers.jpg"           # a photo of another place, tried again each time
    shutil.copy(Path(FIX).parent / "aruco" / "singlemarkersoriginal.jpg", elsewhere)
    for d, n in (("a", 3000), ("b", 4000)):
        (tmp_path / d).mkdir()
        (tmp_path / d / "DJI_0001.JPG").write_bytes((FIX / "10.jpg").read_bytes()[:n])
    monkeypatch.chdir(tmp_path / "a")
    add_photos(m, [Path("DJI_0001.JPG"), elsewhere])
    monkeypatch.chdir(tmp_path / "b")
    add_photos(m, [Path("DJI_0001.JPG"), elsewhere])
    assert _counted(m) == (10, ["DJI_0001.JPG", "DJI_0001.JPG"])
    shutil.copy(tmp_path / "a" / "DJI_0001.JPG", tmp_path / "copy.JPG")
    r = add_photos(m, [tmp_path / "a" / "DJI_0001.JPG", tmp_path / "a" / "DJI_0001.JPG", tmp_path / "copy.JPG",
                       elsewhere]).report
    assert sum("given twice" in a["reason"] for a in r["not_added"]) == 2
    assert _counted(m) == (10, sorted(["DJI_0001.JPG", str(tmp_path / "a" / "DJI_0001.JPG")]))


def test_a_photo_that_did_not_register_given_again_with_a_bad_mask_is_one_photo(tmp_path):
    """Its old entry stayed beside the refusal (12.jpg listed twice, 7 photos counted for 6);
    given once more with a good mask, it is still one photo."""
    photos = _photos(tmp_path / "photos", ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "12.jpg"])
    m = tmp_path / "m"
    first = reconstruct(photos, m, OPTS)
    assert [u["image"] for u in first.report["unregistered"]] == ["12.jpg"], first.report["unregistered"]
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.new("L", (320, 240), 255).save(masks / "12.jpg.png")            # not the photo's size
    Image.new("L", (640, 480), 255).save(masks / "09.jpg.png")

    def listed():
        r = json.loads((m / "report.json").read_text())
        assert r["images_total"] == r["images_registered"] + len(r["unregistered"]), r
        return r["images_total"], [Path(u["image"]).name for u in r["unregistered"]]

    add_photos(m, [FIX / "09.jpg", photos / "12.jpg"], mask_dir=masks)
    total, names = listed()
    assert total == 6 and names.count("12.jpg") <= 1, (total, names)
    Image.new("L", (640, 480), 255).save(masks / "12.jpg.png")
    add_photos(m, [photos / "12.jpg"], mask_dir=masks)
    total, names = listed()
    assert total == 6 and names.count("12.jpg") <= 1, (total, names)
