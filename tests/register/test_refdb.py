"""The reference database: build from a site, cache hit, invalidation, per-reference feature cache."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.errors import SiteError
from sitelens.register.features import FeatureConf, localize_features
from sitelens.register.refdb import ReferenceDB, extract_reference_features
from sitelens.site import Site
from sitelens.store import ReferenceRow

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "features"
H_LUND = [[0.02, 0, 0], [0, -0.02, 9.6], [0, 0, 1]]
H_BERLIN = [[0.02, 0, 30.0], [0, -0.02, 9.6], [0, 0, 1]]
CONF = FeatureConf(ref_n_features=1500)


def add_reference(site: Site, ref_id: str, src: Path, H: list[list[float]]) -> None:
    dst = site.references_dir() / f"{ref_id}.jpg"
    shutil.copyfile(src, dst)
    img = cv2.imread(str(dst))
    with site.store.session() as s:
        s.add(ReferenceRow(id=ref_id, image=f"references/{ref_id}.jpg", width=img.shape[1], height=img.shape[0],
                           H_drawing_from_ref=H, pairs=[], residuals_cm=[]))


@pytest.fixture()
def site(tmp_path: Path) -> Site:
    s = Site.init(tmp_path / "site", np.full((480, 2000, 3), 255, np.uint8), px_per_m=50.0)
    add_reference(s, "lund", FIX / "lund_05_640.jpg", H_LUND)
    add_reference(s, "berlin", FIX / "berlin_01_640.jpg", H_BERLIN)
    yield s
    s.close()


def test_build_then_cache_hit(site: Site) -> None:
    db = ReferenceDB.build(site, CONF)
    assert not db.from_cache and db.extracted == ("berlin", "lund")
    assert db.ids == ("berlin", "lund") and db.n_descriptors > 1000
    assert set(np.unique(db.ref_of)) == {0, 1}
    npz = site.cache_path(f"refdb-{CONF.name}.npz")
    assert npz.is_file() and npz.with_suffix(".flann").is_file()
    mtime = npz.stat().st_mtime_ns

    again = ReferenceDB.build(site, CONF)
    assert again.from_cache and again.extracted == ()
    assert npz.stat().st_mtime_ns == mtime            # nothing rewritten
    np.testing.assert_array_equal(again.descriptors, db.descriptors)
    np.testing.assert_array_equal(again.ref_of, db.ref_of)
    np.testing.assert_allclose(again.H_drawing_from_ref, db.H_drawing_from_ref)
    # the loaded FLANN index answers like the one that was built
    q = db.descriptors[::7]
    i1, _ = db.knn(q, 2, 64)
    i2, _ = again.knn(q, 2, 64)
    assert (i1[:, 0] == i2[:, 0]).mean() > 0.99
    assert (i2[:, 0] == np.arange(0, db.n_descriptors, 7)).mean() > 0.95   # a descriptor finds itself


def test_changed_h_rebuilds_without_reextracting(site: Site) -> None:
    ReferenceDB.build(site, CONF)
    with site.store.session() as s:
        s.get(ReferenceRow, "berlin").H_drawing_from_ref = [[0.02, 0, 40.0], [0, -0.02, 9.6], [0, 0, 1]]
    db = ReferenceDB.build(site, CONF)
    assert not db.from_cache and db.extracted == ()
    assert db.H_drawing_from_ref[db.ids.index("berlin"), 0, 2] == pytest.approx(40.0)


def test_changed_image_reextracts_only_that_reference(site: Site) -> None:
    ReferenceDB.build(site, CONF)
    p = site.references_dir() / "lund.jpg"
    img = cv2.imread(str(p))
    cv2.imwrite(str(p), cv2.GaussianBlur(img, (5, 5), 0))    # same size, new content
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    db = ReferenceDB.build(site, CONF)
    assert not db.from_cache and db.extracted == ("lund",)


def test_added_reference_and_other_settings(site: Site) -> None:
    ReferenceDB.build(site, CONF)
    add_reference(site, "lund2", FIX / "lund_05_640.jpg", [[0.02, 0, 60.0], [0, -0.02, 9.6], [0, 0, 1]])
    db = ReferenceDB.build(site, CONF)
    assert db.extracted == ("lund2",) and db.n_references == 3
    other = FeatureConf(ref_n_features=500)
    db2 = ReferenceDB.build(site, other)
    assert not db2.from_cache and len(db2.extracted) == 3      # other settings never read the old cache
    assert db2.n_descriptors <= 3 * 500
    assert site.cache_path(f"refdb-{other.name}.npz").is_file()


def test_corrupt_flann_file_is_rebuilt_from_descriptors(site: Site, tmp_path: Path) -> None:
    ReferenceDB.build(site, CONF)
    site.cache_path(f"refdb-{CONF.name}.flann").write_bytes(b"not an index")
    db = ReferenceDB.build(site, CONF)
    assert db.from_cache and db.index is not None
    frame = cv2.warpPerspective(cv2.imread(str(FIX / "lund_05_640.jpg")),
                                np.array([[1.5, 0, 50], [0, 1.5, -40], [0, 0, 1.0]]), (1280, 720))
    reg = localize_features(frame, db, name="f")
    assert reg.ok and reg.references[0] == "lund"


def test_extract_reference_features(site: Site) -> None:
    path = extract_reference_features(site, "lund", CONF)
    assert path.is_file() and path.parent.name == f"features-{CONF.name}"
    db = ReferenceDB.build(site, CONF)
    assert db.extracted == ("berlin",)                      # lund's features were already cached
    with pytest.raises(SiteError, match="nope"):
        extract_reference_features(site, "nope", CONF)


def test_missing_reference_image_names_the_file(site: Site) -> None:
    (site.references_dir() / "berlin.jpg").unlink()
    with pytest.raises(SiteError, match="berlin.jpg"):
        ReferenceDB.build(site, CONF)


def test_footprints_and_references_near() -> None:
    img = cv2.imread(str(FIX / "lund_05_640.jpg"))
    db = ReferenceDB.from_arrays(["a", "b"], [img, img], [np.array(H_LUND), np.array(H_BERLIN)],
                                 FeatureConf(ref_n_features=200))
    fp = db.footprints_drawing_m()
    # the image's outer corners, half a pixel (1 cm here) beyond its corner pixels' centres
    np.testing.assert_allclose(fp[0], [[-0.01, 9.61], [12.79, 9.61], [12.79, 0.01], [-0.01, 0.01]], atol=1e-9)
    assert db.references_near((5.0, 5.0), 0.5).tolist() == [0]          # inside a
    assert db.references_near((14.0, 5.0), 1.5).tolist() == [0]         # 1.2 m right of a
    assert db.references_near((14.0, 5.0), 1.0).tolist() == []
    assert db.references_near((21.4, 5.0), 10.0).tolist() == [0, 1]


def test_site_without_references(tmp_path: Path) -> None:
    s = Site.init(tmp_path / "empty", np.full((100, 100, 3), 255, np.uint8), px_per_m=50.0)
    try:
        db = ReferenceDB.build(s, CONF)
        assert db.n_references == 0 and db.index is None
        again = ReferenceDB.build(s, CONF)
        assert again.from_cache and again.n_references == 0
        frame = cv2.imread(str(FIX / "lund_05_640.jpg"))
        assert localize_features(frame, again, name="f").status == "no_candidates"
    finally:
        s.close()
