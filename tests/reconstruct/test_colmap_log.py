"""Progress bars read from COLMAP's log: parsing, and a real extraction and matching moving them."""
from __future__ import annotations

import io
import shutil
from pathlib import Path

import pycolmap
import pytest

from sitelens.reconstruct import sfm
from sitelens.reconstruct.colmap_log import colmap_progress, extraction_step, matching_step

PHOTOS = Path(__file__).resolve().parents[1] / "fixtures" / "photos_small"


def test_log_lines_are_read_as_steps():
    assert extraction_step("I20261213 feature_extraction.cc:270] Processed file [3/29]") == (1, 0)
    assert extraction_step("I20261213 feature_extraction.cc:273]   Name:            01.jpg") is None
    assert matching_step("I2026 pairing.cc:938] Processing block [2/5]") == (1, 5)
    assert matching_step("I2026 pairing.cc:712] Processing image [7/12]") == (6, 12)
    assert matching_step("I2026 pairing.cc:214] Processing block [2/4, 3/4]") == (6, 16)
    assert matching_step("I2026 pairing.cc:214] Processing block [1/1, 1/1]") == (0, 1)
    assert matching_step("I2026 feature_matching.cc:218] in 0.133s") is None


def _glog_state():
    L = pycolmap.logging
    return L.minloglevel, L.logtostderr, L.alsologtostderr, L.stderrthreshold


def _small_set(tmp_path: Path, n: int = 3) -> Path:
    d = tmp_path / "photos"
    d.mkdir()
    for p in sorted(PHOTOS.glob("*.jpg"))[:n]:
        shutil.copy(p, d / p.name)
    return d


def test_extraction_and_matching_move_their_bars_and_leave_glog_as_it_was(tmp_path):
    photos = _small_set(tmp_path)
    scan = sfm.scan_photos(photos)
    db = tmp_path / "database.db"
    before = _glog_state()
    out = io.StringIO()
    opts = sfm.SfmOptions(max_num_features=1000, max_image_size=640)
    with colmap_progress("extract", kind="extract", total=len(scan.names), work=tmp_path,
                         enabled=True, file=out) as bar:
        for group in [list(scan.names)]:
            sfm._extract_group(db, photos, group, opts, None, None, scan.photos[0].width, scan.photos[0].height,
                               scan.photos[0].focal_px_or_default, "exif")
        assert _glog_state() != before          # INFO on, into the file
    assert bar.n == 3 and bar.total == 3
    assert _glog_state() == before
    assert not list(tmp_path.glob("colmap-*"))  # the log file is gone

    pairs = [(scan.names[0], scan.names[1]), (scan.names[1], scan.names[2])]
    out = io.StringIO()
    with colmap_progress("match", kind="match", total=None, work=tmp_path, enabled=True, file=out,
                         unit="block") as bar:
        po = pycolmap.ImportedPairingOptions()
        (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
        po.match_list_path = str(tmp_path / "pairs.txt")
        pycolmap.match_image_pairs(db, pairing_options=po)
    assert bar.total == 1 and bar.n == 1      # one block of pairs, as COLMAP reports it
    assert _glog_state() == before
    d = pycolmap.Database.open(str(db))
    try:
        assert d.num_matched_image_pairs() == 2
    finally:
        d.close()


def test_a_hidden_bar_leaves_glog_alone(tmp_path):
    before = _glog_state()
    with colmap_progress("extract", kind="extract", total=2, work=tmp_path, enabled=False):
        assert _glog_state() == before
    assert _glog_state() == before


def test_an_error_inside_restores_glog(tmp_path):
    before = _glog_state()
    with pytest.raises(RuntimeError):
        with colmap_progress("extract", kind="extract", total=2, work=tmp_path, enabled=True, file=io.StringIO()):
            raise RuntimeError("boom")
    assert _glog_state() == before
    with pytest.raises(ValueError, match="kind"):
        with colmap_progress("x", kind="mapping", total=1, work=tmp_path):
            pass


def test_a_second_bar_at_once_goes_without_the_log(tmp_path):
    """glog is one per process: while one bar reads it, another (another thread's run) is hidden."""
    before = _glog_state()
    with colmap_progress("a", kind="extract", total=1, work=tmp_path, enabled=True, file=io.StringIO()) as a:
        inside = _glog_state()
        with colmap_progress("b", kind="extract", total=1, work=tmp_path, enabled=True, file=io.StringIO()) as b:
            assert b.disable and not a.disable
            assert _glog_state() == inside
        assert _glog_state() == inside
    assert _glog_state() == before
    with colmap_progress("c", kind="extract", total=1, work=tmp_path, enabled=True, file=io.StringIO()) as c:
        assert not c.disable                       # the lock was given back


def test_an_interrupt_before_the_body_gives_the_lock_back(tmp_path, monkeypatch):
    """Ctrl-C while the bar sets glog up must stay a KeyboardInterrupt (not a RuntimeError from
    joining a thread never started), and later bars must still be shown."""
    import sitelens.reconstruct.colmap_log as cl

    def interrupted(self):
        raise KeyboardInterrupt
    monkeypatch.setattr(cl._Tail, "start", interrupted)
    before = _glog_state()
    with pytest.raises(KeyboardInterrupt):
        with colmap_progress("a", kind="extract", total=1, work=tmp_path, enabled=True, file=io.StringIO()):
            pass
    assert _glog_state() == before
    monkeypatch.undo()
    with colmap_progress("b", kind="extract", total=1, work=tmp_path, enabled=True, file=io.StringIO()) as b:
        assert not b.disable
