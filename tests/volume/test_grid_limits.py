"""The grid-size refusal gives advice the command takes."""
from __future__ import annotations

import numpy as np

from sitelens.cli import main


def test_an_area_no_grid_can_hold_is_told_to_be_cropped(tmp_path, capsys):
    """One stray point 40 km off made the refusal advise --grid 8.1, which --grid refuses (≤ 5 m)."""
    from sitelens.io.pointcloud import write_ply

    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 20, (3000, 2)), rng.uniform(0, 0.1, 3000)])
    write_ply(tmp_path / "stray.ply", np.vstack([xyz, [[40_000.0, 40_000.0, 0.0]]]))
    assert main(["volume", str(tmp_path / "stray.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert "stray.ply" in err and "too large to measure at any --grid up to 5 m" in err and "outliers" in err, err
    assert "use --grid" not in err and len(err.splitlines()) == 1
