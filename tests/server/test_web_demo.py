"""``run_live_demo`` end to end on a small scene: real feature registration, a real browser, exports."""
from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.geo.homography import apply_homography
from sitelens.site import Site

from test_gabriel import PX_PER_M, _texture, _view  # noqa: E402  (tests/server is on sys.path)

pytestmark = pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="Debian's chromium is not installed")


@pytest.fixture
def mini_scene(tmp_path):
    """A scene folder (scene.json + frames) and its site with two registered references."""
    from sitelens.register.site_setup import add_reference

    drawing = _texture(int(16 * PX_PER_M), int(9 * PX_PER_M), seed=8)
    site = Site.init(tmp_path / "site", drawing, PX_PER_M, name="mini")
    gx, gy = np.meshgrid(np.linspace(40, 600, 4), np.linspace(30, 330, 3))
    px = np.column_stack([gx.ravel(), gy.ravel()])
    for i, x0 in enumerate((2.0, 7.0)):
        ref, H = _view(drawing, np.array([[x0, 7.5], [x0 + 7, 7.5], [x0 + 7, 3.5], [x0, 3.5]], float))
        cv2.imwrite(str(tmp_path / f"ref{i}.jpg"), ref, [cv2.IMWRITE_JPEG_QUALITY, 95])
        (tmp_path / f"ref{i}.json").write_text(json.dumps(
            [{"px": p.tolist(), "drawing_m": d.tolist()} for p, d in zip(px, apply_homography(H, px))]))
        add_reference(site, tmp_path / f"ref{i}.jpg", tmp_path / f"ref{i}.json")
    site.close()
    scene = tmp_path / "scene"
    (scene / "frames").mkdir(parents=True)
    names = []
    for k, x0 in enumerate(np.linspace(2.5, 7.5, 10)):
        img, _ = _view(drawing, np.array([[x0, 7.2], [x0 + 6.5, 7.4], [x0 + 6.6, 3.6], [x0 - 0.1, 3.4]], float))
        name = f"frames/frame_{k:04d}.jpg"
        cv2.imwrite(str(scene / name), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        names.append(name)
    (scene / "scene.json").write_text(json.dumps({"frames": names, "fps": 4}))
    return tmp_path / "site", scene


def test_run_live_demo(mini_scene, tmp_path):
    from sitelens.server.demo import run_live_demo

    site_dir, scene = mini_scene
    out = tmp_path / "live"
    r = run_live_demo(site_dir, scene, out)
    assert r["frames"] == 10 and r["fps_offered"] == 4.0
    assert r["stream"]["registered"] >= 1 and r["stream"]["errors"] == 0
    assert r["registered_fraction"] == r["stream"]["registered_fraction"]
    assert Path(r["screenshot"]).stat().st_size > 20000
    assert r["page_registrations"] == r["stream"]["answered"]
    assert r["annotations"] == 1 and len(r["followups"]) == 1
    plan = r["followup"]["plan"]
    assert plan is not None and "aim_drawing_m" in plan
    z = zipfile.ZipFile(io.BytesIO(Path(r["annotations_bcfzip"]).read_bytes()))
    assert sum(n.endswith("/markup.bcf") for n in z.namelist()) == 1
    gj = json.loads(Path(r["annotations_geojson"]).read_text())
    assert len(gj["features"]) == 1 and gj["features"][0]["properties"]["label"] == "crack"
    assert json.loads((out / "live.json").read_text())["annotations"] == 1
