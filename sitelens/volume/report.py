"""Pictures and files of a volume result: top-view height map PNG, segmented PLY, JSON.

All written atomically (temporary file, then rename).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from sitelens.io.depth import write_json_atomic
from sitelens.volume.measure import VolumeObject
from sitelens.volume.pipeline import VolumeResult

logger = logging.getLogger(__name__)

#: Above this share of an object's footprint interpolated (not measured), its volume says so:
#: ``volume_error_m3`` covers the measured cells' noise, not the filled surface's error.
FILLED_NOTE_FRACTION = 0.10
#: Neither side of the height map picture exceeds this many pixels (a 3 × 600 m strip gave
#: 921 × 122852 px); the map keeps its aspect inside the axes.
MAX_PICTURE_PX = 4000


def object_notes(o: VolumeObject, short: bool = False) -> list[str]:
    """What a reader of an object's volume must know beside it: cut by the scan's edge (kept by
    ``--keep-partial``), or more than ``FILLED_NOTE_FRACTION`` of its footprint interpolated.
    ``short``: the picture's wording."""
    notes = []
    if not o.complete:
        notes.append("partial: cut by the scan's edge")
    if o.filled_fraction > FILLED_NOTE_FRACTION:
        pct = 100 * o.filled_fraction
        notes.append(f"{pct:.0f} % of its area interpolated: the ± covers measured cells only" if not short
                     else f"{pct:.0f} % interpolated")
    return notes


def _figsize(ny: int, nx: int, dpi: int) -> tuple[float, float]:
    """Figure (width, height) in inches for a (ny, nx) map: 9 in wide, as tall as the map's aspect
    asks plus room for the title, each side clamped to ``MAX_PICTURE_PX`` at ``dpi``; the axes
    keep the map's aspect (imshow's equal aspect) within."""
    most = MAX_PICTURE_PX / dpi
    return min(9.0, most), min(9.0 * ny / max(nx, 1) + 0.8, most)


def write_height_map_png(result: VolumeResult, path: Path, dpi: int = 110) -> Path:
    """Top view (north up) of the height above ground (m) with each object's outline and the
    volumes of the ten largest (marked where partial or largely interpolated, see
    :func:`object_notes`); at most ``MAX_PICTURE_PX`` a side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g, seg = result.grid, result.segmentation
    h = np.where(np.isfinite(g.z), g.z - seg.ground_z, np.nan)
    ny, nx = h.shape
    ext = (g.x0, g.x0 + nx * g.cell, g.y0, g.y0 + ny * g.cell)
    fig, ax = plt.subplots(figsize=_figsize(ny, nx, dpi))
    vmax = max([0.5] + [o.height_m for o in result.objects])
    im = ax.imshow(h, origin="lower", extent=ext, cmap="terrain", vmin=-0.2, vmax=vmax, interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.8, label="height above ground (m)")
    X, Y = g.centres()
    by_id = {o.id: o for o in result.objects}
    labelled = {o.id for o in sorted(result.objects, key=lambda o: -o.volume_m3)[:10]}  # keep the picture legible
    for k in range(1, seg.n_objects + 1):
        if k not in by_id:
            continue
        o = by_id[k]
        ax.contour(X, Y, (seg.labels == k).astype(float), levels=[0.5], colors="red", linewidths=1.2)
        if k not in labelled:
            continue
        org = result.extra.get("origin_m") or (0.0, 0.0)
        notes = "".join(f"\n{n}" for n in object_notes(o, short=True))
        ax.annotate(f"#{k}\n{o.volume_m3:.2f} m³\n±{o.volume_error_m3:.2f}{notes}",
                    (o.centroid_m[0] - org[0], o.centroid_m[1] - org[1]),
                    ha="center", va="center", fontsize=8, color="black",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", alpha=0.75, lw=0))
    o = result.extra.get("origin_m")
    ax.set_xlabel(f"x − {o[0]:.0f} (m, east)" if o else "x (m, east)")
    ax.set_ylabel(f"y − {o[1]:.0f} (m, north)" if o else "y (m, north)")
    ax.set_title(f"{len(result.objects)} objects, {sum(o.volume_m3 for o in result.objects):.2f} m³ total, grid {g.cell:g} m")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


#: segmented.ply's colour of a segment that is no object of the result (left out by the measurement)
NOT_MEASURED_RGB = (0.85, 0.85, 0.85)


def write_segmented_ply(result: VolumeResult, path: Path, max_points: int = 2_000_000) -> Path:
    """The fused surface (cell centres, world metres) coloured by object: ground grey, the
    result's objects in distinct colours, segments it left out pale grey (``NOT_MEASURED_RGB``);
    filled cells darker. Decimated to at most ``max_points``.

    Coordinates are those of the input, as ``volume.json``'s centroids: a point cloud's grid is
    in the local frame x − ``origin_m``, so the origin is added back. Open3D writes x, y, z as
    PLY ``double`` (float64), so UTM-size coordinates keep their millimetres."""
    import open3d as o3d

    g, seg = result.grid, result.segmentation
    X, Y = g.centres()
    ok = np.isfinite(g.z)
    step = int(np.ceil(np.sqrt(ok.sum() / max_points))) if ok.sum() > max_points else 1
    sl = (slice(None, None, step), slice(None, None, step))
    ok, lab, filled = ok[sl], seg.labels[sl], g.filled[sl]
    pts = np.column_stack([X[sl][ok], Y[sl][ok], g.z[sl][ok]])
    origin = result.extra.get("origin_m")
    if origin is not None:  # back to the point cloud's own coordinates (float64)
        pts = pts + np.asarray(origin, np.float64)
    rng = np.random.default_rng(0)
    palette = np.vstack([[0.6, 0.6, 0.6], rng.uniform(0.15, 1.0, (max(seg.n_objects, 1), 3))])
    # segments the measurement left out (cut by the scan's edge, too low, within their own
    # noise) are not objects of volume.json or the height map: drawn pale grey, not in a colour
    measured = np.zeros(len(palette), bool)
    measured[[o.id for o in result.objects if 0 < o.id < len(palette)]] = True
    palette[1:][~measured[1:]] = NOT_MEASURED_RGB
    col = palette[lab[ok]]
    col[filled[ok]] *= 0.6
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(col)
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.ply")
    if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
        raise OSError(f"{path}: could not write PLY")
    os.replace(tmp, path)
    return path


#: the files ``write_outputs`` writes, by kind
OUTPUT_NAMES = {"json": "volume.json", "png": "height_map.png", "ply": "segmented.ply"}


def check_out_targets(out_dir: Path) -> None:
    """InputError when one of the output files in ``out_dir`` exists as a folder (or anything else
    but a file): it is the user's, and a move onto it would fail halfway through the swap."""
    from sitelens.errors import InputError

    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise InputError(f"--out: {out_dir} exists and is not a folder: choose another output folder")
    for n in OUTPUT_NAMES.values():
        dst = Path(out_dir) / n
        if dst.exists() and not dst.is_file():
            raise InputError(f"--out: {dst} exists and is not a file: not replacing it; move it or choose "
                             "another output folder")


