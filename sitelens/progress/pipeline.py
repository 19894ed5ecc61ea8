"""``sitelens progress MODEL PLAN.ifc``: the as-planned IFC model against the as-built model.

Reads a model folder written by ``sitelens reconstruct`` (``cameras.json``, ``points.ply``, in
ENU metres when it is georeferenced), reads the IFC (``sitelens.io.ifc``), places it in the
model's frame (``align``), computes each element's status (``status``) and, with a schedule, its
D4AR state (``schedule``), and writes into OUT (default ``MODEL/progress``; replaced only when
the run succeeds):

``progress.json``   every figure: alignment, options, density, counts, one entry per element
``progress.csv``    one row per element (GlobalId, class, name, storey, status, state, …)
``plan.ply``        the plan's meshes in the model's frame, coloured by state
``unplanned.ply``   as-built points on no planned element (temporary works, or misalignment)
``overlays/*.jpg``  the plan over the photos that together show most elements
``progress.png``    those overlays side by side with the colour legend
``issues.bcfzip``   BCF 2.1, one topic per element behind schedule (or not built, without a
                    schedule): the photo that shows it as viewpoint, the element selected
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import math
import shutil
import time
from dataclasses import asdict, dataclass
from datetime import date, datetime
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from sitelens.errors import FormatError, InputError, SiteError
from sitelens.io.exif import as_shown
from sitelens.io.ifc import IfcElement, read_ifc
from sitelens.io.pointcloud import read_ply_xyz
from sitelens.progress import overlay
from sitelens.progress.issues import ISSUE_STATES, issues_bcfzip, png_snapshot, progress_topics
from sitelens.progress.align import PlanAlignment, align_plan, refine_icp
from sitelens.progress.schedule import COLOURS, progress_state, read_schedule
from sitelens.progress.status import (STATUSES, StatusOptions, ViewCamera, element_status, ground_level,
                                      observed_surface, plan_scene)
from sitelens.reconstruct.export import flat_file_name
from sitelens.reconstruct.georegister import EnuOrigin
from sitelens.outdir import check_inputs_outside, check_out_dir, folder_lock, is_os_litter, replace_dir, work_dir

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProgressResult:
    """out_dir: where the outputs are; report: the contents of progress.json."""

    out_dir: Path
    report: dict


@dataclass(frozen=True)
class AsBuilt:
    """A model folder's points (N, 3) and cameras, in its frame ("enu" or "sfm")."""

    frame: str
    origin: EnuOrigin | None
    points: np.ndarray
    cameras: tuple[ViewCamera, ...]
    entries: tuple[dict, ...]          # cameras.json's image entries, in the cameras' order
    captured_on: date | None           # the latest capture date of the photos
    georegistration: str               # the model's georeference: gps | gcp | none
    photos_after: int = 0              # photos left out, taken after the as_of day


def _day(entry: dict) -> date | None:
    t = entry.get("capture_time")
    if not isinstance(t, str) or not t:
        return None
    try:
        return datetime.fromisoformat(t).date()
    except ValueError:
        return None


def _read_model_points(ply: Path) -> np.ndarray:
    """(N, 3) points of a model's points.ply (the model's frame, metres for an ENU model).

    FormatError "…points.ply: damaged (…)" where the file does not hold what its header says
    (:func:`sitelens.io.pointcloud.read_ply_xyz`: a body shorter than ``element vertex N``
    points, an ASCII row with too few or too many values or a value its type cannot hold, a
    coordinate that is not finite). (Open3D reads a cut or garbled PLY with only a warning on
    stdout: the missing points as (0, 0, 0), or memory it never wrote, 5e-308.)"""
    try:
        return read_ply_xyz(ply)
    except FormatError as e:
        why = str(e).removeprefix(f"{ply}: ")
        raise FormatError(f"{ply}: damaged ({why})") from None


