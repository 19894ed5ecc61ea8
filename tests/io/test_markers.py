"""Marker maps: parsing, round trip, and every kind of bad input named by file and field."""
import copy
import json

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.markers import MarkerMap, dictionary_names, get_dictionary, load_marker_map, marker_map_from_json

SQ = [[1.0, 2.0], [1.5, 2.0], [1.5, 1.5], [1.0, 1.5]]  # TL, TR, BR, BL on the drawing (y up)


def good() -> dict:
    return {"dictionary": "DICT_4X4_50",
            "markers": [{"id": 7, "corners_drawing_m": SQ},
                        {"id": 3, "corners_drawing_m": [[x + 2, y] for x, y in SQ]}]}


def test_parse_and_round_trip(tmp_path):
    mm = marker_map_from_json(good(), "m.json")
    assert isinstance(mm, MarkerMap)
    assert mm.dictionary == "DICT_4X4_50" and mm.ids == [3, 7]
    assert mm.corners_drawing_m[7].shape == (4, 2) and mm.corners_drawing_m[7].dtype == np.float64
    np.testing.assert_allclose(mm.corners_drawing_m[3][0], [3.0, 2.0])
    with pytest.raises(ValueError):
        mm.corners_drawing_m[7][0, 0] = 5.0  # read-only
    p = mm.save(tmp_path / "markers.json")
    back = load_marker_map(p)
    assert back.to_json() == mm.to_json()
    assert json.loads(p.read_text())["markers"][0]["id"] == 3
    assert mm.subset({7, 99}).ids == [7]
    assert mm.marker_size_m is None and "marker_size_m" not in mm.to_json()


def test_marker_size_is_kept(tmp_path):
    obj = good()
    obj["marker_size_m"] = 0.5
    mm = marker_map_from_json(obj, "m.json")
    assert mm.marker_size_m == 0.5 and mm.subset({3}).marker_size_m == 0.5
    assert load_marker_map(mm.save(tmp_path / "m.json")).to_json() == mm.to_json()


def test_rotated_marker_is_accepted():
    # A marker printed upside down on the drawing: its TL is bottom-right as seen, still clockwise.
    obj = good()
    obj["markers"][0]["corners_drawing_m"] = [SQ[2], SQ[3], SQ[0], SQ[1]]
    assert marker_map_from_json(obj, "m.json").ids == [3, 7]


def test_dictionary_names_are_opencv_ones():
    names = dictionary_names()
    assert "DICT_4X4_50" in names and "DICT_6X6_250" in names
    assert get_dictionary("DICT_6X6_250").bytesList.shape[0] == 250


def _mutate(f):
    obj = copy.deepcopy(good())
    f(obj)
    return obj


