"""The extraction progress bar counts what pycolmap writes into the database, without locking it."""
from __future__ import annotations

import io
import sqlite3
import time

import pycolmap
from tqdm import tqdm

from sitelens.reconstruct import sfm


def _shown(out: io.StringIO):
    """tqdm writing to out, shown even without a terminal (the code asks disable=None)."""
    return lambda *a, **k: tqdm(*a, **(k | {"disable": False, "file": out}))


def test_rows_progress_follows_a_writer_and_never_blocks_it(tmp_path, monkeypatch):
    monkeypatch.setattr(sfm, "tqdm", _shown(io.StringIO()))
    db = tmp_path / "db.db"
    con = sqlite3.connect(db, timeout=0)        # a writer that fails at once if the bar held a lock
    con.execute("CREATE TABLE descriptors (image_id INTEGER)")
    con.execute("INSERT INTO descriptors VALUES (0)")       # there before: not counted
    con.commit()
    seen = []
    with sfm.rows_progress(db, "descriptors", 6, "extract", "img", interval_s=0.01) as bar:
        for i in range(1, 7):
            con.execute("INSERT INTO descriptors VALUES (?)", (i,))
            con.commit()
            time.sleep(0.1)
            seen.append(bar.n)
    con.close()
    assert seen == sorted(seen) and 0 < max(seen[:-1]) and seen[-1] <= 6     # it moved while writing
    assert bar.n == 6


def test_extraction_bar_counts_each_photo(tmp_path, monkeypatch):
    from pathlib import Path

    out = io.StringIO()
    monkeypatch.setattr(sfm, "tqdm", _shown(out))
    fix = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"
    scan = sfm.scan_photos(fix)
    names = list(scan.names)[:3]
    sfm.link_images(scan, tmp_path / "images", names)
    sfm.extract(tmp_path / "db.db", tmp_path / "images", scan, names,
                sfm.SfmOptions(max_num_features=500, max_image_size=320))
    assert "extract (SIFT)" in out.getvalue() and "3/3" in out.getvalue()
    db = pycolmap.Database.open(str(tmp_path / "db.db"))
    try:
        assert db.num_images() == 3
    finally:
        db.close()
