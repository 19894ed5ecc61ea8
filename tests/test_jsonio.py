"""jsonio's number checks, shared by every reader of JSON fields (markers, gcp, models, sites)."""
import json
import math

import pytest

from sitelens.jsonio import finite, finite_float, is_number, shown


@pytest.mark.parametrize("v, want", [(1, True), (2.5, True), (0, True), (math.nan, True), (10**400, True),
                                     (True, False), (False, False), ("1", False), (None, False), ([1], False)])
def test_is_number_is_a_json_number_not_a_boolean(v, want):
    assert is_number(v) is want


@pytest.mark.parametrize("v, want", [(1, 1.0), (-2.5, -2.5), (0, 0.0), (10**300, 1e300)])
def test_finite_float_of_numbers(v, want):
    got = finite_float(v)
    assert isinstance(got, float) and got == want


@pytest.mark.parametrize("v", [math.nan, math.inf, -math.inf, 10**400, -(10**400), True, "3", None, {}])
def test_finite_float_refuses_what_no_coordinate_can_be(v):
    assert finite_float(v) is None


def test_finite_float_of_parsed_json():
    doc = json.loads('{"a": 1e400, "b": NaN, "c": 100000000000000000000000000000000000000000000000000, "d": 7}')
    assert [finite_float(doc[k]) for k in "abcd"] == [None, None, 1e50, 7.0]


def test_finite_replaces_non_finite_floats_throughout():
    assert finite({"a": [1.0, math.nan, (math.inf, 2)], "b": "x"}) == {"a": [1.0, None, [None, 2]], "b": "x"}


def test_shown_cuts_long_values_for_a_one_line_message():
    assert shown(3.5) == "3.5" and shown("abc") == "'abc'"
    assert shown("x" * 100) == "'" + "x" * 39 + "…"
    assert shown(10**5000) == f"an integer of {(10**5000).bit_length()} bits"   # repr refuses it
    assert shown([10**5000]) == "a list too large to show"
