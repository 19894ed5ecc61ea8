"""Audit s15: why a photo of a separate model is out (its best verified link to the main model,
when it has one), and image names starting with "#" (a comment in COLMAP's pair lists)."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pycolmap
from PIL import Image

from sitelens.reconstruct import sfm
from sitelens.reconstruct.sfm import explain_unregistered, model_image_name


def _fake_model(names: list[str]) -> SimpleNamespace:
    """What explain_unregistered reads of a pycolmap.Reconstruction: registered image names."""
    images = {k: SimpleNamespace(name=n) for k, n in enumerate(names, 1)}
    return SimpleNamespace(images=images, reg_image_ids=lambda: list(images), num_reg_images=lambda: len(images))


def _database(path: Path, names: list[str], links: dict[tuple[str, str], int]) -> None:
    db = pycolmap.Database.open(str(path))
    try:
        cid = db.write_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[600, 320, 240, 0]))
        ids = {}
        for n in names:
            ids[n] = db.write_image(pycolmap.Image(name=n, camera_id=cid))
            db.write_keypoints(ids[n], np.random.default_rng(0).random((100, 2), dtype=np.float32) * 400)
        for (a, b), k in links.items():
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            tvg.inlier_matches = np.array([[i, i] for i in range(k)], dtype=np.uint32)
            db.write_two_view_geometry(ids[a], ids[b], tvg)
    finally:
        db.close()


def test_separate_model_names_its_best_link_to_the_main_model(tmp_path: Path):
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]
    _database(tmp_path / "db.db", names, {("a.jpg", "c.jpg"): 70, ("b.jpg", "c.jpg"): 30, ("c.jpg", "d.jpg"): 90})
    why = dict(explain_unregistered(tmp_path / "db.db", _fake_model(["a.jpg", "b.jpg"]), names,
                                    [_fake_model(["c.jpg", "d.jpg"])]))
    assert "no verified link" not in why["c.jpg"]
    assert "separate model of 2 photos" in why["c.jpg"] and "70 verified matches with a.jpg" in why["c.jpg"]
    assert "no verified link to the main model" in why["d.jpg"]        # linked to c only


def test_hash_names_are_renamed_in_the_model():
    assert model_image_name("#04.jpg") == "_#04.jpg"
    assert model_image_name("#04.jpg", {"_#04.jpg"}) == "_#04-2.jpg"
    assert model_image_name("day/#04.jpg") == "day/#04.jpg"          # the line starts "day/"
    assert model_image_name("04#.jpg") == "04#.jpg"


def test_scan_gives_hash_names_a_model_name(tmp_path: Path):
    for k, n in enumerate(("#04.jpg", "05.jpg", "06.jpg")):      # other bytes each: no copies
        Image.linear_gradient("L").rotate(30 * k).resize((320, 240)).convert("RGB").save(tmp_path / n)
    scan = sfm.scan_photos(tmp_path)
    assert scan.name_of_file["#04.jpg"] == "_#04.jpg" and scan.name_of_file["05.jpg"] == "05.jpg"


def test_pair_list_never_starts_a_line_with_hash(tmp_path: Path, monkeypatch, caplog):
    written = []

    def fake_match(db_path, *, matching_options, pairing_options, verification_options):
        written.append(Path(pairing_options.match_list_path).read_text())

    monkeypatch.setattr(pycolmap, "match_image_pairs", fake_match)
    sfm.match_pairs(tmp_path / "db.db", [("#1.jpg", "b.jpg"), ("a.jpg", "#2.jpg"), ("#1.jpg", "#2.jpg")],
                    tmp_path / "pairs.txt")
    lines = written[0].splitlines()
    assert lines == ["b.jpg #1.jpg", "a.jpg #2.jpg"]
    assert "cannot be matched" in caplog.text and not (tmp_path / "pairs.txt").exists()
