"""A model of six real photos shared by the bad-input tests (which copy it before changing it)."""
from __future__ import annotations

from pathlib import Path

import pytest

from sitelens.reconstruct.pipeline import reconstruct
from testutil import FIRST6, PHOTOS_SMALL, one_model_opts, photos_folder


@pytest.fixture(scope="session")
def model6(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("model6")
    reconstruct(photos_folder(root / "photos", FIRST6, PHOTOS_SMALL), root / "model", one_model_opts())
    return root / "model"
