"""The model viewer (``sitelens view``): what it serves and refuses, its errors, and a real browser on a real model."""
from __future__ import annotations

import json
import re
import shutil
import struct
import tomllib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from sitelens.cli import main
from sitelens.errors import FormatError, InputError
from sitelens.server.model_viewer import CHROMIUM, CHROMIUM_ARGS, create_model_app
from sitelens.server.web import WEB_ROOT

ROOT = Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "photos_small"
VENDOR = WEB_ROOT / "vendor" / "three"


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY as Open3D writes it: double x y z, uchar red green blue."""
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
            "property double x\nproperty double y\nproperty double z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n").encode()
    body = b"".join(struct.pack("<dddBBB", *p, *c) for p, c in zip(xyz.tolist(), rgb.tolist()))
    path.write_bytes(head + body)


def ply_vertex_count(path: Path) -> int:
    head = path.read_bytes()[:2000].split(b"end_header")[0].decode("ascii", "replace")
    return int(re.search(r"element vertex (\d+)", head).group(1))


def _camera(name: str, centre: list[float]) -> dict:
    K = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]
    R = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]      # looking north, image up = ENU up
    return {"image": name, "file": f"/photos/{name}", "capture_time": "2024-05-03T10:00:00", "frame": "enu",
            "center_m": centre, "R_world_from_cam": R, "R_cam_from_world": np.array(R).T.tolist(),
            "t_cam_from_world": [0.0, 0.0, 0.0],
            "intrinsics": {"model": "SIMPLE_RADIAL", "width": 640, "height": 480, "params": [500, 320, 240, 0], "K": K},
            "gps": None, "points_observed": 10, "thumbnail": f"thumbs/{name}.jpg"}


@pytest.fixture
def fake_model(tmp_path) -> Path:
    """A hand-made model folder: 50 points, 2 cameras with thumbnails, a report with a NaN, a secret next to it."""
    m = tmp_path / "model"
    (m / "thumbs").mkdir(parents=True)
    (m / "sparse").mkdir()
    rng = np.random.default_rng(0)
    write_ply(m / "points.ply", rng.uniform(-5, 5, (50, 3)) + [0, 10, 0], rng.integers(0, 255, (50, 3)))
    cams = [_camera("a.jpg", [0.0, 0.0, 1.5]), _camera("b.jpg", [2.0, 0.0, 1.5])]
    (m / "cameras.json").write_text(json.dumps({"frame": "enu", "origin": None, "images": cams}))
    (m / "report.json").write_text('{"images_registered": 2, "images_total": 3, "points": 50, '
                                   '"mean_reprojection_error_px": NaN, "georegistration": {"method": "none"}}')
    for n in ("a.jpg", "b.jpg"):
        shutil.copy(FIX / "05.jpg", m / "thumbs" / f"{n}.jpg")
    (m / "database.db").write_bytes(b"sqlite")
    (m / "sparse" / "images.bin").write_bytes(b"bin")
    (tmp_path / "secret.txt").write_text("not yours")
    (m / "thumbs" / "link.jpg").symlink_to(tmp_path / "secret.txt")
    return m


@pytest.fixture
def client(fake_model):
    with TestClient(create_model_app(fake_model)) as c:
        yield c


def test_serves_the_page_assets_and_model_files(client, fake_model):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "<title>sitelens model · model</title>" in r.text and "/static/model.js" in r.text
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', r.text, re.S).group(1))["imports"]
    assert client.get(imports["three"]).headers["content-type"].startswith("text/javascript")
    for rel in ("controls/OrbitControls.js", "loaders/PLYLoader.js"):
        assert client.get(imports["three/addons/"] + rel).status_code == 200, rel
    assert client.get("/static/vendor/three/build/three.core.js").status_code == 200   # imported by three.module.js
    assert client.get("/static/model.js").headers["content-type"].startswith("text/javascript")
    assert client.get("/static/model.css").headers["content-type"].startswith("text/css")
    assert client.get("/model/points.ply").content == (fake_model / "points.ply").read_bytes()
    cams = client.get("/model/cameras.json").json()
    assert [e["image"] for e in cams["images"]] == ["a.jpg", "b.jpg"]
    r = client.get("/model/report.json")
    assert r.status_code == 200 and r.json()["mean_reprojection_error_px"] is None   # NaN → null
    r = client.get("/model/" + cams["images"][0]["thumbnail"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"


def test_nothing_else_is_served(client):
    for bad in ("/model/database.db", "/model/sparse/images.bin", "/model/georef.json", "/model/",
                "/model/thumbs/..%2fcameras.json", "/model/thumbs/%2e%2e/%2e%2e/secret.txt",
                "/model/thumbs/link.jpg", "/model/thumbs/%2fetc%2fpasswd", "/model/thumbs/", "/model/..%2f..%2fsecret.txt",
                "/static/live.html", "/static/live.js", "/static/vendor/..%2flive.js", "/static/..%2fserver%2fapp.py",
                "/static/vendor/three/%2e%2e/%2e%2e/%2e%2e/server/app.py", "/static/vendor/", "/static/%00model.js",
                "/sites/demo/live", "/api/health", "/docs", "/etc/passwd"):
        assert client.get(bad).status_code == 404, bad
    assert client.post("/model/cameras.json").status_code == 405


def test_a_missing_file_is_a_404_naming_it(client, fake_model):
    (fake_model / "report.json").unlink()
    (fake_model / "thumbs" / "b.jpg.jpg").unlink()
    r = client.get("/model/report.json")
    assert r.status_code == 404 and r.json()["detail"] == "report.json is not in the model folder"
    r = client.get("/model/thumbs/b.jpg.jpg")
    assert r.status_code == 404 and r.json()["detail"] == "thumbs/b.jpg.jpg is not in the model folder"
    assert client.get("/").status_code == 200                  # the page copes without report.json


def test_not_a_model_folder(tmp_path, fake_model, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match=r"empty: not a model folder: points\.ply and cameras\.json missing"):
        create_model_app(empty)
    (fake_model / "cameras.json").write_text("{not json")
    with pytest.raises(FormatError, match=r"cameras\.json: not valid JSON"):
        create_model_app(fake_model)
    for argv, what in ((["view", str(empty)], "points.ply and cameras.json missing"),
                       (["view", str(tmp_path / "nowhere"), "--screenshot", str(tmp_path / "x.png")], "no such model folder"),
                       (["view", str(fake_model)], "not valid JSON")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.startswith("sitelens: error: ") and what in err, err
    assert not (tmp_path / "x.png").exists()


def test_vendored_three_is_package_data_and_nothing_is_fetched_from_outside():
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["sitelens"]
    pkg = ROOT / "sitelens"
    shipped = {p for g in globs for p in pkg.glob(g) if p.is_file()}
    vendored = [p for p in VENDOR.rglob("*") if p.is_file()]
    assert {"LICENSE", "SOURCE.md", "three.module.js", "three.core.js", "OrbitControls.js", "PLYLoader.js"} <= \
        {p.name for p in vendored}
    assert set(vendored) <= shipped and (WEB_ROOT / "model.js") in shipped
    assert "0.187.0" in (VENDOR / "SOURCE.md").read_text() and "MIT License" in (VENDOR / "LICENSE").read_text()
    for page in ("model.html", "model.js", "model.css"):
        assert not re.search(r"(?<![\w/])(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", (WEB_ROOT / page).read_text()), page


# ---------- a real browser on a model of the 8 Lund photos ----------

@contextmanager
def open_viewer(model_dir: Path, console: list[str] | None = None, init_script: str | None = None):
    """The viewer of model_dir served on loopback and open in headless chromium, loaded (ready or
    failed): yields (page, page errors so far); ``console``: gets the console's error lines;
    ``init_script``: run in the page before its own scripts."""
    from playwright.sync_api import sync_playwright

    from sitelens.server.model_viewer import serve_model_in_background

    url, stop = serve_model_in_background(model_dir)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1200, "height": 760})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            if console is not None:
                page.on("console", lambda m: console.append(m.text) if m.type == "error" else None)
            if init_script:
                page.add_init_script(init_script)
            page.goto(url + "/")
            page.wait_for_function("window.sitelensViewer && (sitelensViewer.ready || sitelensViewer.error)",
                                   timeout=30000)
            yield page, errors
            browser.close()
    finally:
        stop()


@pytest.fixture(scope="module")
def real_model(tmp_path_factory) -> Path:
    from sitelens.reconstruct.pipeline import reconstruct
    from sitelens.reconstruct.sfm import SfmOptions

    out = tmp_path_factory.mktemp("viewer") / "model"
    reconstruct(FIX, out, SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1))
    return out


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_browser_shows_points_frustums_and_photos(real_model, tmp_path):
    from PIL import Image

    cams = json.loads((real_model / "cameras.json").read_text())["images"]
    names = [e["image"] for e in cams]
    n_points = ply_vertex_count(real_model / "points.ply")
    assert len(names) >= 6 and n_points > 50
    with open_viewer(real_model) as (page, errors):
        assert page.evaluate("sitelensViewer.error") is None
        assert page.evaluate("sitelensViewer.frustums") == len(names)
        assert page.evaluate("sitelensViewer.points") == n_points
        assert page.locator("#photos li").count() == len(names)
        stats = page.locator("#stats").inner_text()
        assert f"{len(names)}/8 photos registered" in stats and "gps" in stats, stats
        shot = tmp_path / "scene.png"
        page.locator("#canvas").screenshot(path=str(shot))
        px = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
        assert px.std() > 8 and len(np.unique(px.reshape(-1, 3), axis=0)) > 200   # not a blank canvas

        name = names[len(names) // 2]
        assert page.evaluate("(n) => sitelensViewer.select(n)", name) is True
        assert page.locator("#photo").is_visible()
        assert page.locator("#photo-name").inner_text() == name
        entry = next(e for e in cams if e["image"] == name)
        assert page.locator("#photo-img").get_attribute("src") == "/model/" + entry["thumbnail"]
        assert "m · N" in page.locator("#photo-info").inner_text()              # ENU position shown
        assert page.locator("#photos li.selected").get_attribute("data-image") == name
        page.wait_for_function("!sitelensViewer.animating", timeout=10000)
        assert page.evaluate("(n) => sitelensViewer.select(n)", "no-such.jpg") is False

        other = names[0]                                       # a list entry selects too
        page.locator(f"#photos li[data-image='{other}']").click()
        assert page.evaluate("sitelensViewer.selected") == other
        page.wait_for_function("!sitelensViewer.animating", timeout=10000)
        page.keyboard.press("Escape")                            # back to the whole scene, then click a frustum
        page.wait_for_function("!sitelensViewer.animating && !sitelensViewer.selected", timeout=10000)
        pt = page.evaluate("(n) => sitelensViewer.screenOf(n)", name)
        box = page.locator("#canvas").bounding_box()
        page.mouse.click(box["x"] + pt["x"], box["y"] + pt["y"])
        assert page.evaluate("sitelensViewer.selected") in names
        assert errors == []


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_photos_stored_sideways_are_listed_as_shown_and_no_progress_is_asked_for(real_model, tmp_path):
    """The panel and the list show ``thumbnail_shown`` (turned by EXIF Orientation), the frustum
    the stored pixels; a model without ``sitelens progress`` output makes no request for it
    (its 404 was a console error on every page)."""
    from PIL import Image
    m = tmp_path / "model"
    shutil.copytree(real_model, m, symlinks=True)
    doc = json.loads((m / "cameras.json").read_text())
    e = doc["images"][0]
    shown = e["thumbnail"].removesuffix(".jpg") + ".shown.jpg"
    Image.open(m / e["thumbnail"]).transpose(Image.Transpose.ROTATE_270).save(m / shown)
    e["thumbnail_shown"], e["exif_orientation"] = shown, 6
    (m / "cameras.json").write_text(json.dumps(doc))
    with open_viewer(m) as (page, errors):
        assert page.evaluate("sitelensViewer.error") is None
        urls = page.evaluate("performance.getEntriesByType('resource').map((r) => r.name)")
        assert any(u.endswith("/model/cameras.json") for u in urls)
        assert not any("/model/progress/" in u for u in urls), urls
        assert page.locator(f"#photos li[data-image='{e['image']}'] img").get_attribute("src") == "/model/" + shown
        assert page.evaluate("(n) => sitelensViewer.select(n)", e["image"]) is True
        assert page.locator("#photo-img").get_attribute("src") == "/model/" + shown
        assert errors == []


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_the_panel_tells_a_fixs_stated_accuracy_and_rtk_solution(real_model, tmp_path):
    """cameras.json's gps carries the fix's stated accuracy and an RTK drone's solution (DJI
    XMP RtkFlag): the panel shows "RTK fixed, ± 2.0 cm"; a phone's fix without either, no row."""
    m = tmp_path / "model"
    shutil.copytree(real_model, m, symlinks=True)
    doc = json.loads((m / "cameras.json").read_text())
    a, b = doc["images"][0], doc["images"][1]
    assert set(a["gps"]) >= {"accuracy_m", "accuracy_v_m", "rtk"} and a["gps"]["rtk"] is None
    a["gps"].update(accuracy_m=0.02, accuracy_v_m=0.03, rtk="fixed")
    b["gps"].update(accuracy_m=None, rtk=None)
    (m / "cameras.json").write_text(json.dumps(doc))
    with open_viewer(m) as (page, errors):
        assert page.evaluate("(n) => sitelensViewer.select(n)", a["image"]) is True
        assert "RTK fixed, ± 2.0 cm" in page.locator("#photo-info").inner_text()
        page.wait_for_function("!sitelensViewer.animating", timeout=10000)
        assert page.evaluate("(n) => sitelensViewer.select(n)", b["image"]) is True
        assert "GPS accuracy" not in page.locator("#photo-info").inner_text()
        assert errors == []