def _points_seen_by(model_dir: Path, names: set[str], min_views: int = 2) -> np.ndarray:
    """(N, 3) points of the model's COLMAP reconstruction (``sparse/``, the model's frame) seen by
    at least min_views of the named photos: what those photos alone would have reconstructed."""
    import pycolmap

    sparse = model_dir / "sparse"
    try:
        rec = pycolmap.Reconstruction(str(sparse))
    except Exception as e:   # pycolmap raises its own error types for unreadable models
        raise FormatError(f"{sparse}: cannot read the COLMAP model ({e})") from None
    keep_ids = {i for i, im in rec.images.items() if im.name in names}
    xyz = [p.xyz for p in rec.points3D.values()
           if len({el.image_id for el in p.track.elements} & keep_ids) >= min_views]
    return np.array(xyz, float).reshape(-1, 3)


def read_model(model_dir: Path, as_of: date | None = None) -> AsBuilt:
    """The as-built model of a reconstruct folder; with ``as_of``, as the photos taken on or
    before that day saw it (its cameras, and the points at least two of them observe; photos
    without a date are kept). SiteError when it is not a model folder or no photo is that old."""
    model_dir = Path(model_dir)
    cj, ply = model_dir / "cameras.json", model_dir / "points.ply"
    if not cj.is_file() or not ply.is_file():
        raise SiteError(f"{model_dir}: not a sitelens model folder (needs cameras.json and points.ply)")
    try:
        cams = json.loads(cj.read_text())
        entries = cams["images"]
        frame = cams["frame"]
    except (ValueError, KeyError, TypeError) as e:
        raise FormatError(f"{cj}: not a sitelens cameras.json ({e})") from None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and isinstance(e.get("image"), str)
                                                for e in entries):
        raise FormatError(f"{cj}: 'images' must be a list of camera entries, each naming its image")
    if not entries:
        raise SiteError(f"{cj}: the model has no registered photo")
    later = [e for e in entries if as_of is not None and _day(e) is not None and _day(e) > as_of]
    if later:
        late = {e["image"] for e in later}
        entries = [e for e in entries if e["image"] not in late]
        if not entries:
            raise SiteError(f"{model_dir}: no photo of the model was taken on or before {as_of}")
        pts = _points_seen_by(model_dir, {e["image"] for e in entries})
    else:
        pts = _read_model_points(ply)
    if not len(pts):
        raise FormatError(f"{ply}: no points" if not later else
                          f"{model_dir}: the photos up to {as_of} see no point together")
    try:
        out = [ViewCamera(e["image"], np.asarray(e["intrinsics"]["K"], float).reshape(3, 3), int(e["intrinsics"]["width"]),
                          int(e["intrinsics"]["height"]), np.asarray(e["R_cam_from_world"], float).reshape(3, 3),
                          np.asarray(e["t_cam_from_world"], float).reshape(3), int(e.get("exif_orientation") or 1))
               for e in entries]
        origin = EnuOrigin(**{k: float(cams["origin"][k]) for k in ("lat_deg", "lon_deg", "alt_m")}) \
            if frame == "enu" and cams.get("origin") else None
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(f"{cj}: a camera entry or the origin lacks a field or holds a wrong value "
                          f"({type(e).__name__}: {e})") from None
    for e, c in zip(entries, out):
        _check_camera(cj, e, c)
    dates = [d for d in map(_day, entries) if d is not None]
    method = "none"
    if (model_dir / "georef.json").is_file():
        try:
            g = json.loads((model_dir / "georef.json").read_text())
        except ValueError:
            raise FormatError(f"{model_dir / 'georef.json'}: not valid JSON") from None
        if not isinstance(g, dict):
            raise FormatError(f"{model_dir / 'georef.json'}: expected a JSON object")
        method = str(g.get("method", "none"))
    return AsBuilt(frame, origin, pts, tuple(out), tuple(entries), max(dates) if dates else None, method,
                   len(later))


#: parameters of the COLMAP camera models the overlay undistorts by (reconstruct writes these)
_MODEL_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}


