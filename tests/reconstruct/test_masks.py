"""Masks: ODM's NAME_mask.EXT beside a photo and COLMAP's --masks DIR/PHOTO.png keep SIFT out of
the black part; a mask of the wrong size or a mask folder that masks nothing is refused."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from sitelens.cli import main
from sitelens.errors import InputError
from testutil import add_photos   # one thread: the same model every run
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"
OPTS = SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1)   # one thread: the same model every run


def _right_half_black(path: Path, size: tuple[int, int]) -> Path:
    m = np.full((size[1], size[0]), 255, np.uint8)
    m[:, size[0] // 2:] = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(m).save(path)
    return path


def _keypoints_x(model: Path, name: str) -> np.ndarray:
    db = pycolmap.Database.open(str(model / "database.db"))
    try:
        img = next(i for i in db.read_all_images() if i.name == name)
        return np.asarray(db.read_keypoints(img.image_id))[:, 0]
    finally:
        db.close()


def _photos(tmp_path: Path, names: list[str], sub: str = "") -> Path:
    d = tmp_path / "photos"
    (d / sub).mkdir(parents=True)
    for n in names:
        shutil.copy(FIX / n, d / sub / n)
    return d


@pytest.fixture(scope="module")
def odm_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("masks")
    photos = _photos(root, ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "09.jpg", "10.jpg"])
    w, h = Image.open(photos / "07.jpg").size
    _right_half_black(photos / "07_mask.png", (w, h))
    res = reconstruct(photos, root / "model", OPTS)
    return root, res, (w, h)


def test_an_odm_mask_beside_a_photo_keeps_features_out_and_is_no_photo(odm_model):
    root, res, (w, h) = odm_model
    rep = res.report
    assert rep["masked_photos"] == ["07.jpg"]
    assert rep["images_total"] == 6 and rep["images_registered"] >= 5
    assert not any("mask" in u["image"] for u in rep["unregistered"])
    assert not any("mask" in f["file"] for f in rep["ignored_files"])
    x7, x5 = _keypoints_x(root / "model", "07.jpg"), _keypoints_x(root / "model", "05.jpg")
    assert len(x7) > 200 and x7.max() < w / 2           # none in the black half
    assert x5.max() > w / 2                             # an unmasked photo has features there
    assert (root / "model" / "masks" / "07.jpg.png").exists()
    for link in (root / "model" / "masks").glob("*.png"):   # the unmasked photos' white masks resolve too
        assert link.exists(), link


def test_colmap_style_masks_folder_follows_the_photos_subfolders(tmp_path, monkeypatch):
    photos = _photos(tmp_path, ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "09.jpg", "10.jpg"], sub="day1")
    w, h = Image.open(photos / "day1" / "07.jpg").size
    _right_half_black(tmp_path / "masks" / "day1" / "07.jpg.png", (w, h))
    monkeypatch.chdir(tmp_path)            # a relative model folder, as from the command line
    res = reconstruct(Path("photos"), Path("out/model"), OPTS, mask_dir=Path("masks"))
    assert res.report["masked_photos"] == ["day1/07.jpg"] and res.report["images_registered"] >= 5
    assert (tmp_path / "out" / "model" / "masks" / "day1" / "05.jpg.png").exists()
    assert _keypoints_x(tmp_path / "out" / "model", "day1/07.jpg").max() < w / 2


def test_bad_masks_are_refused_naming_the_file_and_nothing_is_written(tmp_path, capsys):
    photos = _photos(tmp_path, ["05.jpg", "06.jpg", "07.jpg"])
    _right_half_black(photos / "06_mask.png", (320, 240))          # half the photo's size
    with pytest.raises(InputError, match=r"06_mask\.png: mask is 320x240 px, its photo 06\.jpg is 640x480"):
        reconstruct(photos, tmp_path / "model", OPTS)
    assert not (tmp_path / "model").exists()
    (photos / "06_mask.png").unlink()
    (tmp_path / "masks").mkdir()
    (tmp_path / "masks" / "06.png").write_bytes(b"")               # not named PHOTO.png: masks nothing
    with pytest.raises(InputError, match=r"no mask of any photo .*05\.jpg\.png"):
        reconstruct(photos, tmp_path / "model", OPTS, mask_dir=tmp_path / "masks")
    (tmp_path / "masks" / "06.jpg.png").write_bytes(b"not a png")
    assert main(["reconstruct", str(photos), "--out", str(tmp_path / "model"), "--masks", str(tmp_path / "masks"),
                 "--max-image-size", "640"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "06.jpg.png: not a readable mask image" in err[0], err
    assert main(["reconstruct", str(photos), "--out", str(tmp_path / "model"), "--masks", str(tmp_path / "none")]) == 2
    assert "--masks" in capsys.readouterr().err and not (tmp_path / "model").exists()


def test_add_photos_uses_the_new_photos_masks(odm_model, tmp_path):
    root, _, (w, h) = odm_model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    new = tmp_path / "new"
    new.mkdir()
    for n in ("11.jpg", "12.jpg"):
        shutil.copy(FIX / n, new / n)
    _right_half_black(new / "11_mask.png", (w, h))
    _right_half_black(new / "12_mask.png", (w // 2, h))           # wrong size: 12.jpg is not added
    res = add_photos(m, [new / "11.jpg", new / "12.jpg", new / "11_mask.png"])
    r = res.report
    assert [a["image"] for a in r["added"]] == ["11.jpg"] and r["masked_photos"] == ["11.jpg"]
    reasons = {Path(a["image"]).name: a["reason"] for a in r["not_added"]}
    assert "12_mask.png: mask is 320x480 px" in reasons["12.jpg"]
    assert reasons["11_mask.png"].startswith("a mask")
    assert _keypoints_x(m, "11.jpg").max() < w / 2
    assert json.loads((m / "report.json").read_text())["images_total"] == 6 + 2   # the mask is no photo
    # given again from another folder, with a mask of the right size: the same photo, counted
    # once, its refusal gone
    (tmp_path / "again").mkdir()
    shutil.move(new / "12.jpg", tmp_path / "again" / "12.jpg")   # moved: known by its bytes
    _right_half_black(tmp_path / "again" / "12_mask.png", (w, h))
    add_photos(m, [tmp_path / "again" / "12.jpg"])
    rep = json.loads((m / "report.json").read_text())
    assert rep["images_total"] == 8 and not any("mask is" in u["reason"] for u in rep["unregistered"])


def test_add_photos_refuses_a_masks_folder_without_a_mask_of_any_new_photo(odm_model, tmp_path):
    """As reconstruct does: a --masks folder that holds no mask of any new photo is a mistake
    (the wrong folder, or masks named otherwise), said before anything is extracted; the model
    stays as it was."""
    root, _, _ = odm_model
    m = tmp_path / "model"
    shutil.copytree(root / "model", m, symlinks=True)
    before = (m / "report.json").read_text()
    (tmp_path / "masks").mkdir()
    (tmp_path / "masks" / "11.png").write_bytes(b"")       # a mask named without the suffix: not 11.jpg's
    with pytest.raises(InputError, match=r"--masks .*masks: no mask of any new photo \(the mask of 11\.jpg is .*11\.jpg\.png\)"):
        add_photos(m, [FIX / "11.jpg"], mask_dir=tmp_path / "masks")
    assert (m / "report.json").read_text() == before and not list(tmp_path.glob(".model.*"))


def test_an_odm_mask_with_a_mixed_case_suffix_is_found(tmp_path):
    """05_mask.Png was neither used (only .png and .PNG were tried) nor listed (it is a mask by
    its stem, so no photo): it vanished without a word."""
    from sitelens.reconstruct.sfm import scan_photos

    for n in ("05.jpg", "06.jpg"):
        shutil.copy(FIX / n, tmp_path / n)
    w, h = Image.open(FIX / "05.jpg").size
    _right_half_black(tmp_path / "05_mask.Png", (w, h))
    scan = scan_photos(tmp_path)
    assert dict(scan.masks).keys() == {"05.jpg"} and dict(scan.masks)["05.jpg"].name == "05_mask.Png"
    assert scan.names == ("05.jpg", "06.jpg") and not scan.ignored
