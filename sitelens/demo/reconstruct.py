"""``run_demo``: the reconstruction part of ``make demo`` (≈ 30–90 s on 2 cores).

Reconstructs 6 of the 8 real Lund photos in tests/fixtures/photos_small (or, when the
fixtures are not shipped, a small synthetic site), then adds the last 2 with ``add_photos``,
and takes a picture of the model in the 3D viewer (``sitelens view``).
"""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

from sitelens.errors import InputError
from sitelens.reconstruct.extend import add_photos
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions

logger = logging.getLogger(__name__)

FIXTURE = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "photos_small"


def run_demo(out_dir: Path) -> dict:
    """Write out_dir/{photos,model,viewer.png}; return paths and figures of the run."""
    out = Path(out_dir)
    photos = out / "photos"
    if photos.exists():
        shutil.rmtree(photos)
    photos.mkdir(parents=True)
    if FIXTURE.is_dir() and len(list(FIXTURE.glob("*.jpg"))) >= 8:
        files = sorted(FIXTURE.glob("*.jpg"))
        source = "tests/fixtures/photos_small (8 real Lund photos, 640x480)"
    else:  # installed without the tests folder: render a small synthetic site instead
        from sitelens.synth.photos import write_photo_site
        s = write_photo_site(out / "synth", seed=0, n_views=12, width=480, height=360)
        files = sorted(Path(s["images"]).glob("*.jpg"))
        source = "synthetic site (12 views, 480x360)"
    first, later = files[:-2], files[-2:]
    for f in first:
        shutil.copy(f, photos / f.name)
    opts = SfmOptions(max_num_features=2500, max_image_size=640, seed=1)
    res = reconstruct(photos, out / "model", opts)
    add = add_photos(out / "model", list(later))
    r, a = res.report, add.report
    viewer: dict = {}
    try:   # the 3D viewer, as a picture for the report (chromium + Playwright, installed by make)
        from sitelens.server.model_viewer import screenshot
        shot = screenshot(out / "model", out / "viewer.png", width=1280, height=760)
        viewer = {"viewer_png": shot["png"], "viewer_frustums": shot["frustums"], "viewer_points": shot["points"]}
    except InputError as e:
        logger.warning("no picture of the 3D viewer: %s", e)
        viewer = {"viewer_note": f"no picture of the 3D viewer: {e}"}
    return {
        "source": source,
        "model": str(out / "model"),
        "cameras_json": str(out / "model" / "cameras.json"),
        "points_las": str(out / "model" / "points.las") if (out / "model" / "points.las").exists() else None,
        "points_las_crs": (r.get("las_crs") or {}).get("name"),
        "images_total": r["images_total"] + len(later),
        "images_registered": a["images_registered"],
        "points": a["points"],
        "mean_reprojection_error_px": a["mean_reprojection_error_px"],
        "georegistration": r["georegistration"]["method"],
        "gps_residual_median_m": r["georegistration"]["residual_median_m"],
        "reconstruct_s": r["seconds_total"],
        "add_photos_added": len(a["added"]),
        "add_photos_s": a["seconds_total"],
        "view_it_with": f"sitelens view {out / 'model'}",
        **viewer,
    }