def _check_camera(cj: Path, entry: dict, cam: ViewCamera) -> None:
    """FormatError naming cameras.json, the image and the field where a camera entry cannot be
    projected through: a size below 1 px, a K, R or t not finite, a focal not positive, or
    intrinsics params not of their model's count (the overlay divided by zero or indexed past
    the end, a traceback)."""
    where = f"{cj}: image {entry['image']!r}"
    if cam.width < 1 or cam.height < 1:
        raise FormatError(f"{where}: intrinsics width and height must be ≥ 1 px, got {cam.width} x {cam.height}")
    for name, a in (("intrinsics K", cam.K), ("R_cam_from_world", cam.R), ("t_cam_from_world", cam.t)):
        if not np.isfinite(a).all():
            raise FormatError(f"{where}: {name} holds a value that is not a finite number")
    if not (cam.K[0, 0] > 0 and cam.K[1, 1] > 0):
        raise FormatError(f"{where}: intrinsics K's focal lengths must be positive")
    intr = entry.get("intrinsics") or {}
    model, params = intr.get("model"), intr.get("params")
    if model in _MODEL_PARAMS:
        if not (isinstance(params, list) and len(params) == _MODEL_PARAMS[model]
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in params)):
            raise FormatError(f"{where}: intrinsics params must be {_MODEL_PARAMS[model]} finite numbers for a "
                              f"{model} camera, got {params!r}"[:300])


def _photo_sha1(model_dir: Path) -> dict[str, str]:
    """report.json's ``photo_sha1`` (model name → SHA-1 of the photo reconstructed), {} without."""
    try:
        d = json.loads((model_dir / "report.json").read_text()).get("photo_sha1")
    except (OSError, ValueError, AttributeError):
        return {}
    return d if isinstance(d, dict) else {}


def _photo(model_dir: Path, entry: dict, sha1: dict[str, str] | None = None) -> tuple[np.ndarray | None, str]:
    """The photo of a camera entry as stored (its pixels as COLMAP saw them), or None and why:
    it is gone, or, where ``sha1`` knows it, the file there now holds other bytes than the photo
    reconstructed (the plan would be drawn over another picture)."""
    from sitelens.reconstruct.sfm import file_sha1

    for p in (model_dir / "images" / entry["image"], Path(entry.get("file") or "")):
        if p.is_file():
            want = (sha1 or {}).get(entry["image"])
            if want and file_sha1(p) != want:
                return None, f"{p} holds another photo than the one reconstructed"
            # COLMAP's cameras are the stored pixels: an EXIF orientation is not applied
            img = cv2.imread(str(p), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
            if img is not None:
                return img, ""
    return None, "photo not found"


def _write_points(path: Path, xyz: np.ndarray) -> None:
    """A PLY of points (Open3D), or a valid empty one (Open3D writes none for 0 points)."""
    if not len(xyz):
        path.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\n"
                        "property double z\nend_header\n")
        return
    if not o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))):
        raise OSError(f"{path}: could not be written")


def _warn_without_geometry(without: dict[str, str], ifc_path: Path, shown: int = 5) -> None:
    """One warning naming how many elements of the plan (GlobalId → IFC class: no body geometry
    that triangulates, and no parts that do) are left out of the comparison, and the first few:
    they were only counted in progress.json's ``elements_skipped``, and a schedule that did
    not name them would not tell."""
    if not without:
        return
    first = ", ".join(f"{g} ({c})" for g, c in list(without.items())[:shown])
    more = f" and {len(without) - shown} more" if len(without) > shown else ""
    logger.warning("%s: %d element%s no triangulable body geometry and %s not assessed: %s%s", ifc_path,
                   len(without), "s have" if len(without) > 1 else " has", "are" if len(without) > 1 else "is",
                   first, more)


def in_plan_frame(model: AsBuilt, model_from_plan: np.ndarray) -> tuple[np.ndarray, list[ViewCamera]]:
    """The as-built points (N, 3) and cameras mapped into the plan's frame by the inverse of
    the similarity model_from_plan (4, 4; a scale is allowed). A camera keeps its intrinsics:
    x_cam = R (s Q x_plan + u) + t is the same ray as R Q x_plan + (R u + t) / s."""
    P = np.linalg.inv(model_from_plan)
    pts = model.points @ P[:3, :3].T + P[:3, 3]
    s = float(np.cbrt(np.linalg.det(model_from_plan[:3, :3])))
    Q, u = model_from_plan[:3, :3] / s, model_from_plan[:3, 3]
    cams = [dataclasses.replace(c, R=c.R @ Q, t=(c.R @ u + c.t) / s) for c in model.cameras]
    return pts, cams


