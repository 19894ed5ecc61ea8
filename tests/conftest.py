import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sitelens.geo.homography import apply_homography

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).resolve().parent / "fixtures"


def shared_data() -> Path:
    import os

    return Path(os.environ.get("SITELENS_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def textured_photo(tmp_path) -> Path:
    """A 640x480 photo with real texture (noise blobs), written as JPEG."""
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (0, 0), 2.0)
    p = tmp_path / "ref.jpg"
    cv2.imwrite(str(p), img)
    return p


@pytest.fixture
def blank_drawing() -> np.ndarray:
    d = np.full((500, 1000, 3), 255, np.uint8)
    cv2.rectangle(d, (50, 50), (950, 450), (0, 0, 0), 2)
    return d


H_DRAWING_FROM_REF = np.array([[0.02, 0.001, 1.0], [0.0005, -0.02, 9.0], [1e-6, 2e-6, 1.0]])


def write_pairs(path: Path, px: np.ndarray, H: np.ndarray = H_DRAWING_FROM_REF, noise_m: np.ndarray | None = None) -> Path:
    dm = apply_homography(H, px)
    if noise_m is not None:
        dm = dm + noise_m
    path.write_text(json.dumps([{"px": p.tolist(), "drawing_m": d.tolist()} for p, d in zip(px, dm)]))
    return path


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory) -> Path:
    """A 16-frame 1280x720 synthetic facade scene with exact truth, made once per test session."""
    from sitelens.synth.facade import synth_facade

    out = tmp_path_factory.mktemp("scene") / "scene"
    synth_facade(out, seed=1, frames=16, size=(1280, 720), progress=False)
    return out