def write_outputs(result: VolumeResult, out_dir: Path) -> dict[str, Path]:
    """``volume.json``, ``height_map.png`` and ``segmented.ply`` into ``out_dir``, all or none.

    The folder may hold other files (the demo keeps its scan there), so the three files are
    swapped in, not the folder: each is written into a temp folder inside ``out_dir``, every
    target is checked to be a file or absent (:func:`check_out_targets`), the old files are moved
    aside, the new ones moved in; should a move fail, the old files are put back (:func:`_swap_in`).
    InputError naming ``out_dir`` (or the target in the way), never the temp folder."""
    import shutil
    import tempfile

    from sitelens.errors import InputError

    out_dir = Path(out_dir)
    targets = {n: out_dir / n for n in OUTPUT_NAMES.values()}
    check_out_targets(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".volume-", dir=out_dir))
    except OSError as e:
        raise InputError(f"--out: cannot write to {out_dir}: {e.strerror or e}") from None
    try:
        try:
            write_height_map_png(result, tmp / OUTPUT_NAMES["png"])
            write_segmented_ply(result, tmp / OUTPUT_NAMES["ply"])
            write_json_atomic(tmp / OUTPUT_NAMES["json"], result.to_json())
        except OSError as e:   # named as the user gave it, not as the temp folder
            why = e.strerror or str(e).replace(str(tmp), str(out_dir))
            raise InputError(f"--out: cannot write to {out_dir}: {why}") from None
        _swap_in(tmp, targets)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {k: targets[n] for k, n in OUTPUT_NAMES.items()}


def _swap_in(tmp: Path, targets: dict[str, Path]) -> None:
    """Move ``tmp/NAME`` to ``targets[NAME]`` for every name, or none: the files there before
    are moved aside first (``.NAME.old-PID-XXXX`` beside them, removed after) and put back should
    any move fail (InputError naming the target)."""
    import uuid

    from sitelens.errors import InputError

    aside: dict[str, Path] = {}
    placed: list[str] = []
    dst = next(iter(targets.values()))
    try:
        for n, dst in targets.items():
            if dst.exists() or dst.is_symlink():
                old = dst.with_name(f".{dst.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
                os.replace(dst, old)
                aside[n] = old
            os.replace(tmp / n, dst)
            placed.append(n)
    except OSError as e:
        for n, back in targets.items():  # as it was: the old file where there was one, else none
            try:
                if n in aside:
                    os.replace(aside[n], back)
                elif n in placed:
                    back.unlink()
            except OSError:
                if n in aside:
                    logger.warning("%s: could not put the previous file back; it is left as %s", back, aside[n])
                else:
                    logger.warning("%s: could not remove the new file beside the previous ones", back)
        raise InputError(f"--out: cannot write {dst}: {e.strerror or e}; the files there are as they were") from None
    for old in aside.values():
        try:
            old.unlink()
        except OSError:
            logger.warning("%s: could not remove the previous file's copy (remove it by hand)", old)