def _check_plan_near_photos(meshes: list[IfcElement], cams: list[ViewCamera], ifc_path: Path, method: str,
                            max_m: float) -> None:
    """InputError when the plan's bounding box is more than max_m from every camera (one frame)."""
    v = np.concatenate([e.vertices for e in meshes])
    lo, hi = v.min(0), v.max(0)
    centres = np.array([c.centre for c in cams])
    d = float(np.linalg.norm(np.maximum(np.maximum(lo - centres, centres - hi), 0), axis=1).min())
    if d > max_m:
        if method in ("transform", "pairs"):
            raise InputError(f"{ifc_path}: the --transform file puts the plan {d / 1000:.1f} km from the nearest "
                             "photo: check its matrix or point pairs")
        raise InputError(f"{ifc_path}: its georeference ({method}) puts the plan {d / 1000:.1f} km from the "
                         "nearest photo: give --transform (a 4×4 enu_from_plan, or plan/model point pairs)")


def _check_plan_meets_points(meshes: list[IfcElement], points: np.ndarray, statuses: list[str], ifc_path: Path,
                             method: str, model_from_plan: np.ndarray | None, margin_m: float = 2.0) -> None:
    """InputError when no element was observed and no as-built point lies within ``margin_m`` of
    the plan's bounding box (one frame, metres): the plan is placed beside the reconstruction,
    not on it. A Revit plan whose RefElevation is 0 lay 44 m below the photos of its site, and
    every element came out "not observed" with exit 0. The message gives the offset of the
    points' median from the box: east/north/up where ``model_from_plan`` (the plan's frame to the
    model's ENU frame, a similarity) is given, else along the plan's own x, y and z."""
    if len(points) == 0 or any(s != "not_observed" for s in statuses):
        return
    v = np.concatenate([e.vertices for e in meshes])
    lo, hi = v.min(0), v.max(0)
    if np.all((points >= lo - margin_m) & (points <= hi + margin_m), axis=1).any():
        return
    med = np.median(points, 0)
    off = np.where(med > hi, med - hi, np.where(med < lo, med - lo, 0.0))   # the points' median beyond the box
    if model_from_plan is not None:      # the plan's axes turned (IfcMapConversion's rotation) to ENU
        R = model_from_plan[:3, :3]
        off = R @ off / float(np.cbrt(np.linalg.det(R)))
        names = (("east of", "west of"), ("north of", "south of"), ("above", "below"))
    else:
        names = (("along +x of", "along -x of"), ("along +y of", "along -y of"), ("above", "below"))
    where = ", ".join(f"{abs(d):.1f} m {(more if d > 0 else less)}" for d, (more, less) in
                      zip(off, names) if abs(d) >= 0.05)
    fix = ("check its matrix or point pairs" if method in ("transform", "pairs") else
           "check IfcMapConversion's OrthogonalHeight / IfcSite's RefElevation, or give --transform")
    raise InputError(f"{ifc_path}: the plan ({method}) does not meet the reconstruction: no element was observed "
                     f"and the points lie {where or 'around'} it (none within {margin_m:g} m); {fix}")


def _write_mesh(path: Path, meshes: list[IfcElement], colours: np.ndarray) -> list[list[int]]:
    """plan.ply: the meshes one after the other, coloured; returns each one's [first, end) vertex
    range in it (the viewer tells the elements apart by them)."""
    m = o3d.geometry.TriangleMesh()
    vs, fs, cs, off = [], [], [], 0
    for el, c in zip(meshes, colours):
        vs.append(el.vertices)
        fs.append(el.faces + off)
        cs.append(np.repeat(c[None] / 255.0, len(el.vertices), 0))
        off += len(el.vertices)
    m.vertices = o3d.utility.Vector3dVector(np.concatenate(vs))
    m.triangles = o3d.utility.Vector3iVector(np.concatenate(fs).astype(np.int32))
    m.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(cs))
    m.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(path), m):
        raise OSError(f"{path}: could not be written")
    ends = np.cumsum([len(e.vertices) for e in meshes])
    return [[int(a), int(b)] for a, b in zip(np.concatenate([[0], ends[:-1]]), ends)]