BAD = [
    ("not_object", lambda o: None, "must be a JSON object"),
    ("unknown_key", lambda o: o.update(units="m"), "unknown key(s) 'units'"),
    ("size_negative", lambda o: o.update(marker_size_m=-0.5), "marker_size_m: must be a positive number"),
    ("size_string", lambda o: o.update(marker_size_m="0.5"), "marker_size_m: must be a positive number"),
    ("size_mismatch", lambda o: o.update(marker_size_m=0.4), "markers[0].corners_drawing_m: sides average 0.5 m but marker_size_m is 0.4 m"),
    ("missing_markers", lambda o: o.pop("markers"), "missing key 'markers'"),
    ("unknown_dict", lambda o: o.update(dictionary="DICT_9X9_7"), "dictionary: unknown ArUco dictionary 'DICT_9X9_7'"),
    ("dict_not_str", lambda o: o.update(dictionary=5), "dictionary: unknown ArUco dictionary 5"),
    ("dict_not_DICT", lambda o: o.update(dictionary="CORNER_REFINE_NONE"), "unknown ArUco dictionary"),
    ("markers_not_list", lambda o: o.update(markers={}), "markers: must be a list"),
    ("empty", lambda o: o.update(markers=[]), "lists no markers"),
    ("marker_unknown_key", lambda o: o["markers"][1].update(size=0.5), "markers[1]: unknown key(s) 'size'"),
    ("marker_missing_id", lambda o: o["markers"][0].pop("id"), "markers[0]: missing key 'id'"),
    ("id_not_int", lambda o: o["markers"][0].update(id=7.0), "markers[0].id: must be an integer"),
    ("id_bool", lambda o: o["markers"][0].update(id=True), "markers[0].id: must be an integer"),
    ("id_range", lambda o: o["markers"][1].update(id=50), "markers[1].id: 50 is out of range for DICT_4X4_50 (ids 0..49)"),
    ("id_negative", lambda o: o["markers"][1].update(id=-1), "markers[1].id: -1 is out of range"),
    ("duplicate", lambda o: o["markers"][1].update(id=7), "markers[1].id: duplicate marker id 7"),
    ("three_corners", lambda o: o["markers"][0].update(corners_drawing_m=SQ[:3]), "markers[0].corners_drawing_m: must be 4 corners"),
    ("five_corners", lambda o: o["markers"][0].update(corners_drawing_m=SQ + [SQ[0]]), "got 5"),
    ("corner_not_pair", lambda o: o["markers"][0]["corners_drawing_m"].__setitem__(2, [1.0]), "corners_drawing_m[2]: must be [x, y]"),
    ("corner_string", lambda o: o["markers"][0]["corners_drawing_m"].__setitem__(1, ["1", 2]), "corners_drawing_m[1]"),
    ("nan", lambda o: o["markers"][0]["corners_drawing_m"].__setitem__(1, [float("nan"), 2.0]), "NaN or infinite"),
    ("inf", lambda o: o["markers"][0]["corners_drawing_m"].__setitem__(1, [float("inf"), 2.0]), "NaN or infinite"),
    ("coincident", lambda o: o["markers"][0].update(corners_drawing_m=[[1, 1]] * 4), "coincide"),
    ("repeated_corner", lambda o: o["markers"][0].update(corners_drawing_m=[SQ[0], SQ[0], SQ[2], SQ[3]]), "consecutive corners coincide"),
    ("collinear", lambda o: o["markers"][0].update(corners_drawing_m=[[0, 0], [1, 0], [2, 0], [3, 0]]), "collinear"),
    ("self_intersecting", lambda o: o["markers"][0].update(corners_drawing_m=[SQ[0], SQ[2], SQ[1], SQ[3]]), "self-intersecting"),
    ("non_convex", lambda o: o["markers"][0].update(corners_drawing_m=[[1.0, 2.0], [1.5, 2.0], [1.2, 1.8], [1.0, 1.5]]), "non-convex"),
    ("counter_clockwise", lambda o: o["markers"][0].update(corners_drawing_m=SQ[::-1]), "counter-clockwise"),
]


@pytest.mark.parametrize("case,mutate,message", BAD, ids=[b[0] for b in BAD])
def test_bad_input_names_source_and_field(case, mutate, message):
    obj = None if case == "not_object" else _mutate(mutate)
    with pytest.raises(InputError) as e:
        marker_map_from_json(obj, "site/markers.json")
    text = str(e.value)
    assert text.startswith("site/markers.json: "), text
    assert message in text, text


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.json"
    with pytest.raises(FormatError, match="nope.json: cannot read"):
        load_marker_map(missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{\"dictionary\": ")
    with pytest.raises(FormatError, match="bad.json: not valid JSON"):
        load_marker_map(bad)
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps(good()).replace("1.5, 2.0]", "NaN, 2.0]", 1))
    with pytest.raises(InputError, match=r"nan.json: markers\[0\].corners_drawing_m: NaN"):
        load_marker_map(nan)


@pytest.mark.parametrize("set_big, msg", [
    (lambda o: o["markers"][0]["corners_drawing_m"].__setitem__(1, [10 ** 400, 2.0]),
     r"m\.json: markers\[0\]\.corners_drawing_m\[1\]: a coordinate is beyond float range"),
    (lambda o: o.update(marker_size_m=10 ** 400), r"m\.json: marker_size_m: must be a positive number"),
], ids=["corner", "size"])
def test_integer_beyond_float_range_is_a_named_input_error(set_big, msg):
    with pytest.raises(InputError, match=msg) as e:
        marker_map_from_json(_mutate(set_big), "m.json")
    assert "\n" not in str(e.value)


def test_marker_file_with_a_huge_corner_is_refused_by_the_cli(tmp_path, blank_drawing, capsys):
    from sitelens.cli import main
    from sitelens.site import Site

    Site.init(tmp_path / "s", blank_drawing, 50.0)
    obj = good()
    obj["markers"][1]["corners_drawing_m"][0] = [10 ** 400, 1]
    (tmp_path / "m.json").write_text(json.dumps(obj))
    assert main(["markers", "add", str(tmp_path / "s"), str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "m.json: markers[1].corners_drawing_m[0]" in err[0]
