"""The progress part of `make demo`: every decided element right against the truth, the picture written."""
from sitelens.demo.progress import run_demo


def test_progress_demo(tmp_path):
    s = run_demo(tmp_path / "progress")
    assert s["images_registered"] == s["photos"] and s["placed_by"] == "map_conversion+icp"
    assert s["decided"] >= s["elements"] - 2 and s["wrong"] == []
    assert s["states"].get("behind", 0) >= 4 and s["issues_topics"] >= 4
    assert (tmp_path / "progress" / "model" / "progress" / "progress.png").stat().st_size > 100_000
