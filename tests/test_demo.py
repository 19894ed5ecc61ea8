"""`sitelens demo` (what `make demo` runs) end to end on a short flight, live and extra stages aside
(they have their own tests): every stage ok, the report shows the figures it names."""
import json

from sitelens.cli import main


def test_demo_writes_a_report(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--frames", "8", "--no-live", "--no-extras"])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "results.json").read_text())
    assert all(s["ok"] for s in doc["stages"]), doc["stages"]
    assert {"gps", "fiducial", "features", "auto"} <= set(doc["results"])
    feats = doc["results"]["features"]
    assert feats["registered"] >= 6 and feats["total"]["p95_cm"] < 20
    html = (out / "report.html").read_text()
    for name in ("cdf.png", "footprints-features.png", "footprints-fiducial.png"):
        assert (out / name).stat().st_size > 10_000 and name in html
