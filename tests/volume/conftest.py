"""Small synthetic scans shared by the volume tests (30 frames at 212×120: ~1 s each)."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from sitelens.synth.scan import SynthScanConfig, synth_scan

SMALL = SynthScanConfig(frames=30, width=212, height=120, site_m=(10.0, 7.0),
                        kinds=("cone", "gaussian", "box"), pile_scale=0.8)


@pytest.fixture(scope="session")
def small_scan(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("scan") / "scan"
    truth = synth_scan(out, 1, SMALL)
    return out, truth


@pytest.fixture()
def scan(small_scan, tmp_path) -> Path:
    """A copy of the small scan this test may damage."""
    dst = tmp_path / "scan"
    shutil.copytree(small_scan[0], dst)
    return dst

