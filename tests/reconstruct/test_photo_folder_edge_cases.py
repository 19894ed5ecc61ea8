"""Bad input found by a second bad-input campaign: photo names, odd folder entries, two runs
at once, masks in the photo folder, old models, read-only model files."""
from __future__ import annotations

import json
import logging
import os
import shutil
import stat
from pathlib import Path

import pytest
from PIL import Image

from sitelens.errors import InputError
from sitelens.outdir import folder_lock, replace_dir, work_dir
from sitelens.reconstruct import sfm
from testutil import add_photos   # one thread: the same model every run
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import scan_photos

from testutil import FIRST6 as FIRST
from testutil import PHOTOS_SMALL as FIX
from testutil import copy_model as _copy
from testutil import one_model_opts, photos_folder

OPTS = one_model_opts()                 # the same model every run


def _photos(folder: Path, names=FIRST) -> Path:
    return photos_folder(folder, names, FIX)


def test_three_new_photos_of_one_name_each_get_a_name_of_their_own(model6, tmp_path):
    """x.jpg from three folders: the third took the second's name and was lost from the report."""
    m = _copy(model6, tmp_path / "m")
    given = []
    for d, src in (("a", "11.jpg"), ("b", "12.jpg"), ("c", "05.jpg")):
        (tmp_path / d).mkdir()
        with Image.open(FIX / src) as im:           # re-encoded: not a byte copy of a model photo
            im.save(tmp_path / d / "x.jpg", quality=90, exif=im.info["exif"])
        given.append(tmp_path / d / "x.jpg")
    r = add_photos(m, given).report
    files = {a["file"] for a in r["added"]} | {a.get("file") for a in r["not_added"]}
    assert files == {str(g) for g in given}, r                  # every one added or listed
    names = [a["image"] for a in r["added"]] + [a["image"] for a in r["not_added"]]
    assert len(set(names)) == 3 and "x.jpg" in names


def test_a_second_run_into_a_folder_being_written_is_refused_at_once(model6, tmp_path):
    m = _copy(model6, tmp_path / "m")
    before = (m / "report.json").read_text()
    with folder_lock(m):                                           # another run holds it
        with pytest.raises(InputError, match="another sitelens run is writing this folder now"):
            add_photos(m, [FIX / "11.jpg"])
        with pytest.raises(InputError, match="another sitelens run is writing this folder now"):
            reconstruct(FIX, m, OPTS)
        assert (m.parent / ".m.lock").exists()
    assert (m / "report.json").read_text() == before and not (m.parent / ".m.lock").exists()


def test_names_that_are_not_utf8_are_listed_not_a_traceback(model6, tmp_path):
    photos = _photos(tmp_path / "photos", FIRST[:3])
    bad = os.fsdecode(b"\xff\xfe05.jpg")
    shutil.copy(FIX / "11.jpg", photos / bad)
    scan = scan_photos(photos)
    assert sorted(scan.names) == FIRST[:3]
    assert scan.rejected == (("\\xff\\xfe05.jpg", "its name is not valid UTF-8, which COLMAP needs: rename it"),)
    m = _copy(model6, tmp_path / "m")
    with pytest.raises(InputError, match=r"\\xff\\xfe05\.jpg: its name is not valid UTF-8"):
        add_photos(m, [photos / bad])


def test_odd_entries_in_the_photo_folder_are_listed(tmp_path):
    """A broken link and a FIFO were dropped without a word; a link to the --out model made
    its thumbnails photos; with --masks the photo folder itself, the masks were photos."""
    photos = _photos(tmp_path / "photos", FIRST[:3])
    (photos / "13.jpg").symlink_to(tmp_path / "gone.jpg")
    os.mkfifo(photos / "14.jpg")
    (tmp_path / "model" / "thumbs").mkdir(parents=True)
    shutil.copy(FIX / "11.jpg", tmp_path / "model" / "thumbs" / "11.jpg.jpg")
    (photos / "prev").symlink_to(tmp_path / "model")
    for n in FIRST[:2]:
        Image.new("L", (640, 480), 255).save(photos / f"{n}.png")          # COLMAP-style masks, here
    scan = scan_photos(photos, mask_dir=photos, out_dir=tmp_path / "model")
    assert sorted(scan.names) == FIRST[:3] and sorted(n for n, _ in scan.masks) == FIRST[:2]
    ignored = dict(scan.ignored)
    assert ignored["13.jpg"] == "a broken link" and ignored["14.jpg"] == "not a regular file"
    assert ignored["prev/"].startswith("the --out model folder")


