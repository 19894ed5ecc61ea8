"""benchmarks/volume.py: a child that dies without a result is reported, not waited on for ever."""
import importlib.util
import multiprocessing as mp
import os
from pathlib import Path

spec = importlib.util.spec_from_file_location(
    "bench_volume_s15", Path(__file__).resolve().parents[1] / "benchmarks" / "volume.py")
volume = importlib.util.module_from_spec(spec)
spec.loader.exec_module(volume)


def test_a_child_dying_without_a_result_is_an_error():
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=os._exit, args=(3,))
    p.start()
    assert volume.wait_result(p, q, poll_s=0.2) == {"error": "exit 3"}


def test_a_result_put_just_before_exit_is_kept():
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=q.put, args=({"ok": 1},))
    p.start()
    assert volume.wait_result(p, q, poll_s=0.2) == {"ok": 1}


def test_score_counts_the_piles_scored():
    truth = {"piles": [{"kind": "cone", "center_m": [0, 0], "radius_m": 1, "volume_m3": 2.0},
                       {"kind": "box", "center_m": [5, 5], "radius_m": 1, "volume_m3": 1.0}]}
    doc = {"objects": [{"centroid_m": [0.1, 0, 0], "volume_m3": 2.2, "volume_hull_m3": 2.4}]}
    s = volume.score(doc, truth)
    assert s["piles_scored"] == "1/2" and s["mean_abs_error_pct"] == 10.0


def test_score_counts_the_errors_within_the_estimates():
    truth = {"piles": [{"kind": "cone", "center_m": [0, 0], "radius_m": 1, "volume_m3": 2.0},
                       {"kind": "box", "center_m": [5, 5], "radius_m": 1, "volume_m3": 1.0},
                       {"kind": "gaussian", "center_m": [9, 9], "radius_m": 1, "volume_m3": 1.0},
                       {"kind": "frustum", "center_m": [14, 14], "radius_m": 1, "volume_m3": 1.0}]}
    doc = {"objects": [{"centroid_m": [0.1, 0, 0], "volume_m3": 2.2, "volume_hull_m3": 2.4, "volume_error_m3": 0.264},
                       {"centroid_m": [5, 5, 0], "volume_m3": 1.03, "volume_hull_m3": 1.1, "volume_error_m3": 0.0206},
                       {"centroid_m": [9, 9, 0], "volume_m3": 0.9, "volume_hull_m3": 1.0, "volume_error_m3": 0.009},
                       {"centroid_m": [14, 14, 0], "volume_m3": 1.0001, "volume_hull_m3": 1.0, "volume_error_m3": 0.0}]}
    s = volume.score(doc, truth)       # 0.76σ, 1.46σ, 11σ, and no σ at all (outside both)
    assert [r["sigmas"] for r in s["piles"]] == [0.758, 1.456, 11.111, None]
    assert s["within_1_sigma"] == "1/4" and s["within_2_sigma"] == "2/4"
