"""End to end on a small synthetic scene: set up its site, register its flight with every method
through the CLI, and check the drawing error against the exact truth."""
import json

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.register.evaluate import evaluate_scene
from sitelens.register.scene import scene_site


@pytest.fixture(scope="module")
def evals(small_scene):
    return {m: evaluate_scene(small_scene, m, progress=False) for m in ("gps", "fiducial", "features")}


def test_features_register_most_frames_to_centimetres(evals):
    r = evals["features"]
    assert r.registered_fraction >= 0.8, r.frames_detail
    assert r.total.n > 100
    assert r.total.p95_cm < 15.0
    assert r.total.p50_cm < 5.0


def test_fiducial_is_subcentimetre(evals):
    r = evals["fiducial"]
    if r.frames == 0:
        pytest.fail("the small scene must have frames that see markers")
    assert r.total.n >= 8
    assert r.fraction_below_1cm >= 0.8
    assert r.total.max_cm < 5.0


def test_gps_is_the_metre_level_baseline(evals):
    r = evals["gps"]
    assert r.registered_fraction >= 0.8
    # The GPS has ~1.5 m of error: the baseline is metres off, not centimetres, and not wild.
    assert 10.0 < r.total.p50_cm < 600.0


def test_error_estimate_tracks_true_error(evals):
    """The per-frame estimate must never promise much better than the truth, and must rank frames.

    The estimate is the expected error over the whole frame, while fiducial test points sit near the
    markers, so it may exceed their error; it must not be smaller than a tenth of it."""
    for m in ("features", "fiducial"):
        pairs = [(d.error_estimate_cm, d.rms_error_cm) for d in evals[m].frames_detail
                 if d.ok and d.rms_error_cm is not None and d.n_points]
        assert pairs, m
        for est, true in pairs:
            if est is None or not np.isfinite(est):
                continue       # no estimate (one marker): says "cannot tell", never "trust me"
            assert true < 10 * max(est, 0.2), (m, est, true)
            assert est < 50 * max(true, 0.5), (m, est, true)
    rho = evals["features"].error_estimate_spearman
    assert rho is not None and rho > 0.2, rho


def test_register_cli_writes_results_in_input_order(small_scene, tmp_path, capsys):
    scene_site(small_scene)
    sc = json.loads((small_scene / "scene.json").read_text())
    frames = [str(small_scene / f) for f in sc["frames"][:4]]
    out = tmp_path / "res.jsonl"
    rc = main(["register", str(small_scene / "site"), *frames, "--method", "auto",
               "--telemetry", str(small_scene / "flight.srt"), "--out", str(out), "--json"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [d["frame"] for d in lines] == frames == [d["frame"] for d in printed]
    for d in lines:
        assert set(d) >= {"frame", "method", "ok", "H_drawing_from_frame", "corners_drawing_m", "center_drawing_m",
                          "inliers", "references", "latency_ms", "error_estimate_cm"}
        if d["ok"]:
            assert np.asarray(d["corners_drawing_m"]).shape == (4, 2)
        else:
            assert d["reason"]


def test_register_cli_unreadable_frame_is_a_result_and_exit_2(small_scene, tmp_path, capsys):
    scene_site(small_scene)
    sc = json.loads((small_scene / "scene.json").read_text())
    good = small_scene / sc["frames"][0]
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(good.read_bytes()[:5000])
    rc = main(["register", str(small_scene / "site"), str(good), str(bad), "--method", "features", "--json"])
    assert rc == 2
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res[1]["ok"] is False and "truncated" in res[1]["reason"]
    assert "broken.jpg" in cap.err.strip().splitlines()[-1]
