"""Pairs files with numbers beyond float range are refused by file, pair and field."""
import json

import pytest

from sitelens.cli import main
from sitelens.errors import InputError
from sitelens.register.site_setup import load_pairs
from sitelens.site import Site

PAIRS = [{"px": [10, 10], "drawing_m": [0.0, 0.0]}, {"px": [600, 10], "drawing_m": [5.0, 0.0]},
         {"px": [600, 400], "drawing_m": [5.0, 4.0]}, {"px": [10, 400], "drawing_m": [0.0, 4.0]}]


@pytest.mark.parametrize("key", ["px", "drawing_m"])
def test_pairs_integer_beyond_float_range_is_an_input_error(tmp_path, key):
    pairs = json.loads(json.dumps(PAIRS))
    pairs[2][key] = [10 ** 400, 1]
    p = tmp_path / "pairs.json"
    p.write_text(json.dumps(pairs))
    with pytest.raises(InputError, match=rf"pairs\.json: pair 2: field '{key}' holds a number beyond float range"):
        load_pairs(p)


def test_pairs_are_read_as_floats(tmp_path):
    p = tmp_path / "pairs.json"
    p.write_text(json.dumps(PAIRS))
    px, dm, raw = load_pairs(p)
    assert px.shape == dm.shape == (4, 2) and px.dtype == float and raw == PAIRS


def test_reference_add_with_a_huge_pair_prints_one_line(tmp_path, blank_drawing, textured_photo, capsys):
    Site.init(tmp_path / "s", blank_drawing, 50.0)
    pairs = json.loads(json.dumps(PAIRS))
    pairs[0]["px"] = [10 ** 400, 1]
    (tmp_path / "pairs.json").write_text(json.dumps(pairs))
    rc = main(["reference", "add", str(tmp_path / "s"), str(textured_photo), "--pairs", str(tmp_path / "pairs.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("sitelens: error: ") and "pairs.json: pair 0: field 'px'" in err[0]


def test_a_reference_whose_pairs_mirror_the_photo_is_refused(tmp_path, blank_drawing, textured_photo, capsys):
    """PAIRS measure drawing y downwards (the photo's top row at y = 0): the fit is exact, and
    every frame through the reference registered "ok", upside down, metres off."""
    Site.init(tmp_path / "s", blank_drawing, 50.0)
    (tmp_path / "mirrored.json").write_text(json.dumps(PAIRS))
    rc = main(["reference", "add", str(tmp_path / "s"), str(textured_photo), "--pairs", str(tmp_path / "mirrored.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "mirrored.json: the pairs map the photo mirrored" in err[0], err
    upright = [{"px": p["px"], "drawing_m": [p["drawing_m"][0], 4.0 - p["drawing_m"][1]]} for p in PAIRS]
    (tmp_path / "upright.json").write_text(json.dumps(upright))
    assert main(["reference", "add", str(tmp_path / "s"), str(textured_photo), "--pairs", str(tmp_path / "upright.json")]) == 0
