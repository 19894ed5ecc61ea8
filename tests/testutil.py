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


def photos_folder(folder: Path, names, source: Path) -> Path:
    """folder made and filled with copies of the photos ``names`` from ``source``."""
    import shutil
    folder.mkdir(parents=True)
    for n in names:
        shutil.copy(source / n, folder / n)
    return folder


def copy_model(model: Path, to: Path) -> Path:
    """A copy of a model folder (its images/ links kept as links), to change without harm."""
    import shutil
    shutil.copytree(model, to, symlinks=True)
    return to


PHOTOS_SMALL = Path(__file__).resolve().parent / "fixtures" / "photos_small"   # 8 Lund photos, 640×480
FIRST6 = ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "09.jpg", "10.jpg"]


def one_model_opts():
    """SfM settings that give the same model of the small photos every run (one thread)."""
    from sitelens.reconstruct.sfm import SfmOptions
    return SfmOptions(max_num_features=2500, max_image_size=640, seed=1, num_threads=1)


def add_photos(model_dir, photos, **kw):
    """``sitelens.reconstruct.extend.add_photos`` on one thread (the same model every run: COLMAP's
    mapping on several threads is not repeatable), unless the test asks for others."""
    from sitelens.reconstruct.extend import add_photos as add
    return add(model_dir, photos, **{"num_threads": 1, **kw})


def cli_fails(capsys, argv, *needles) -> str:
    """Run ``sitelens ARGV``: exit 2 and one line on stderr, "sitelens: error: …", holding every
    needle; returns that line."""
    from sitelens.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("sitelens: error:"), err
    for n in needles:
        assert n in err, err
    return err

