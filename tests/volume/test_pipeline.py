"""End to end: a small synthetic scan measured with poses given, through the library and the CLI."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.synth.scan import SynthScanConfig, synth_scan
from sitelens.volume.pipeline import measure_scan


def _errors(result, truth):
    errs = []
    for p in truth["piles"]:
        o = min(result.objects, key=lambda o: math.dist(o.centroid_m[:2], p["center_m"]))
        assert math.dist(o.centroid_m[:2], p["center_m"]) < 0.3, p["kind"]
        errs.append((o.volume_m3 - p["volume_m3"]) / p["volume_m3"])
    return np.array(errs)


def test_end_to_end_volumes_with_poses_given(small_scan):
    scan, truth = small_scan
    r = measure_scan(scan, grid_m=0.10)
    assert len(r.objects) == len(truth["piles"])  # every pile found, none merged, no false ones
    errs = _errors(r, truth)
    # 30 frames at 212×120 with D435-like noise: a coarse scan; the benchmark measures 848×480
    assert np.all(np.abs(errs) < 0.12), errs
    assert np.mean(np.abs(errs)) < 0.06, errs
    for o in r.objects:
        assert o.volume_hull_m3 > o.volume_m3  # the hull of noisy points over-estimates
        assert 0 < o.volume_error_m3 < 0.2 * o.volume_m3
        assert o.complete and o.footprint_m2 > 0.5
    a, b, c, d = r.ground.plane
    assert c > 0.99 and math.isclose(a * a + b * b + c * c, 1.0, rel_tol=1e-9)
    assert r.frames == 30 and set(r.seconds) >= {"read_s", "icp_s", "ground_s", "segment_s", "measure_s", "total_s"}


def test_ransac_and_no_icp_give_the_same_objects(small_scan):
    scan, truth = small_scan
    r1 = measure_scan(scan, grid_m=0.10, icp=False, ground_method="ransac")
    r2 = measure_scan(scan, grid_m=0.10)
    assert len(r1.objects) == len(r2.objects) == len(truth["piles"])
    v1 = sorted(o.volume_m3 for o in r1.objects)
    v2 = sorted(o.volume_m3 for o in r2.objects)
    assert np.allclose(v1, v2, rtol=0.05)


def test_cli_volume_json_and_outputs(small_scan, tmp_path, capsys):
    scan, truth = small_scan
    out = tmp_path / "out"
    assert main(["volume", str(scan), "--grid", "0.1", "--json", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)  # stdout is exactly one JSON document
    assert set(doc) >= {"objects", "ground_plane", "frames", "seconds"}
    assert len(doc["objects"]) == len(truth["piles"]) and len(doc["ground_plane"]) == 4
    o = doc["objects"][0]
    assert set(o) >= {"volume_m3", "volume_hull_m3", "footprint_m2", "height_m", "centroid_m", "volume_error_m3"}
    assert len(o["centroid_m"]) == 3
    for name in ("volume.json", "height_map.png", "segmented.ply"):
        assert (out / name).stat().st_size > 100
    assert json.loads((out / "volume.json").read_text())["objects"] == doc["objects"]
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(out / "segmented.ply"))
    cols = np.asarray(pcd.colors)
    assert len(pcd.points) > 1000 and len(np.unique(cols.round(3), axis=0)) >= len(truth["piles"]) + 1
    from PIL import Image

    assert Image.open(out / "height_map.png").size[0] > 300


def test_cli_synth_scan(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["synth", "scan", str(out), "--seed", "2", "--frames", "4", "--size", "64x48", "--site", "9x7", "--kinds", "cone,box"]) == 0
    assert len(list((out / "depth").glob("*.png"))) == 4
    assert "m³" in capsys.readouterr().out
    assert main(["synth", "scan", str(out), "--seed", "2", "--frames", "4", "--size", "64x48"]) == 2  # not empty
    capsys.readouterr()
    assert main(["synth", "scan", str(tmp_path / "j"), "--frames", "3", "--size", "64x48", "--kinds", "cone", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)          # one JSON document, as the other synth verbs print
    truth = json.loads((tmp_path / "j" / "truth.json").read_text())
    assert doc["frames"] == 3 and doc["size_px"] == [64, 48] and doc["piles"] == truth["piles"]


def test_demo_runs(tmp_path):
    from sitelens.demo.volume import run_demo

    s = run_demo(tmp_path)
    assert s["objects"] == 4 and all(abs(r["error_pct"]) < 8 for r in s["piles"])
    assert (tmp_path / "height_map.png").exists()


def test_segmented_ply_colours_only_the_objects_measured(small_scan, tmp_path):
    """Segments the measurement leaves out (edge-cut, too low, in their noise) were coloured as
    objects in segmented.ply, though volume.json and the height map do not have them."""
    import dataclasses

    import open3d as o3d

    from sitelens.volume.report import NOT_MEASURED_RGB, write_segmented_ply

    r = measure_scan(small_scan[0], grid_m=0.10)
    assert len(r.objects) >= 2
    gone = r.objects[-1]
    kept = dataclasses.replace(r, objects=r.objects[:-1])        # as though the measurement had left it out
    pcd = o3d.io.read_point_cloud(str(write_segmented_ply(kept, tmp_path / "s.ply")))
    col = np.asarray(pcd.colors)
    labels = r.segmentation.labels[np.isfinite(r.grid.z)]
    assert len(labels) == len(col)
    filled = r.grid.filled[np.isfinite(r.grid.z)]
    pale = np.asarray(NOT_MEASURED_RGB)
    on_gone = (labels == gone.id) & ~filled
    assert on_gone.any() and np.allclose(col[on_gone], pale, atol=1e-3)
    for o in kept.objects:                                       # each kept object in a colour of its own
        c = col[(labels == o.id) & ~filled]
        assert len(c) and not np.allclose(c[0], pale, atol=1e-3) and np.allclose(c, c[0], atol=1e-3)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_low_wide_spread_in_a_depth_scan_is_measured_whole(tmp_path, seed):
    """A spread 0.4–0.7 m high and 7–9 m across (flanks of 5–11°) beside a cone, 60 frames at
    424×240: before, the flank below the seed height was taken for ground, and seed 1's spread
    was not found (7.20 m³), seed 2's measured 7.42 of 9.77 m³."""
    truth = synth_scan(tmp_path / "s", seed, SynthScanConfig(frames=60, width=424, height=240, site_m=(14.0, 10.0),
                                                             kinds=("spread", "cone")))
    r = measure_scan(tmp_path / "s", grid_m=0.10)
    assert len(r.objects) == 2
    errs = _errors(r, truth)
    assert np.all(np.abs(errs) < 0.06), errs
