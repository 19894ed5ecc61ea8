"""Helpers shared by the tests (import as `testutil`; tests/ is on pytest's pythonpath)."""
import json
from pathlib import Path

import numpy as np

from sitelens.geo.homography import apply_homography


H_DRAWING_FROM_REF = np.array([[0.02, 0.001, 1.0], [0.0005, -0.02, 9.0], [1e-6, 2e-6, 1.0]])


def write_pairs(path: Path, px: np.ndarray, H: np.ndarray = H_DRAWING_FROM_REF, noise_m: np.ndarray | None = None) -> Path:
    dm = apply_homography(H, px)
    if noise_m is not None:
        dm = dm + noise_m
    path.write_text(json.dumps([{"px": p.tolist(), "drawing_m": d.tolist()} for p, d in zip(px, dm)]))
    return path
