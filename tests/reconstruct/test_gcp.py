"""gcp.json format and errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.reconstruct.gcp import check_images, load_gcp


def _write(tmp_path, doc) -> object:
    p = tmp_path / "gcp.json"
    p.write_text(json.dumps(doc))
    return p


def test_enu_and_wgs84_forms(tmp_path):
    g = load_gcp(_write(tmp_path, {"crs": "enu", "origin": {"lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30},
                                   "points": [{"name": "A", "enu_m": [1, 2, 3],
                                               "observations": [{"image": "a.jpg", "px": [10.5, 20]}]}]}))
    assert g.points[0].name == "A" and np.allclose(g.points[0].world_enu_m, [1, 2, 3])
    assert g.points[0].observations == (("a.jpg", (10.5, 20.0)),)
    g = load_gcp(_write(tmp_path, {"crs": "wgs84", "points": [
        {"name": "A", "lat_deg": 55.7, "lon_deg": 13.2, "alt_m": 30, "observations": []},
        {"name": "B", "lat_deg": 55.701, "lon_deg": 13.2, "alt_m": 30, "observations": []}]}))
    d = np.linalg.norm(g.points[0].world_enu_m - g.points[1].world_enu_m)
    assert d == pytest.approx(111.34, abs=0.1)


@pytest.mark.parametrize("doc, match", [
    ({"crs": "utm", "points": []}, "crs"),
    ({"crs": "enu", "points": [{"name": "A", "enu_m": [1, 2], "observations": []}],
      "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3}}, "enu_m"),
    ({"crs": "enu", "points": [{"name": "A", "enu_m": [1, 2, 3], "observations": []}]}, "origin"),
    ({"crs": "wgs84", "points": [{"name": "A", "lat_deg": "x", "lon_deg": 2, "alt_m": 3, "observations": []}]},
     "lat_deg"),
    ({"crs": "enu", "extra": 1, "points": []}, "unknown keys"),
])
def test_bad_files_name_the_field(tmp_path, doc, match):
    with pytest.raises(FormatError, match=match):
        load_gcp(_write(tmp_path, doc))


def test_unknown_photo_and_missing_file(tmp_path):
    g = load_gcp(_write(tmp_path, {"crs": "enu", "origin": {"lat_deg": 1, "lon_deg": 2, "alt_m": 3}, "points": [
        {"name": "A", "enu_m": [1, 2, 3], "observations": [{"image": "ghost.jpg", "px": [1, 2]}]}]}))
    with pytest.raises(InputError, match="ghost.jpg"):
        check_images(g, {"a.jpg"})
    with pytest.raises(InputError, match="no such"):
        load_gcp(tmp_path / "none.json")
