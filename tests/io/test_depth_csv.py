"""Sensor CSVs of a depth scan (imu.csv, tracking.csv, gnss.csv: ``sitelens.io.depth.read_csv_table``)."""
from __future__ import annotations

import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.io.depth import read_csv_table


def test_a_byte_order_mark_and_quoted_names_are_read(tmp_path):
    """Saved by Excel: '\\ufefft' was no 't' ("lacks column t (has t, x, y, z)")."""
    p = tmp_path / "imu.csv"
    p.write_text('\ufeff"t","x",y,z\r\n0,1,2,3\r\n\r\n0.5,4,5,6\r\n', encoding="utf-8", newline="")
    assert np.array_equal(read_csv_table(p, ("t", "z")), [[0, 3], [0.5, 6]])


@pytest.mark.parametrize("text, err, match", [
    ("t,x\n0,1\n\n\n1,2\n2,nan\n", InputError, r"line 6 contains NaN"),        # not "row 4"
    ("t,x\n0,1\n1,\n", FormatError, r"line 3, column 'x': not a number: ''"),
    ("t,x\n0,1\n1,2,3\n", FormatError, r"line 3: 3 values, but the header has 2 columns"),
    ("t,x\n0,1\n\n0,2\n", InputError, r"timestamps out of order at line 4"),
    ("t,x,t\n0,1,2\n", FormatError, r"names column\(s\) t more than once"),
])
def test_an_error_names_the_line_as_the_file_numbers_it(tmp_path, text, err, match):
    p = tmp_path / "imu.csv"
    p.write_text(text)
    with pytest.raises(err, match=match):
        read_csv_table(p, ("t", "x"))
