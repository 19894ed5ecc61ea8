"""Review of the S17 progress fixes: a points.ply whose header has "end_header" in a comment or
whose ASCII body has blank lines, and schedule columns sitelens does not read named twice."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitelens.errors import FormatError
from sitelens.io.ifc import IfcElement, IfcPlan
from sitelens.progress.pipeline import _read_model_points
from sitelens.progress.schedule import read_schedule

HEAD = "ply\nformat {fmt} 1.0\ncomment {comment}\nelement vertex {n}\nproperty float x\nproperty float y\n" \
       "property float z\nend_header\n"


def _xyz(n: int = 40) -> np.ndarray:
    return np.random.default_rng(2).uniform(-20, 20, (n, 3)).astype(np.float32)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_a_comment_that_holds_end_header_does_not_end_the_points_ply_header(tmp_path, fmt):
    xyz = _xyz()
    head = HEAD.format(fmt=fmt, comment="sitelens reconstruct; see end_header below", n=len(xyz)).encode()
    body = "".join("%.4f %.4f %.4f\n" % tuple(p) for p in xyz).encode() if fmt == "ascii" else xyz.astype("<f4").tobytes()
    (tmp_path / "points.ply").write_bytes(head + body)
    np.testing.assert_allclose(_read_model_points(tmp_path / "points.ply"), xyz, atol=1e-4)


def test_blank_lines_in_an_ascii_points_ply_are_passed_over(tmp_path):
    xyz = _xyz()
    rows = ["%.4f %.4f %.4f" % tuple(p) for p in xyz]
    ply = tmp_path / "points.ply"
    ply.write_text(HEAD.format(fmt="ascii", comment="x", n=len(xyz)) + "\n" + "\n".join(rows[:5]) + "\n\n\n"
                   + "\n".join(rows[5:]) + "\n")
    np.testing.assert_allclose(_read_model_points(ply), xyz, atol=1e-4)
    ply.write_text(HEAD.format(fmt="ascii", comment="x", n=len(xyz)) + "\n" + "\n".join(rows[:5]) + "\n\n"
                   + "\n".join(rows[6:]) + "\n\n")          # a row missing: blank lines are not rows
    with pytest.raises(FormatError, match=rf"damaged \(truncated: header says {len(xyz)} vertices, read "
                                          rf"{len(xyz) - 1}\)"):
        _read_model_points(ply)


def _plan(tmp_path: Path) -> IfcPlan:
    box = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    els = tuple(IfcElement(g, "IfcWall", n, None, box, np.array([[0, 1, 2]])) for g, n in
                (("2O2Fr$t4X7Zf8NOew3FLOH", "w1"), ("1GMZ20pXf22Bwnli_SyjJE", "w2")))
    return IfcPlan(tmp_path / "plan.ifc", "IFC4", "p", els, None, None, {})


def test_a_schedule_column_that_is_not_read_may_be_named_twice(tmp_path):
    plan = _plan(tmp_path)
    f = tmp_path / "s.csv"
    f.write_text("guid,Notes,planned_finish,Notes\n2O2Fr$t4X7Zf8NOew3FLOH,late,2026-05-04,crane\n")
    assert [str(d) for d in read_schedule(f, plan).values()] == ["2026-05-04"]
    for col in ("guid", "name", "planned_finish"):
        f.write_text(f"guid,name,planned_finish,Notes,{col}\n2O2Fr$t4X7Zf8NOew3FLOH,w1,2026-05-04,x,y\n")
        with pytest.raises(FormatError, match=rf"s\.csv:1: the header names column '{col}' twice"):
            read_schedule(f, plan)
