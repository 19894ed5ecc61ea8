import json
from pathlib import Path

import cv2
import numpy as np
import pytest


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


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory) -> Path:
    """A 16-frame 1280x720 synthetic facade scene with exact truth, made once per test session."""
    from sitelens.synth.facade import synth_facade

    out = tmp_path_factory.mktemp("scene") / "scene"
    synth_facade(out, seed=1, frames=16, size=(1280, 720), progress=False)
    return out
