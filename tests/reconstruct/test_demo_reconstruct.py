"""The reconstruction part of `make demo`: 6 real photos, 2 added, and a picture of the 3D viewer."""
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sitelens.demo.reconstruct import run_demo

CHROMIUM = Path("/usr/bin/chromium")


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
def test_demo_reconstructs_adds_and_pictures_the_model(tmp_path):
    s = run_demo(tmp_path)
    assert s["images_registered"] == 8 and s["add_photos_added"] == 2
    assert s["georegistration"] == "gps"
    assert s["viewer_frustums"] == 8 and s["viewer_points"] == s["points"]
    png = np.asarray(Image.open(s["viewer_png"]).convert("L"), dtype=float)
    assert png.shape == (760, 1280) and png.std() > 10          # a drawn scene, not a blank canvas