def test_a_photo_that_cannot_be_read_is_listed_and_the_run_goes_on(tmp_path, monkeypatch):
    photos = _photos(tmp_path / "photos", FIRST[:3])
    real = sfm.photo_digests

    def sha1(path):
        if Path(path).name == "06.jpg":
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)
    monkeypatch.setattr(sfm, "photo_digests", sha1)
    scan = scan_photos(photos)
    assert sorted(scan.names) == ["05.jpg", "07.jpg"]
    assert scan.rejected == (("06.jpg", "cannot be read (Permission denied)"),)


def test_a_truncated_mask_is_refused_naming_it(tmp_path):
    photos = _photos(tmp_path / "photos", FIRST[:3])
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.new("L", (640, 480), 255).save(masks / "05.jpg.png")
    data = (masks / "05.jpg.png").read_bytes()
    Image.effect_noise((640, 480), 60).save(masks / "06.jpg.png")
    noisy = (masks / "06.jpg.png").read_bytes()
    (masks / "06.jpg.png").write_bytes(noisy[:len(noisy) // 2])
    assert data
    with pytest.raises(InputError, match=r"06\.jpg\.png: not a readable mask image"):
        scan_photos(photos, mask_dir=masks)


def test_an_old_model_without_photo_digests_still_knows_its_photos_by_their_bytes(model6, tmp_path):
    m = _copy(model6, tmp_path / "m")
    rep = json.loads((m / "report.json").read_text())
    del rep["photo_sha1"]                                          # as written before that key
    (m / "report.json").write_text(json.dumps(rep))
    shutil.copy(FIX / "05.jpg", tmp_path / "copy_of_05.jpg")
    with pytest.raises(InputError, match=r"copy_of_05\.jpg: already in the model as 05\.jpg"):
        add_photos(m, [tmp_path / "copy_of_05.jpg"])


def test_read_only_files_in_a_model_do_not_stop_add_photos(model6, tmp_path):
    m = _copy(model6, tmp_path / "m")
    for n in ("database.db", "points.ply", "points.las", "report.json"):
        (m / n).chmod(0o444)
    r = add_photos(m, [FIX / "11.jpg"]).report
    assert [a["image"] for a in r["added"]] == ["11.jpg"]
    assert all((m / n).stat().st_mode & stat.S_IWUSR for n in ("database.db", "points.ply", "points.las"))


def test_a_previous_folder_that_cannot_be_removed_is_named(tmp_path, monkeypatch, caplog):
    final = tmp_path / "out"
    final.mkdir()
    work = work_dir(final)
    monkeypatch.setattr(shutil, "rmtree", lambda *a, **k: None)     # e.g. files another user owns
    with caplog.at_level(logging.WARNING):
        replace_dir(work, final)
    left = [p for p in tmp_path.iterdir() if p.name.startswith(".out.old-")]
    assert len(left) == 1 and f"it is left as {left[0]} (remove it by hand)" in caplog.text


@pytest.mark.parametrize("mode", ["I;16", "F"])
def test_thumbnails_of_deep_photos_show_the_picture(tmp_path, mode):
    """A 16-bit PNG's thumbnail was all white, a float TIFF's all black."""
    import numpy as np

    from sitelens.reconstruct.export import write_thumbnail
    with Image.open(FIX / "05.jpg") as im:
        grey = np.asarray(im.convert("L"), dtype=np.float64)
    if mode == "I;16":
        src = tmp_path / "deep.png"
        Image.fromarray((grey * 257).astype(np.uint16)).save(src)
    else:
        src = tmp_path / "deep.tif"
        Image.fromarray((grey / 255).astype(np.float32)).save(src)
    with Image.open(src) as im:
        assert im.mode == mode
    write_thumbnail(src, tmp_path / "t.jpg")
    with Image.open(tmp_path / "t.jpg") as t:
        small = np.asarray(t.convert("L"), dtype=np.float64)
        ref = np.asarray(Image.fromarray(grey.astype(np.uint8)).resize(t.size), dtype=np.float64)
    assert 20 < small.std() and abs(small.mean() - ref.mean()) < 0.2 * ref.mean() + 5


def test_a_mask_that_masks_by_transparency_is_refused(tmp_path):
    """COLMAP reads a mask's colour: white with alpha 0 masked nothing, and the photo counted as
    masked. An opaque RGBA mask is fine."""
    import numpy as np
    photos = _photos(tmp_path / "photos", FIRST[:3])
    masks = tmp_path / "masks"
    masks.mkdir()
    rgba = np.full((480, 640, 4), 255, np.uint8)
    Image.fromarray(rgba).save(masks / "05.jpg.png")
    assert dict(scan_photos(photos, mask_dir=masks).masks) == {"05.jpg": masks / "05.jpg.png"}
    rgba[:60, :, 3] = 0
    Image.fromarray(rgba).save(masks / "05.jpg.png")
    with pytest.raises(InputError, match=r"05\.jpg\.png: the mask has transparent pixels"):
        scan_photos(photos, mask_dir=masks)


def test_a_photo_without_exif_gets_its_focal_freed_not_its_neighbour_lost(tmp_path):
    """One photo of eight without EXIF (saved as PNG): COLMAP held its guessed focal (1.2 × 640
    = 768 px against the phone's 622 px) from the initial pair on, and the photo after it,
    linked through it alone, was lost (7/8). Its camera's focal is freed after mapping and the
    rest mapped again: 8/8, that focal within 10 % of the phone's."""
    d = photos_folder(tmp_path / "p", FIRST, FIX)
    Image.open(FIX / "11.jpg").save(d / "eleven.png")          # the same picture, no EXIF
    (d / "sub").mkdir()
    shutil.copy(FIX / "12.jpg", d / "sub" / "12.jpg")
    r = reconstruct(d, tmp_path / "m", one_model_opts()).report
    assert r["images_registered"] == 8 and not r["unregistered"] and not r["refine_focal"]
    import pycolmap
    rec = pycolmap.Reconstruction(str(tmp_path / "m" / "sparse"))
    cam = {rec.images[i].name: rec.cameras[rec.images[i].camera_id] for i in rec.reg_image_ids()}
    phone, png = cam["05.jpg"].focal_length, cam["eleven.png"].focal_length
    assert phone == pytest.approx(622.2, abs=0.5)               # held to its EXIF focal
    assert png == pytest.approx(phone, rel=0.10) and png != pytest.approx(768.0, abs=1.0)


def test_a_freed_focal_that_comes_out_bogus_leaves_the_guess(tmp_path, monkeypatch):
    """Too few observations to tell a focal: the adjustment's intrinsics, judged implausible
    by COLMAP's test, are not kept; the model is the one mapped with the guess."""
    import pycolmap
    d = photos_folder(tmp_path / "p", FIRST, FIX)
    Image.open(FIX / "11.jpg").save(d / "eleven.png")
    monkeypatch.setattr(pycolmap.Camera, "has_bogus_params", lambda self, *a: True)
    r = reconstruct(d, tmp_path / "m", one_model_opts()).report
    rec = pycolmap.Reconstruction(str(tmp_path / "m" / "sparse"))
    cam = {rec.images[i].name: rec.cameras[rec.images[i].camera_id] for i in rec.reg_image_ids()}
    assert "eleven.png" in cam and cam["eleven.png"].focal_length == pytest.approx(768.0)
    assert r["images_registered"] == len(cam)


def test_one_picture_with_other_exif_is_one_photo(tmp_path):
    """A copy whose EXIF was edited (re-geotagged: other bytes, the same picture) was a second
    photo: two cameras at one spot, whose zero-baseline matches doubled the points (Lund 05–09:
    193 against 83). It is left out as a copy; of the two, the one with a GPS fix is kept
    whatever its name. A re-encoded picture (other image data) stays a photo of its own."""
    import piexif

    photos = _photos(tmp_path / "photos", ["05.jpg", "06.jpg", "07.jpg", "08.jpg"])
    e = piexif.load(str(FIX / "07.jpg"))
    e["GPS"] = {}
    (photos / "7.jpg").write_bytes((FIX / "07.jpg").read_bytes())     # a shorter name, without the fix
    piexif.insert(piexif.dump(e), str(photos / "7.jpg"))
    with Image.open(FIX / "06.jpg") as im:
        im.save(photos / "06_reencoded.jpg", quality=80, exif=im.info["exif"])
    scan = scan_photos(photos)
    assert sorted(scan.files) == ["05.jpg", "06.jpg", "06_reencoded.jpg", "07.jpg", "08.jpg"]
    assert dict(scan.ignored)["7.jpg"] == "the same picture as 07.jpg, with other metadata (EXIF)"
    assert sfm.picture_sha1((photos / "7.jpg").read_bytes()) == sfm.picture_sha1((FIX / "07.jpg").read_bytes())
    assert sfm.picture_sha1(b"not a jpeg") is None and sfm.picture_sha1(b"\xff\xd8\xff\xe1\x00") is None


def test_the_copy_kept_of_one_picture_is_one_sitelens_can_take_with_the_pictures_mask(tmp_path):
    """The copy with the GPS fix was kept even where COLMAP cannot take its name (not UTF-8), and
    then refused: the picture was lost though a usable copy was there. The copy kept takes the
    picture's mask where only the copy left out has one (it was lost without a word)."""
    import piexif

    def without_gps(src: Path, dst: Path) -> Path:
        e = piexif.load(str(src))
        e["GPS"] = {}
        dst.write_bytes(src.read_bytes())
        piexif.insert(piexif.dump(e), str(dst))
        return dst

    photos = _photos(tmp_path / "photos", ["06.jpg", "07.jpg"])
    without_gps(FIX / "05.jpg", photos / "05.jpg")
    shutil.copy(FIX / "05.jpg", Path(os.fsdecode(os.fsencode(photos) + b"/\xe905.jpg")))   # with the fix
    scan = scan_photos(photos)
    assert sorted(scan.files) == ["05.jpg", "06.jpg", "07.jpg"] and len(scan.rejected) == 1, scan
    # an ODM mask beside the copy without the fix; the copy with it (a longer name) is kept
    shutil.copy(FIX / "05.jpg", photos / "05_geotagged.jpg")
    os.unlink(os.fsencode(photos) + b"/\xe905.jpg")
    Image.new("L", (640, 480), 255).save(photos / "05_mask.png")
    scan = scan_photos(photos)
    assert sorted(scan.files) == ["05_geotagged.jpg", "06.jpg", "07.jpg"]
    assert dict(scan.masks) == {"05_geotagged.jpg": photos / "05_mask.png"}, scan.masks


def test_add_photos_says_a_pipe_is_no_regular_file(model6, tmp_path):
    """A FIFO given as a photo was reported as "no such file"."""
    m = _copy(model6, tmp_path / "m")
    os.mkfifo(tmp_path / "cam.jpg")
    with pytest.raises(InputError, match=r"cam\.jpg: not a regular file \(a pipe or device\)"):
        add_photos(m, [tmp_path / "cam.jpg"])
    with pytest.raises(InputError, match=r"gone\.jpg: no such file"):
        add_photos(m, [tmp_path / "gone.jpg"])
