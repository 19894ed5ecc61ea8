"""``measure_scan(...) -> VolumeResult``: a scan folder (or point cloud) to per-object volumes.

Stages and their seconds: read + place frames (fusion.py), ICP, fuse on the grid, fill holes,
ground plane (ground.py), segment (segment.py), measure (measure.py).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sitelens.errors import InputError
from sitelens.volume.fusion import FusionConfig, fuse_frames
from sitelens.volume.grid import (SCAN_GRID_M, SPARSE_POINTS_PER_CELL, HeightGrid, auto_grid_m, grid_from_points,
                                  surveyed_density)
from sitelens.volume.ground import GroundPlane, fit_ground_plane
from sitelens.volume.measure import VolumeObject, measure_objects
from sitelens.volume.scan import MAX_POSE_GAP_S, open_scan
from sitelens.volume.segment import SegmentConfig, Segmentation, fill_holes, segment_objects

if TYPE_CHECKING:
    from sitelens.io.pointcloud import PointCloud

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VolumeResult:
    """Objects (largest first), the ground plane [a, b, c, d] (world, unit normal up), frames
    used, per-stage seconds, and the grid/segmentation for the pictures."""

    objects: tuple[VolumeObject, ...]
    ground: GroundPlane
    frames: int
    seconds: dict
    grid: HeightGrid
    segmentation: Segmentation
    source: str
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"source": self.source, "objects": [o.to_json() for o in self.objects],
                # normal to 1e-9, d to 1e-6 m: evaluated a few km from the origin (a LiDAR tile's
                # local frame) the plane is still right to well under a millimetre (6 decimals
                # on the normal were 5e-7 × 3 km = 1.5 mm a component)
                "ground_plane": [round(float(v), 9) for v in self.ground.plane[:3]]
                + [round(float(self.ground.plane[3]), 6)],
                "ground_inlier_fraction": round(self.ground.inliers, 4),
                "ground_rms_m": round(self.ground.rms_m, 4),
                "frames": self.frames, "grid_m": self.grid.cell,
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()}, **self.extra}


def measure_grid(grid: HeightGrid, seg_cfg: SegmentConfig = SegmentConfig(), ground_method: str = "mlesac",
                 ground_threshold_m: float = 0.15, keep_partial: bool = False, label: str | None = None,
                 notes: dict | None = None) -> tuple[HeightGrid, GroundPlane, Segmentation, list[VolumeObject], dict]:
    """The stages after fusion: hole filling, ground plane, segmentation, measurement. ``label``
    (the scan or file) names the input in the ground plane's errors and warnings. ``notes``, when
    given, gets ``objects_partial_left_out``: objects cut by the scan's edge that would have been
    reported with ``keep_partial`` (0 with it)."""
    secs = {}
    t0 = time.perf_counter()
    grid = fill_holes(grid, seg_cfg.max_hole_m)
    t1 = time.perf_counter()
    secs["fill_s"] = t1 - t0
    X, Y = grid.centres()
    ok = np.isfinite(grid.z) & ~grid.filled
    plane = fit_ground_plane(np.column_stack([X[ok], Y[ok], grid.z[ok]]), ground_threshold_m, ground_method,
                             label=label)
    t2 = time.perf_counter()
    secs["ground_s"] = t2 - t1
    seg = segment_objects(grid, plane, seg_cfg)
    t3 = time.perf_counter()
    secs["segment_s"] = t3 - t2
    objs = measure_objects(grid, seg)
    # what is left of a seed once measured on its own base: too low, or not above its own noise
    objs = [o for o in objs if o.height_m >= seg_cfg.min_height_m and o.volume_m3 > 2 * o.volume_error_m3]
    n_cut = 0
    if not keep_partial:  # objects cut by the edge of the scanned area have no meaningful volume
        n_cut = sum(not o.complete for o in objs)
        objs = [o for o in objs if o.complete]
    if notes is not None:
        notes["objects_partial_left_out"] = n_cut
    objs.sort(key=lambda o: -o.volume_m3)
    secs["measure_s"] = time.perf_counter() - t3
    return grid, plane, seg, objs, secs


def measure_scan(scan_dir: Path, *, grid_m: float = SCAN_GRID_M, fuse: bool = False, icp: bool = True,
                 fusion: FusionConfig | None = None, seg_cfg: SegmentConfig | None = None,
                 ground_method: str = "mlesac", keep_partial: bool = False,
                 source: str | None = None, max_pose_gap_s: float = MAX_POSE_GAP_S) -> VolumeResult:
    """Measure every object in a depth scan folder. ``fuse``: poses from the raw sensors by the
    EKF (:func:`sitelens.volume.ekf.fuse_scan`) instead of ``poses.txt``. ``grid_m`` and
    ``icp`` override the fields of ``fusion`` (the other fusion settings). ``source``: what the
    result names as its input (a recording the scan folder was converted from), else the folder.
    ``max_pose_gap_s``: depth frames in a gap of the poses (or of the tracking data, with
    ``fuse``) longer than this many seconds are left out (:func:`sitelens.volume.scan.open_scan`)."""
    t0 = time.perf_counter()
    scan = open_scan(scan_dir, need_poses=not fuse, max_pose_gap_s=max_pose_gap_s)
    secs = {"open_s": time.perf_counter() - t0}
    extra = {}
    if fuse:
        from sitelens.volume.ekf import fuse_scan

        t1 = time.perf_counter()
        scan, info = fuse_scan(scan, max_gap_s=max_pose_gap_s)
        secs["ekf_s"] = time.perf_counter() - t1
        extra["ekf"] = info
    fused = fuse_frames(scan, replace(fusion or FusionConfig(), grid_m=grid_m, icp=icp))
    secs.update(fused.seconds)
    grid, plane, seg, objs, s2 = measure_grid(fused.grid, seg_cfg or SegmentConfig(), ground_method,
                                              keep_partial=keep_partial,
                                              label=source if source is not None else str(scan_dir), notes=extra)
    secs.update(s2)
    secs["total_s"] = time.perf_counter() - t0
    extra.update({"frames_empty": fused.frames_empty, "frames_out_of_range": fused.frames_out_of_range,
                  "icp_accepted": fused.icp_accepted,
                  "icp_rejected": fused.icp_rejected, "poses": "fused (EKF)" if fuse else "poses.txt"})
    return VolumeResult(tuple(objs), plane, fused.frames_used, secs, grid, seg,
                        source if source is not None else str(scan_dir), extra)


#: Fewer points than this cannot give a ground plane and objects worth a number.
MIN_CLOUD_POINTS = 1000


#: ASPRS LAS classes that are noise, not surface: 7 low point (noise), 18 high noise (LAS 1.4).
NOISE_CLASSES = (7, 18)


def drop_noise_points(cloud: PointCloud, path: Path) -> tuple[PointCloud, dict]:
    """The cloud less its LAS noise points (classes ``NOISE_CLASSES``) and withheld points (the
    flag that marks a point to be left out of processing), with one warning saying how many;
    and ``{"points_noise_left_out": n, "points_withheld_left_out": m}`` where there were any.
    InputError naming ``path`` when nothing else is left."""
    noise = (np.isin(cloud.classification, NOISE_CLASSES) if cloud.classification is not None
             else np.zeros(len(cloud.xyz_m), bool))
    withheld = (np.asarray(cloud.withheld, bool) if cloud.withheld is not None
                else np.zeros(len(cloud.xyz_m), bool))
    out = noise | withheld
    if not out.any():
        return cloud, {}
    n_noise, n_held = int(noise.sum()), int((withheld & ~noise).sum())
    said = " and ".join(t for t in (f"{n_noise} noise points (ASPRS class 7 or 18)" if n_noise else "",
                                    f"{n_held} withheld points" if n_held else "") if t)
    if out.all():
        raise InputError(f"{path}: every point is noise or withheld ({said}): nothing to measure")
    logger.warning("%s: %s of %d left out", path, said, len(out))
    keep = ~out
    return (replace(cloud, xyz_m=cloud.xyz_m[keep],
                    classification=None if cloud.classification is None else cloud.classification[keep],
                    withheld=None if cloud.withheld is None else cloud.withheld[keep]),
            {"points_noise_left_out": n_noise, "points_withheld_left_out": n_held})


def measure_point_cloud(path: Path, *, grid_m: float | None = None, seg_cfg: SegmentConfig | None = None,
                        ground_method: str = "mlesac", keep_partial: bool = False) -> VolumeResult:
    """Measure objects in a LAS/LAZ/PLY point cloud (converted to metres, local origin kept in
    ``extra['origin_m']``; centroids are reported in the cloud's own coordinates, metres). LAS
    noise points and withheld points are left out first (:func:`drop_noise_points`).
    ``grid_m`` None: chosen from the cloud's density (``auto_grid_m``: a LiDAR tile of 3 points/m²
    gets 1 m, a photogrammetric cloud of 100 or more 0.10 to 0.20 m); a grid that leaves most cells
    empty is warned of. ``extra['density_per_m2']`` holds the density."""
    from sitelens.io.pointcloud import read_point_cloud

    t0 = time.perf_counter()
    cloud = read_point_cloud(path)
    cloud, dropped = drop_noise_points(cloud, path)
    if len(cloud.xyz_m) < MIN_CLOUD_POINTS:
        raise InputError(f"{path}: only {len(cloud.xyz_m)} points; measuring a ground plane and objects "
                         f"needs a surveyed surface of at least {MIN_CLOUD_POINTS} points")
    density = surveyed_density(cloud.xyz_m[:, :2] - cloud.origin_m[:2])
    if grid_m is None:
        grid_m = auto_grid_m(density)
        logger.info("%s: %.1f points/m², measured on a %.2f m grid", path, density, grid_m)
    elif density * grid_m ** 2 < SPARSE_POINTS_PER_CELL:
        logger.warning("%s: %.1f points/m² leave %.2f points a %.2f m cell: most cells are empty and objects "
                       "may be missed; --grid %.2f suits this cloud", path, density, density * grid_m ** 2,
                       grid_m, auto_grid_m(density))
    t1 = time.perf_counter()
    grid = grid_from_points(cloud.xyz_m - cloud.origin_m, grid_m, label=str(path))
    t2 = time.perf_counter()
    notes: dict = {}
    grid, plane, seg, objs, s2 = measure_grid(grid, seg_cfg or SegmentConfig(), ground_method,
                                              keep_partial=keep_partial, label=str(path), notes=notes)
    o = cloud.origin_m
    objs = [VolumeObject(b.id, b.volume_m3, b.volume_hull_m3, b.footprint_m2, b.height_m,
                         (b.centroid_m[0] + o[0], b.centroid_m[1] + o[1], b.centroid_m[2] + o[2]),
                         b.volume_error_m3, b.filled_fraction, b.complete,
                         (b.bbox_m[0] + o[0], b.bbox_m[1] + o[1], b.bbox_m[2] + o[0], b.bbox_m[3] + o[1]))
            for b in objs]
    secs = {"read_s": t1 - t0, "accumulate_s": t2 - t1, **s2, "total_s": time.perf_counter() - t0}
    extra = {"points": int(len(cloud.xyz_m)), "density_per_m2": round(density, 3), "crs": cloud.crs,
             "unit_to_m": cloud.unit_to_m,
             "origin_m": [float(v) for v in o],
             "note": "ground_plane is in the local frame x - origin_m", **dropped, **notes}
    return VolumeResult(tuple(objs), plane, 0, secs, grid, seg, str(path), extra)
