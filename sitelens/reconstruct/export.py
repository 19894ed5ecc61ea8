"""Artefacts of a model folder: coloured PLY, LAS (UTM), cameras.json, thumbnails, report.json.

All writers take a pycolmap Reconstruction whose world frame is already the one to export
(ENU metres around ``origin`` after geo-registration, or the arbitrary SfM frame when none);
only the LAS leaves it, for the site's UTM zone or the control points' survey grid, so that
it opens in place in QGIS, PDAL or CloudCompare beside other survey data (as OpenDroneMap's
georeferenced cloud does).
"""
from __future__ import annotations

import hashlib
import json
import logging
import re
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

import laspy
import laspy.vlrs.known
import numpy as np
import open3d as o3d
import pycolmap
from PIL import Image, ImageOps
from pyproj.enums import WktVersion

from sitelens.io.exif import PhotoMeta

if TYPE_CHECKING:
    from sitelens.reconstruct.georegister import EnuOrigin

logger = logging.getLogger(__name__)


def point_arrays(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) xyz in the model's world frame, (N, 3) uint8 RGB, (N,) reprojection error px."""
    pts = list(rec.points3D.values())
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0)
    xyz = np.array([p.xyz for p in pts], dtype=float)
    rgb = np.array([p.color for p in pts], dtype=np.uint8)
    err = np.array([p.error for p in pts], dtype=float)
    return xyz, rgb, err


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary PLY with float positions and colours, via Open3D."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pc.colors = o3d.utility.Vector3dVector(rgb.astype(float) / 255.0)
    if not o3d.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise OSError(f"{path}: Open3D could not write the PLY")


GPS_HEIGHT = "the photos' GPS altitude (m) as their EXIF gives it (above sea level by the EXIF standard; many receivers write ellipsoidal height)"
GCP_HEIGHT = "height in the control points' vertical datum, in their CRS's height unit"
RELATIVE_HEIGHT = "height (m) relative to the cameras' mean: no GPS fix had an altitude, so no vertical datum"


def las_crs_for(origin: "EnuOrigin", survey_srs: str | None = None):
    """The CRS a model's LAS is written in: the control points' survey CRS when they came in a
    projected one (the surveyor's grid, as OpenDroneMap writes its outputs in the GCPs' CRS),
    else the site's WGS 84 / UTM zone."""
    if survey_srs:
        from pyproj import CRS

        from sitelens.geo.earth import horizontal_crs

        crs = CRS.from_user_input(survey_srs)
        if horizontal_crs(crs).is_projected:
            return crs
    return origin.utm_crs()


def write_las(path: Path, xyz_enu: np.ndarray, rgb: np.ndarray, origin: "EnuOrigin", z: str = GPS_HEIGHT,
              crs=None) -> dict:
    """LAS 1.4, point format 7 (RGB), georeferenced as GIS tools read it: x, y in ``crs`` (a
    projected pyproj CRS, default the site's WGS 84 / UTM zone; ``las_crs_for``) with its WKT in
    the header's CRS record, z the height of the frame the model was aligned to (``z``:
    GPS_HEIGHT or GCP_HEIGHT), in the CRS's units at 1 mm (or 1/1000 of its unit). xyz_enu:
    (N, 3) local ENU metres around ``origin``. Returns the CRS as report.json states it
    (``las_crs``: EPSG code or None, name, srs to build it again, what z is)."""
    crs = crs if crs is not None else origin.utm_crs()
    xyz = origin.to_crs(xyz_enu, crs) if len(xyz_enu) else np.zeros((0, 3))
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    # LAS 1.4's CRS record (LASF_Projection 2112) holds OGC WKT1 (as PDAL and GDAL write it);
    # laspy's add_crs writes pyproj's default, WKT2, which LAS 1.4 readers need not parse (a CRS
    # WKT1 cannot express keeps WKT2)
    wkt = crs.to_wkt(WktVersion.WKT1_GDAL) or crs.to_wkt()
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
    header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.return_number[:] = 1               # one return per point (LAS numbers returns from 1)
    las.number_of_returns[:] = 1
    rgb16 = rgb.astype(np.uint16) * 257
    las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    las.write(str(path))
    return {"epsg": crs.to_epsg(), "name": crs.name, "srs": crs.srs, "z": z}


def _as_8bit(im: Image.Image) -> Image.Image:
    """An image in 8-bit RGB for a thumbnail: 16-bit grey scaled down (Pillow's convert clips it
    to white), 32-bit integer or float grey stretched between its 0.5 and 99.5 percentiles."""
    if im.mode.startswith("I;16"):
        return Image.fromarray((np.asarray(im, dtype=np.float64) / 257.0).round().astype(np.uint8)).convert("RGB")
    if im.mode in ("I", "F"):
        a = np.asarray(im, dtype=np.float64)
        lo, hi = np.nanpercentile(a, [0.5, 99.5]) if np.isfinite(a).any() else (0.0, 1.0)
        a = np.clip((np.nan_to_num(a, nan=lo) - lo) / max(hi - lo, 1e-12), 0, 1)
        return Image.fromarray((255 * a).round().astype(np.uint8)).convert("RGB")
    return im.convert("RGB")