#: what a progress run writes into its folder; a folder holding anything else is the user's
PROGRESS_ENTRIES = frozenset({"progress.json", "progress.csv", "plan.ply", "unplanned.ply", "overlays",
                              "progress.png", "issues.bcfzip"})


def _is_progress_dir(d: Path) -> bool:
    """A folder an earlier ``sitelens progress`` wrote, with nothing of the user's in it (a file
    browser's litter aside): replacing anything else would delete the user's files."""
    return (d / "progress.json").is_file() and all(e.name in PROGRESS_ENTRIES or is_os_litter(e.name)
                                                   for e in d.iterdir())


def run_progress(model_dir: Path, ifc_path: Path, *, out_dir: Path | None = None, **kw) -> ProgressResult:
    """``_run_progress`` (see there) holding the output folder's lock (two runs into one folder
    would each swap in their own) and, when it lies inside the model (the default
    MODEL/progress), the model folder's: an ``add-photos`` meanwhile would swap the model, and
    the progress/ in it, from under it. Elsewhere the model is only read (read-only media, and
    several plans against one model at once, are fine)."""
    model_dir = Path(model_dir)
    out = Path(out_dir) if out_dir is not None else model_dir / "progress"
    check_inputs_outside(out, {"PLAN": ifc_path, "--schedule": kw.get("schedule"),
                               "--transform": kw.get("transform")}, "the output folder")
    check_out_dir(out, _is_progress_dir, "sitelens progress")
    inside = model_dir.resolve() in out.resolve().parents
    with folder_lock(model_dir) if inside else contextlib.nullcontext(), folder_lock(out):
        return _run_progress(model_dir, ifc_path, out_dir=out, **kw)