def test_the_viewers_shown_up_table_is_sitelens_exif_table():
    from sitelens.io.exif import visual_up_camera
    js = (WEB_ROOT / "model.js").read_text()
    table = re.search(r"const SHOWN_UP = \{(.*?)\};", js, re.S).group(1)
    got = {int(k): tuple(int(c) for c in v.split(",")) for k, v in re.findall(r"(\d):\s*\[([-\d,\s]+)\]", table)}
    assert got == {o: visual_up_camera(o) for o in range(1, 9)}


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_a_model_without_georeference_takes_up_from_the_photos_as_shown(real_model, tmp_path):
    """In the SfM frame the scene's up is the mean of the photos' tops: for photos stored
    sideways (EXIF Orientation 6) the cameras' −x, not −y."""
    m = tmp_path / "model"
    shutil.copytree(real_model, m, symlinks=True)
    doc = json.loads((m / "cameras.json").read_text())
    roll_t = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])      # (stored from shown)ᵀ for 6: Rz(−90°)ᵀ
    doc["frame"] = "sfm"                                          # the ENU model's numbers, as if unknown
    for e in doc["images"]:
        e["R_world_from_cam"] = (np.array(e["R_world_from_cam"]) @ roll_t).tolist()
        e["exif_orientation"] = 6
    (m / "cameras.json").write_text(json.dumps(doc))
    with open_viewer(m) as (page, errors):
        assert page.evaluate("sitelensViewer.error") is None
        assert page.evaluate("sitelensViewer.up()")[2] > 0.95
        assert errors == []


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_cli_screenshot(real_model, tmp_path, capsys):
    from PIL import Image

    png = tmp_path / "viewer.png"
    name = json.loads((real_model / "cameras.json").read_text())["images"][0]["image"]
    assert main(["view", str(real_model), "--screenshot", str(png), "--size", "800x500", "--select", name,
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["selected"] == name and res["frustums"] >= 6
    assert Image.open(png).size == (800, 500)
    assert main(["view", str(real_model), "--screenshot", str(png), "--select", "nope.jpg"]) == 2
    assert "nope.jpg" in capsys.readouterr().err


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_a_model_without_report_json_loads_with_a_clean_console(real_model, tmp_path):
    """The page asked for report.json whatever the model held: a 404 in the console each load."""
    m = tmp_path / "model"
    shutil.copytree(real_model, m, symlinks=True)
    (m / "report.json").unlink()
    console: list[str] = []
    with open_viewer(m, console) as (page, errors):
        assert page.evaluate("sitelensViewer.error") is None and page.evaluate("sitelensViewer.ready")
        assert "no report.json" in page.locator("#stats").inner_text()
        assert errors == [] and console == [], console
    console.clear()
    with open_viewer(real_model, console) as (page, errors):       # with one, it is read and shown
        assert "photos registered" in page.locator("#stats").inner_text()
        assert errors == [] and console == [], console


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_photos_of_several_days_get_a_colour_a_day_and_can_be_hidden(real_model, tmp_path):
    m = tmp_path / "model"
    shutil.copytree(real_model, m, symlinks=True)
    doc = json.loads((m / "cameras.json").read_text())
    later = sorted(e["image"] for e in doc["images"])[-3:]
    for e in doc["images"]:                                  # the last three photos: taken the day after
        if e["image"] in later:
            e["capture_time"] = "2014-06-08" + e["capture_time"][10:]
    (m / "cameras.json").write_text(json.dumps(doc))
    with open_viewer(m) as (page, errors):
        days = page.evaluate("sitelensViewer.days")
        assert [(d["day"], d["photos"]) for d in days] == [("2014-06-07", len(doc["images"]) - 3),
                                                           ("2014-06-08", 3)]
        assert days[0]["colour"] != days[1]["colour"] and page.locator("#days").is_visible()
        assert page.evaluate("(d) => sitelensViewer.showDay(d, false)", "2014-06-08") is True
        assert page.locator("#photos li:not([hidden])").count() == len(doc["images"]) - 3
        assert page.locator(f"#photos li[data-image='{later[0]}']").is_hidden()
        assert not page.locator("#days input[data-day='2014-06-08']").is_checked()
        # stepping through the photos (→, ←, prev/next) passes over the hidden day's
        shown = sorted(set(e["image"] for e in doc["images"]) - set(later))
        assert page.evaluate("(n) => sitelensViewer.select(n)", shown[0]) is True
        seen = set()
        for key in ["ArrowRight"] * len(doc["images"]) + ["ArrowLeft"] * len(doc["images"]):
            page.keyboard.press(key)
            seen.add(page.evaluate("sitelensViewer.selected"))
        assert seen == set(shown), seen - set(shown)
        page.locator("#days input[data-day='2014-06-08']").check()   # the legend's box shows them again
        assert page.locator("#photos li:not([hidden])").count() == len(doc["images"])


def _write_progress(m: Path) -> dict:
    """A hand-made `sitelens progress` output: two boxes (built, behind) in front of the cameras."""
    import open3d as o3d

    prog = m / "progress"
    prog.mkdir()
    mesh = o3d.geometry.TriangleMesh()
    for k, (x, rgb) in enumerate(((-2.0, (46, 157, 79)), (2.0, (215, 48, 31)))):
        b = o3d.geometry.TriangleMesh.create_box(2, 0.3, 3).translate((x, 8.0, 0.0))
        b.paint_uniform_color(np.array(rgb) / 255.0)
        mesh += b
    mesh.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(prog / "plan.ply"), mesh)
    doc = {"plan": "/secret/path/plan.ifc", "model": str(m), "counts": {"built": 1, "not_built": 1, "not_observed": 0},
           "states": {"on_schedule": 1, "behind": 1}, "as_of": "2024-05-03", "alignment": {"method": "transform"},
           "points_unplanned": 3,
           "elements": [{"guid": "g1", "ifc_class": "IfcWall", "name": "wall A", "status": "built",
                         "state": "on_schedule", "colour": [46, 157, 79], "points": 40, "area_m2": 13.0,
                         "plan_ply_vertices": [0, 8]},
                        {"guid": "g2", "ifc_class": "IfcWall", "name": "wall B", "status": "not_built",
                         "state": "behind", "colour": [215, 48, 31], "points": 0, "expected_points": 120.0,
                         "planned_finish": "2024-04-30", "area_m2": 13.0, "plan_ply_vertices": [8, 16]}]}
    (prog / "progress.json").write_text(json.dumps(doc))
    return doc


def test_progress_files_are_served_without_paths(client, fake_model):
    assert client.get("/model/progress/progress.json").status_code == 404    # none yet: the page goes without
    _write_progress(fake_model)
    (fake_model / "progress" / "progress.csv").write_text("guid\n")
    r = client.get("/model/progress/progress.json").json()
    assert r["states"] == {"on_schedule": 1, "behind": 1} and "plan" not in r and "model" not in r
    assert [e["state"] for e in r["elements"]] == ["on_schedule", "behind"] and "area_m2" not in r["elements"][0]
    assert r["elements"][1]["plan_ply_vertices"] == [8, 16] and r["elements"][1]["planned_finish"] == "2024-04-30"
    assert client.get("/model/progress/plan.ply").content == (fake_model / "progress" / "plan.ply").read_bytes()
    for bad in ("/model/progress/progress.csv", "/model/progress/..%2fcameras.json", "/model/progress/"):
        assert client.get(bad).status_code == 404, bad


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_browser_draws_the_plan_with_its_legend(fake_model):
    _write_progress(fake_model)
    with open_viewer(fake_model) as (page, errors):
        assert page.evaluate("sitelensViewer.error") is None
        assert page.evaluate("sitelensViewer.plan") == {"elements": 2, "states": {"on_schedule": 1, "behind": 1},
                                                        "shown": True, "selected": None}
        assert page.locator("#plan").is_visible()
        legend = page.locator("#plan-states li")
        assert legend.count() == 2 and "behind 1" in legend.nth(1).inner_text()
        assert "placed by transform" in page.locator("#plan-note").inner_text()
        # the model's figures, not the plan's download after them (which overwrote them)
        stats = page.locator("#stats").inner_text()
        assert "photos registered" in stats and "loading" not in stats, stats
        # a click on an element shows what it is (the frustums hidden, so that they are not hit)
        assert page.evaluate("sitelensViewer.showDay('2024-05-03', false)") is True
        box = page.locator("#canvas").bounding_box()
        pt = page.evaluate("sitelensViewer.screenOfElement('g2')")
        page.mouse.click(box["x"] + pt["x"], box["y"] + pt["y"])
        assert page.evaluate("sitelensViewer.plan.selected") == "g2"
        info = page.locator("#plan-element").inner_text()
        assert "wall B" in info and "behind" in info and "0 of 120 expected" in info and "2024-04-30" in info
        page.locator("#plan-show").uncheck()
        assert page.evaluate("sitelensViewer.plan.shown") is False
        assert page.evaluate("sitelensViewer.showPlan(true)") is True
        assert errors == []


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_a_large_point_cloud_shows_how_much_of_it_has_loaded(fake_model):
    """A dense cloud (hundreds of MB from OpenDroneMap) sat behind "loading the model…" with no
    sign of progress; the stats line now counts the megabytes as they come."""
    rng = np.random.default_rng(1)
    n = 200_000
    write_ply(fake_model / "points.ply", rng.uniform(-5, 5, (n, 3)) + [0, 10, 0], rng.integers(0, 255, (n, 3)))
    size = (fake_model / "points.ply").stat().st_size
    watch = """window.__stats = [];
      document.addEventListener('DOMContentLoaded', () => {
        const el = document.getElementById('stats');
        new MutationObserver(() => window.__stats.push(el.textContent)).observe(el, {childList: true, characterData: true, subtree: true});
      });"""
    with open_viewer(fake_model, init_script=watch) as (page, errors):
        assert page.evaluate("sitelensViewer.ready") and errors == []
        assert page.evaluate("sitelensViewer.points") == n
        loaded = page.evaluate("sitelensViewer.loaded['/model/points.ply']")
        assert loaded == {"bytes": size, "total": size}
        shown = [t for t in page.evaluate("window.__stats") if t.startswith("loading points.ply")]
        assert shown and re.fullmatch(r"loading points\.ply… [\d.]+ of 5\.\d MB \(\d+ %\)", shown[-1]), shown
        assert "loading" not in page.locator("#stats").inner_text()      # the figures replace it


@pytest.mark.parametrize("doc", ["[1, 2]", '{"elements": [1, "x"]}', '{"elements": 3}', "7"])
def test_a_progress_json_of_another_shape_is_an_error_naming_it(client, fake_model, doc):
    """A list, or elements that are not objects, was a 500 with an AttributeError traceback."""
    (fake_model / "progress").mkdir()
    (fake_model / "progress" / "progress.json").write_text(doc)
    r = client.get("/model/progress/progress.json")
    assert r.status_code == 500 and "progress/progress.json: not a sitelens progress report" in r.json()["detail"]


def test_select_takes_a_photos_own_file_name(tmp_path):
    """reconstruct names "day 1/a b#1.jpg" "day_1/a_b#1.jpg" (COLMAP takes no spaces): --select of
    the photo's own name found no registered photo."""
    from sitelens.server.model_viewer import selected_name

    m = tmp_path / "m"
    m.mkdir()
    cams = [{"image": "day_1/a_b#1.jpg", "file": "/photos/day 1/a b#1.jpg"},
            {"image": "x.jpg", "file": "/photos/x.jpg"}, {"image": "y.jpg", "file": "/other/y.jpg"},
            {"image": "y_2.jpg", "file": "/photos/day 2/y.jpg"}]
    (m / "cameras.json").write_text(json.dumps({"images": cams}))
    assert selected_name(m, "day 1/a b#1.jpg") == "day_1/a_b#1.jpg"
    assert selected_name(m, "/photos/day 1/a b#1.jpg") == "day_1/a_b#1.jpg"
    assert selected_name(m, "x.jpg") == "x.jpg"                     # a name of cameras.json: as it is
    assert selected_name(m, "y.jpg") == "y.jpg"
    assert selected_name(m, "day 2/y.jpg") == "y_2.jpg"
    assert selected_name(m, "nope.jpg") == "nope.jpg"               # none: the page says so