def flat_file_name(image: str, ext: str = ".jpg") -> str:
    """A file name of its own, in one flat folder, for the model image name ``image`` (which may
    hold folders: ``day1/IMG_1.JPG``): its stem in URL-safe characters, then 8 hex digits of the
    SHA-1 of the whole name, so that ``day1/IMG_1.JPG``, ``day2/IMG_1.JPG``, ``day1__IMG_1.JPG``
    and ``day1/IMG_1.png`` never share one."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", PurePosixPath(image).stem)[:80]
    digest = hashlib.sha1(image.encode("utf-8", "surrogateescape")).hexdigest()[:8]
    return f"{stem}-{digest}{ext}"


def write_thumbnail(src: Path, dst: Path, max_side: int = 256, *, as_shown: bool = False) -> None:
    """A JPEG of the photo at most max_side px across (8-bit RGB whatever the photo's depth), of
    the stored pixels (as COLMAP's camera sees them: the frustum's texture), or with
    ``as_shown`` turned as its EXIF Orientation says (for a person to look at)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    with Image.open(src) as im:
        if as_shown:
            im = ImageOps.exif_transpose(im)
        im = _as_8bit(im)
        im.thumbnail((max_side, max_side))
        im.save(dst, quality=80)


def gps_residuals_m(rec: pycolmap.Reconstruction, metas: dict[str, PhotoMeta], origin: EnuOrigin, *,
                    horizontal: bool) -> dict[str, float]:
    """Image name → distance (m) of its camera centre from its photo's GPS fix, both in the ENU
    frame of ``origin`` that rec is in: 3-D, or east/north only with ``horizontal`` (a model on
    control points, whose heights need not share the GPS's datum) and for a fix without a
    height. Photos not registered or without GPS are left out."""
    out = {}
    for i in rec.reg_image_ids():
        im = rec.images[i]
        m = metas.get(im.name)
        if m is None or not m.has_gps:
            continue
        fix = origin.to_enu([[m.lat_deg, m.lon_deg, m.alt_m if m.alt_m is not None else origin.alt_m]])[0]
        d = im.projection_center() - fix
        out[im.name] = float(np.linalg.norm(d[:2] if horizontal or m.alt_m is None else d))
    return out


def camera_entries(rec: pycolmap.Reconstruction, metas: dict[str, PhotoMeta], *, frame: str,
                   thumbs_dir: Path | None, model_dir: Path,
                   gps_residual_m: dict[str, float] | None = None) -> list[dict]:
    """One dict per registered image for the viewer: file, date, pose (camera-to-world), intrinsics,
    thumbnails in thumbs_dir (``flat_file_name``): ``thumbnail`` of the stored pixels (the frame
    of the camera and its intrinsics) and ``thumbnail_shown`` turned as the photo's EXIF
    Orientation says (the same file when it is 1); ``gps_residual_m`` (``gps_residuals_m``) where
    given, else null."""
    out = []
    for iid in sorted(rec.reg_image_ids()):
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        cfw = im.cam_from_world()
        R_cam_from_world = cfw.rotation.matrix()
        center = im.projection_center()
        m = metas.get(im.name)
        thumb = shown = None
        if thumbs_dir is not None and m is not None:
            t = thumbs_dir / flat_file_name(im.name)
            try:
                write_thumbnail(m.path, t)
                thumb = shown = t.relative_to(model_dir).as_posix()
                if m.orientation != 1:      # stored sideways or upside down: one turned for the eye
                    ts = t.with_name(t.stem + ".shown.jpg")
                    write_thumbnail(m.path, ts, as_shown=True)
                    shown = ts.relative_to(model_dir).as_posix()
            except OSError as e:
                logger.warning("%s: thumbnail not written (%s)", m.path, e)
        out.append({
            "image": im.name,
            "file": str(m.path) if m else None,
            "capture_time": m.capture_time if m else None,
            "frame": frame,
            "center_m": center.tolist(),
            "R_world_from_cam": R_cam_from_world.T.tolist(),
            "R_cam_from_world": R_cam_from_world.tolist(),
            "t_cam_from_world": np.asarray(cfw.translation).tolist(),
            "intrinsics": {"model": cam.model_name, "width": cam.width, "height": cam.height,
                           "params": np.asarray(cam.params).tolist(),
                           "K": cam.calibration_matrix().tolist()},
            "gps": ({"lat_deg": m.lat_deg, "lon_deg": m.lon_deg, "alt_m": m.alt_m, "accuracy_m": m.gps_accuracy_m,
                     "accuracy_v_m": m.gps_accuracy_v_m, "rtk": m.gps_rtk} if m and m.has_gps else None),
            "gps_residual_m": (gps_residual_m or {}).get(im.name),
            "points_observed": im.num_points3D,
            "thumbnail": thumb,                 # the stored pixels, as the camera's image plane
            "thumbnail_shown": shown,           # turned by its EXIF Orientation, as the photo is shown
            "exif_orientation": m.orientation if m else None,
        })
    return out


def model_stats(rec: pycolmap.Reconstruction | None) -> dict:
    if rec is None or rec.num_reg_images() == 0:
        return {"images_registered": 0, "points": 0, "mean_track_length": 0.0, "mean_reprojection_error_px": None}
    return {
        "images_registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None,
    }


def write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_default))
    tmp.replace(path)


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
