"""``sitelens progress`` options checked before anything is read: one line, exit code 2."""
from __future__ import annotations

import pytest

from sitelens.cli import main


@pytest.mark.parametrize("option", ["--max-range-m", "--tolerance-m"])
@pytest.mark.parametrize("value", ["inf", "nan", "0", "-1"])
def test_float_options_must_be_finite_and_positive(tmp_path, capsys, option, value):
    # an infinite --max-range-m reached progress.json as `Infinity`, which JSON.parse refuses
    assert main(["progress", str(tmp_path), str(tmp_path / "plan.ifc"), option, value]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("sitelens: error:")
    assert option in err and "finite" in err and value in err