def _run_progress(model_dir: Path, ifc_path: Path, *, out_dir: Path, transform: Path | None = None,
                  schedule: Path | None = None, as_of: date | None = None, classes: tuple[str, ...] | None = None,
                  options: StatusOptions = StatusOptions(), overlays: int = 6, refine: bool | None = None,
                  max_plan_distance_m: float = 1000.0) -> ProgressResult:
    """Compare the plan at ifc_path with the as-built model at model_dir; see the module doc.

    refine: correct the plan's placement by ICP of the as-built points onto its surfaces (None:
    unless the model was aligned to control points, which place it to centimetres, or
    ``transform`` places the plan; photo GPS leaves metres).

    A plan that its georeference puts more than ``max_plan_distance_m`` from every photo is an
    InputError (a default site location, a wrong CRS): give ``transform`` then.

    classes: IFC classes to assess (subtypes included; default all). The rest of the plan still
    places the plan, hides what is behind it and holds its own points; it is just not reported.
    as_of: the day to report (default: the photos' latest capture date): the schedule is read
    against it, and photos taken after it, with the points only they see, are left out.
    Raises InputError / FormatError / SiteError naming the file at fault; nothing is written
    then.
    """
    t0 = time.perf_counter()
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    model = read_model(model_dir, as_of)
    plan = read_ifc(Path(ifc_path))        # all of it: what is not assessed still hides and holds points
    _warn_without_geometry(plan.without_geometry, Path(ifc_path))
    sel = plan.select(classes)
    if not sel.any():
        raise InputError(f"{ifc_path}: no element of class {', '.join(classes or ())}")
    missing = [c for c in classes or () if not plan.select((c,)).any()]
    if missing:          # a typo beside a class that matches left its elements out without a word
        raise InputError(f"--classes: no element of class {', '.join(missing)} in {ifc_path}")
    due = read_schedule(Path(schedule), plan) if schedule is not None else {}
    as_of = as_of or model.captured_on
    if due and as_of is None:
        raise InputError("the photos carry no capture date: give --as-of to read the schedule against")
    seconds["read"] = round(time.perf_counter() - t, 3)
    al = align_plan(plan, model.origin, transform=transform)
    # the comparison runs in the plan's frame (metres, z up), whatever the model's frame is (an
    # SfM frame placed by --transform has neither), shifted to the plan's centre: a plan drawn
    # in national-grid coordinates (millions of metres) would lose its decimetres in Open3D's
    # float32 and put ICP's pivot a thousand kilometres away. Points and cameras go to it.
    v = np.concatenate([e.vertices for e in plan.elements])
    centre = np.round((v.min(0) + v.max(0)) / 2)
    plan_from_local = np.eye(4)
    plan_from_local[:3, 3] = centre
    meshes = [dataclasses.replace(e, vertices=e.vertices - centre) for e in plan.elements]
    points, cams = in_plan_frame(model, al.enu_from_plan @ plan_from_local)
    _check_plan_near_photos(meshes, cams, ifc_path, al.method, max_plan_distance_m)
    icp = None
    if refine is None:     # control points place a model to centimetres; photo GPS leaves metres
        refine = model.georegistration != "gcp" and transform is None
    if refine:
        t = time.perf_counter()
        icp = refine_icp(*observed_surface(meshes, cams, options, ground_z=ground_level(points, meshes, options)),
                         points)
        if icp.accepted:
            fixed = al.enu_from_plan @ plan_from_local @ icp.plan_fix @ np.linalg.inv(plan_from_local)
            al = PlanAlignment(fixed, al.method + "+icp", al.residuals_m,
                               al.linearisation_m, (al.note + "; " if al.note else "") + "refined by ICP")
            points, cams = in_plan_frame(model, al.enu_from_plan @ plan_from_local)
        seconds["icp"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    st = element_status(meshes, points, cams, options)
    seconds["status"] = round(time.perf_counter() - t, 3)
    _check_plan_meets_points(meshes, points, [e.status for e in st.elements], ifc_path, al.method,
                             al.enu_from_plan if model.origin is not None else None)
    states = [progress_state(e.status, due.get(e.guid), as_of) if sel[i] else "not_assessed"
              for i, e in enumerate(st.elements)]
    colours = np.array([COLOURS.get(s, (160, 160, 160)) for s in states], np.uint8)
    idx = np.nonzero(sel)[0]

    work = work_dir(out_dir)
    try:
        t = time.perf_counter()
        # plan.ply lies in the model's frame, beside points.ply, for the viewer
        ranges = _write_mesh(work / "plan.ply", [dataclasses.replace(plan.elements[i],
                                                                     vertices=al.apply(plan.elements[i].vertices))
                                                 for i in idx], colours[idx])
        _write_points(work / "unplanned.ply", model.points[st.unplanned])
        scene, lut = plan_scene(meshes)
        pixels = overlay.element_pixels(scene, lut, cams, len(meshes))
        picked = overlay.pick_views(pixels[:, idx], overlays) if overlays > 0 else []
        best_view = {i: int(np.argmax(pixels[:, i])) for i, s in enumerate(states)
                     if s in ISSUE_STATES and pixels[:, i].max() > 0}
        shown = sorted({states[i] for i in idx})
        bar_items = [(s.replace("_", " "), COLOURS[s]) for s in shown]
        written, tiles, snapshots = [], [], {}
        sha1 = _photo_sha1(model_dir)
        (work / "overlays").mkdir()
        for i in picked + sorted(set(best_view.values()) - set(picked)):
            cam, entry = cams[i], model.entries[i]
            img, why = _photo(model_dir, entry, sha1)
            if img is None:
                logger.warning("%s: %s, no overlay", entry["image"], why)
                continue
            if img.shape[:2] != (cam.height, cam.width):
                if abs(img.shape[1] / img.shape[0] - cam.width / cam.height) > 0.01:
                    logger.warning("%s: the photo is %d×%d but its camera %d×%d: no overlay", entry["image"],
                                   img.shape[1], img.shape[0], cam.width, cam.height)
                    continue
                img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            intr = entry["intrinsics"]
            img = overlay.undistort(img, cam.K, intr.get("model", ""), list(intr.get("params", [])))
            el = overlay.element_buffer(scene, lut, cam)
            el[(el >= 0) & ~sel[np.maximum(el, 0)]] = -1        # elements not assessed are not drawn
            ov = as_shown(overlay.draw_overlay(img, el, colours), cam.orientation)   # for the eye (and BCF)
            if i in best_view.values():
                snapshots[i] = png_snapshot(ov)
            if i not in picked:
                continue
            name = flat_file_name(entry["image"])           # day1/P.jpg ≠ day2/P.jpg ≠ day1__P.jpg
            if not cv2.imwrite(str(work / "overlays" / name), ov, [cv2.IMWRITE_JPEG_QUALITY, 88]):
                raise OSError(f"{work / 'overlays' / name}: could not be written")
            written.append(f"overlays/{name}")
            tiles.append(cv2.resize(ov, (480, int(round(480 * ov.shape[0] / ov.shape[1])))))
        topics = progress_topics(list(st.elements), states, best_view, cams, plan_from_local,
                                 snapshots, colours, {g: d.isoformat() for g, d in due.items()})
        if topics:
            (work / "issues.bcfzip").write_bytes(issues_bcfzip(topics, plan.project or plan.path.stem,
                                                               plan.path.name))
        if tiles:
            h = max(x.shape[0] for x in tiles)
            tiles = [cv2.copyMakeBorder(x, 0, h - x.shape[0], 0, 0, cv2.BORDER_CONSTANT, value=(255, 255, 255))
                     for x in tiles]
            while len(tiles) % 3 and len(tiles) > 3:
                tiles.append(np.full_like(tiles[0], 255))
            rows = [np.hstack(tiles[k:k + 3]) for k in range(0, len(tiles), 3)]
            sheet = np.vstack(rows + [overlay.legend(rows[0].shape[1], bar_items)])
            if not cv2.imwrite(str(work / "progress.png"), sheet):
                raise OSError(f"{work / 'progress.png'}: could not be written")
        seconds["outputs"] = round(time.perf_counter() - t, 3)

        elements = []
        for (e, s, c), vr in zip(((st.elements[i], states[i], colours[i]) for i in idx), ranges):
            d = e.to_dict()
            d.update(state=s, colour=[int(x) for x in c], plan_ply_vertices=vr,
                     planned_finish=due[e.guid].isoformat() if e.guid in due else None)
            elements.append(d)
        report = {
            "plan": str(Path(ifc_path).resolve()), "schema": plan.schema, "project": plan.project,
            "model": str(model_dir.resolve()), "frame": model.frame,
            "alignment": al.to_dict() | {"icp": icp.to_dict() if icp is not None else None,
                                         "local_origin_m": centre.tolist()},
            "schedule": str(Path(schedule).resolve()) if schedule is not None else None,
            "as_of": as_of.isoformat() if as_of else None, "photos_used": len(model.cameras),
            "photos_after_as_of": model.photos_after, "options": asdict(options),
            "density_points_per_m2": st.density_points_per_m2, "counts": {k: sum(st.elements[i].status == k for i in idx) for k in STATUSES},
            "states": {k: [states[i] for i in idx].count(k) for k in sorted({states[i] for i in idx})},
            "points_total": st.points_total, "points_on_plan": int((st.point_element >= 0).sum()),
            "points_unplanned": int(len(st.unplanned)), "elements_skipped": plan.skipped,
            "classes": list(classes) if classes else None, "elements_not_assessed": int((~sel).sum()),
            "overlays": written, "picture": "progress.png" if tiles else None,
            "issues": {"file": "issues.bcfzip" if topics else None, "topics": len(topics),
                       "elements_behind_unseen": sum(1 for i, s in enumerate(states)
                                                     if s in ISSUE_STATES and i not in best_view)},
            "elements": elements,
        }
        seconds["total"] = round(time.perf_counter() - t0, 3)
        report["seconds"] = seconds
        (work / "progress.json").write_text(json.dumps(report, indent=1))
        cols = ["guid", "ifc_class", "name", "storey", "status", "state", "planned_finish", "points",
                "expected_points", "evidence", "visible_area_m2", "area_m2"]
        with open(work / "progress.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for d in elements:
                w.writerow({k: (round(v, 3) if isinstance(v, float) else v) for k, v in d.items()})
        replace_dir(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return ProgressResult(out_dir, report)
