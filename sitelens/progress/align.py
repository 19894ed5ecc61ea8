"""Place the as-planned IFC model in the as-built model's frame: ``enu_from_plan`` (4 × 4).

Ways, in the order ``align_plan`` tries them when no transform file is given:

1. ``map_conversion``: the IFC's ``IfcMapConversion`` (project → map grid of a projected CRS)
   → WGS84 (pyproj) → the model's ENU frame.
2. ``site_reference``: ``IfcSite`` reference latitude/longitude/elevation with the context's true
   north (what most authoring tools write) → the model's ENU frame.
3. ``transform``: a file ``{"enu_from_plan": 4×4}`` or ``{"pairs": [{"plan_m": [x, y, z],
   "enu_m": [e, n, u]}, …]}`` (≥ 3 pairs, finite metres, neither side's points collinear; rigid
   fit, IFC being metric, unless ``"scale": true``), e.g. surveyed corners of built elements.

Both georeferenced ways are exact chains through pyproj; the result is the rigid
transform fitted to the chain over the plan's bounding box, whose largest deviation from the
chain is reported (``linearisation_m``, millimetres on a building site). Heights: the IFC's
elevations and the model origin's altitude are taken to be in the same vertical datum (EXIF
GPS altitude is above sea level, like an IFC's orthometric height).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from itertools import product
from pathlib import Path

import numpy as np

from sitelens.errors import FormatError, InputError
from sitelens.geo.similarity import umeyama
from sitelens.io.ifc import IfcPlan
from sitelens.jsonio import read_json
from sitelens.reconstruct.georegister import EnuOrigin

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanAlignment:
    """enu_from_plan (4, 4): plan project-frame metres → the as-built model's ENU metres.

    method: map_conversion | site_reference | transform | pairs; residuals_m: per pair (pairs
    only); linearisation_m: largest gap between the georeference chain and the 4 × 4 over the
    plan's bounding box (georeferenced methods only)."""

    enu_from_plan: np.ndarray
    method: str
    residuals_m: tuple[float, ...] = ()
    linearisation_m: float | None = None
    note: str = ""

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) plan metres → (N, 3) ENU metres."""
        x = np.asarray(xyz, float)
        return x @ self.enu_from_plan[:3, :3].T + self.enu_from_plan[:3, 3]

    def to_dict(self) -> dict:
        return {"method": self.method, "enu_from_plan": self.enu_from_plan.tolist(),
                "residuals_m": list(self.residuals_m), "linearisation_m": self.linearisation_m, "note": self.note}


def _bbox_samples(plan: IfcPlan) -> np.ndarray:
    v = np.concatenate([e.vertices for e in plan.elements])
    lo, hi = v.min(0), v.max(0)
    return np.array([lo + (hi - lo) * np.array(t) for t in product((0, 0.5, 1), repeat=3)])


def _fit_chain(plan: IfcPlan, chain, method: str, note: str, entity: str) -> PlanAlignment:
    """The rigid 4 × 4 fitted to ``chain`` (plan metres (N, 3) → model ENU metres (N, 3)) over
    the plan's bounding box. FormatError naming the IFC file and ``entity`` (the georeference
    that gave the chain) where the chain gives a point that is not finite: pyproj returns
    infinity for a point outside its CRS's domain (Eastings 3.9e10), an elevation of 1e300 m
    overflows, and the fit would fail with a traceback or place the plan nowhere."""
    src = _bbox_samples(plan)
    with np.errstate(over="ignore", invalid="ignore"):
        dst = np.asarray(chain(src), float)
    if dst.shape != src.shape or not np.isfinite(dst).all():
        raise FormatError(f"{plan.path}: {entity} puts the plan at no finite place on Earth (a coordinate "
                          "outside the CRS's area, or a height or position too large): fix it, or give --transform")
    T = umeyama(src, dst, with_scale=False)   # the plan is metric: rigid
    lin = float(np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1).max())
    if not (np.isfinite(T).all() and np.isfinite(lin)):
        raise FormatError(f"{plan.path}: {entity} gives no usable placement of the plan: fix it, or give --transform")
    return PlanAlignment(T, method, (), lin, note)


def _map_conversion_chain(plan: IfcPlan, origin: EnuOrigin):
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    mc = plan.map_conversion
    try:
        crs = CRS.from_user_input(mc.crs)
        to_wgs = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    except CRSError as e:
        raise InputError(f"{plan.path}: IfcMapConversion names a CRS pyproj does not know ({mc.crs!r})") from e
    if not crs.is_projected:       # Eastings/Northings in degrees: the chain below would be meaningless
        raise InputError(f"{plan.path}: IfcMapConversion's target CRS {mc.crs!r} is not a projected (map) CRS")
    if not (np.isfinite(mc.scale) and mc.scale > 0):
        raise InputError(f"{plan.path}: IfcMapConversion's Scale must be a positive number, got {mc.scale}")
    n = np.hypot(mc.x_axis_abscissa, mc.x_axis_ordinate)
    # IFC's default axis (1, 0) where the file gives none, or a zero one (as ifcopenshell reads it)
    c, s = (mc.x_axis_abscissa / n, mc.x_axis_ordinate / n) if n > 0 and np.isfinite(n) else (1.0, 0.0)
    # map units = E0 + Scale · R · project (file units); meshes are in metres. Map units are
    # IfcProjectedCRS.MapUnit, else the CRS's axis unit where Scale is the project unit over it
    # (GRF005: a millimetre file with Eastings in metres, Scale 0.001 × the grid factor), else the
    # project's length unit (IFC4: a millimetre file's Eastings in millimetres): see
    # sitelens.io.ifc._map_unit_m; pyproj takes the CRS's own axis unit (0.3048006 m for US survey feet)
    k = mc.scale / plan.length_unit_m
    axes = crs.axis_info
    crs_unit_m = float(axes[0].unit_conversion_factor) if axes else 1.0
    to_crs = mc.map_unit_m / crs_unit_m

    def chain(p: np.ndarray) -> np.ndarray:
        e = (mc.eastings + k * (c * p[:, 0] - s * p[:, 1])) * to_crs
        nn = (mc.northings + k * (s * p[:, 0] + c * p[:, 1])) * to_crs
        # heights (metres): the orthogonal height is in map units; Scale is left out of z, because
        # a grid scale factor is horizontal (IFC4X3 gives it its own FactorZ for that reason)
        h = mc.orthogonal_height * mc.map_unit_m + p[:, 2]
        lon, lat = to_wgs.transform(e, nn)
        return origin.to_enu(np.column_stack([lat, lon, h]))
    return chain


def _site_reference_chain(plan: IfcPlan, origin: EnuOrigin):
    sr = plan.site
    a, b = sr.true_north_xy              # in the project frame (the context's TrueNorth)
    north, east = np.array([a, b]), np.array([b, -a])
    site_origin = sr.placement[:3, 3]    # where RefLatitude/RefLongitude are, in the project frame
    local = EnuOrigin(sr.lat_deg, sr.lon_deg, sr.elevation_m)

    def chain(p: np.ndarray) -> np.ndarray:
        d = p - site_origin
        enu_site = np.column_stack([d[:, :2] @ east, d[:, :2] @ north, d[:, 2]])
        return origin.to_enu(local.to_wgs84(enu_site))
    return chain


#: Keys of progress.json's "alignment" beside its enu_from_plan, taken (and passed over) in a
#: --transform file: the alignment of an earlier run places the plan again.
ALIGNMENT_NOTES = frozenset({"method", "residuals_m", "linearisation_m", "note", "icp", "local_origin_m"})

#: A --transform pair that lies farther than this (plan metres) from the fit is warned of: hand-picked pairs
#: between a plan and a photo model agree to a few decimetres, surveyed ones to centimetres.
PAIR_RESIDUAL_WARN_M = 0.5


def _from_file(path: Path) -> PlanAlignment:
    d = read_json(path, "a plan transform")
    if not isinstance(d, dict):
        raise FormatError(f"{path}: expected a JSON object with 'enu_from_plan' or 'pairs'")
    if ("enu_from_plan" in d) == ("pairs" in d):
        raise FormatError(f"{path}: give one of 'enu_from_plan' (a 4×4 matrix) or 'pairs' (with 'scale'), "
                          + ("not both" if "enu_from_plan" in d else "got neither"))
    known = {"enu_from_plan"} if "enu_from_plan" in d else {"pairs", "scale"}
    # (beside a matrix, what progress.json's "alignment" says of it: that object serves again)
    unknown = sorted(set(d) - known - (ALIGNMENT_NOTES if "enu_from_plan" in d else set()))
    if unknown:                          # a misspelt "scale" would fit without one, unsaid
        raise FormatError(f"{path}: unknown key {unknown[0]!r} beside {sorted(known & set(d))[0]!r} "
                          f"(it takes {', '.join(repr(k) for k in sorted(known))}"
                          + (", and the other keys of a progress.json alignment)" if "enu_from_plan" in d else ")"))
    if not isinstance(d.get("scale", False), bool):
        raise FormatError(f"{path}: 'scale' must be true or false, got {d['scale']!r}")
    if "enu_from_plan" in d:
        try:
            T = np.asarray(d["enu_from_plan"], float)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if (T.shape != (4, 4) or not np.isfinite(T).all() or abs(np.linalg.det(T[:3, :3])) < 1e-9
                or not np.allclose(T[3], [0, 0, 0, 1])):
            raise FormatError(f"{path}: 'enu_from_plan' must be an invertible 4×4 matrix of numbers "
                              "with last row [0, 0, 0, 1]")
        M = T[:3, :3]
        det = float(np.linalg.det(M))
        if det < 0 or not np.allclose(M.T @ M, np.cbrt(det) ** 2 * np.eye(3), rtol=1e-3, atol=1e-6 * np.cbrt(det) ** 2):
            raise FormatError(f"{path}: 'enu_from_plan' must be a similarity (rotation, one scale, shift): "
                              "no mirroring, shear or per-axis scale")
        return PlanAlignment(T, "transform")
    pairs = d.get("pairs")
    if not isinstance(pairs, list) or len(pairs) < 3:
        raise FormatError(f"{path}: 'pairs' must list at least 3 {{plan_m, enu_m}} pairs")
    try:
        src = np.array([p["plan_m"] for p in pairs], float)
        dst = np.array([p["enu_m"] for p in pairs], float)
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(f"{path}: every pair needs 'plan_m' and 'enu_m' as [x, y, z] metres ({e})") from e
    if src.shape[1:] != (3,) or dst.shape[1:] != (3,):
        raise FormatError(f"{path}: 'plan_m' and 'enu_m' must be [x, y, z]")
    for i in range(len(pairs)):          # Python's json reads NaN and Infinity
        for key, a in (("plan_m", src), ("enu_m", dst)):
            if not np.isfinite(a[i]).all():
                raise InputError(f"{path}: pair {i + 1}: {key} must be finite numbers")
    for key, a in (("plan_m", src), ("enu_m", dst)):
        with np.errstate(over="ignore", invalid="ignore"):
            c = a - a.mean(0)
        if not np.isfinite(c).all() or np.abs(c).max() > 1e12:
            raise InputError(f"{path}: the pairs' {key} points lie too far apart to be metres on one site")
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[0] <= 1e-9 * max(1.0, float(np.abs(a).max())):
            raise InputError(f"{path}: the pairs' {key} points are all in one place: they fix no transform")
        if sv[1] / sv[0] < 1e-3:
            raise InputError(f"{path}: the pairs' {key} points are collinear (on one line): they fix no transform "
                             "(the rotation about their line is not determined)")
    T = umeyama(src, dst, with_scale=d.get("scale", False))
    with np.errstate(over="ignore", invalid="ignore"):
        scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    if not (np.isfinite(T).all() and np.isfinite(scale) and scale > 0):
        raise InputError(f"{path}: the pairs fit no transform (scale {scale:g}): check that each plan_m "
                         "matches its enu_m")
    res = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)
    worst = int(np.argmax(res))
    if res[worst] / scale > PAIR_RESIDUAL_WARN_M:       # in plan metres (a model in SfM units has its scale)
        logger.warning("%s: pair %d lies %.2f m (on the plan) from where the fitted transform puts it (median "
                       "of the pairs %.2f m): check that each plan_m matches its enu_m", path, worst + 1,
                       res[worst] / scale, float(np.median(res)) / scale)
    return PlanAlignment(T, "pairs", tuple(float(r) for r in res))


def align_plan(plan: IfcPlan, origin: EnuOrigin | None, *, transform: Path | None = None) -> PlanAlignment:
    """enu_from_plan for the model whose ENU origin is ``origin`` (None: model not georeferenced).

    Raises InputError when neither a transform file nor (with a georeferenced model) the IFC's
    georeference gives one, and FormatError (naming the file, entity and attribute) where that
    georeference is incomplete or out of range (``IfcPlan.georef_error``).
    """
    if transform is not None:
        return _from_file(Path(transform))
    if origin is None:
        raise InputError("the as-built model is not georeferenced: give --transform "
                         "(a 4×4 enu_from_plan, or plan/model point pairs)")
    if plan.georef_error is not None:
        raise FormatError(f"{plan.georef_error}: the IFC's georeference cannot place the plan; fix it, or give "
                          "--transform")
    if plan.map_conversion is not None:
        return _fit_chain(plan, _map_conversion_chain(plan, origin), "map_conversion",
                          f"IfcMapConversion to {plan.map_conversion.crs}",
                          f"IfcMapConversion to {plan.map_conversion.crs} (Eastings, Northings, OrthogonalHeight)")
    if plan.site is not None:
        return _fit_chain(plan, _site_reference_chain(plan, origin), "site_reference",
                          "IfcSite reference point and true north", "IfcSite (RefLatitude, RefLongitude, RefElevation)")
    raise InputError(f"{plan.path}: the IFC states no georeference (no IfcMapConversion, no IfcSite "
                     "latitude/longitude): give --transform")


@dataclass(frozen=True)
class IcpRefinement:
    """A similarity correction ``plan_fix`` (4, 4) in the frame ICP ran in (the pipeline's: the
    plan's, shifted to its centre ``local_origin_m``; model_from_local becomes
    model_from_local @ plan_fix), from ICP of the as-built points onto the plan's surfaces; rms of the distance from the points to the nearest surface
    sample (Open3D's evaluation; metres, points within the last correspondence distance) before and after; ``scale``:
    plan size / as-built size (a GPS-aligned model's scale is only as good as its GPS)."""

    plan_fix: np.ndarray
    accepted: bool
    rms_before_m: float
    rms_after_m: float
    fitness: float
    shift_m: float
    rotation_deg: float
    scale: float
    note: str = ""

    def to_dict(self) -> dict:
        def num(x: float) -> float | None:
            return None if not np.isfinite(x) else x
        return {"accepted": self.accepted, "plan_fix": self.plan_fix.tolist(), "rms_before_m": num(self.rms_before_m),
                "rms_after_m": num(self.rms_after_m), "fitness": self.fitness, "shift_m": self.shift_m,
                "rotation_deg": self.rotation_deg, "scale": self.scale, "note": self.note}


def refine_icp(surface_xyz: np.ndarray, surface_normals: np.ndarray, points: np.ndarray, *,
               coarse_m: tuple[float, ...] = (2.0, 1.0), fine_m: tuple[float, ...] = (1.0, 0.5, 0.25),
               max_shift_m: float = 5.0, max_rotation_deg: float = 10.0, max_scale_change: float = 0.1,
               min_samples: int = 50) -> IcpRefinement:
    """ICP (Open3D) of the as-built points onto samples of the plan's surfaces, both in the plan's
    frame (metres, z up): rigid point-to-plane with a Tukey loss over ``coarse_m`` correspondence distances,
    then point-to-point with scale over ``fine_m`` (it holds on to edges and corners; a last
    point-to-plane stage let the plan slide up and down its walls, 0.43 against 0.29 m of height
    error on a GPS-aligned synthetic model). What the photos' GPS leaves (a metre of
    shift, a degree or two, a few per cent of scale) is taken out; a correction beyond the
    limits is refused (the plan or the model is placed wrongly, not just loosely); with fewer than
    ``min_samples`` seen surface samples or as-built points, ICP is not tried (not accepted)."""
    import open3d as o3d

    short = [f"{n} {what}" for n, what in ((len(surface_xyz), "samples of the plan's surfaces seen by the photos"),
                                           (len(points), "as-built points")) if n < min_samples]
    if short:                # name the count that is short (both, where both are)
        return IcpRefinement(np.eye(4), False, float("nan"), float("nan"), 0.0, 0.0, 0.0, 1.0,
                             "ICP not tried: only " + " and ".join(short)
                             + f" (need {min_samples}); the plan is kept where its georeference put it")
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(surface_xyz, float)))
    tgt.normals = o3d.utility.Vector3dVector(np.asarray(surface_normals, float))
    reg = o3d.pipelines.registration
    last = fine_m[-1]
    before = reg.evaluate_registration(src, tgt, last, np.eye(4))
    T = np.eye(4)
    crit = reg.ICPConvergenceCriteria(max_iteration=40)
    for d in coarse_m:
        T = reg.registration_icp(src, tgt, d, T, reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d)),
                                 crit).transformation
    for d in fine_m:
        T = reg.registration_icp(src, tgt, d, T, reg.TransformationEstimationPointToPoint(with_scaling=True),
                                 crit).transformation
    after = reg.evaluate_registration(src, tgt, last, T)
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / scale
    shift = float(np.linalg.norm(T[:3, 3]))
    rot = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    fix = np.linalg.inv(T)            # ICP moved the points onto the plan: move the plan instead
    ok = (shift <= max_shift_m and rot <= max_rotation_deg and abs(scale - 1) <= max_scale_change
          and after.fitness >= before.fitness * 0.9)
    note = "" if ok else (f"ICP correction refused ({shift:.2f} m, {rot:.1f}°, scale {scale:.3f}, fitness "
                          f"{before.fitness:.2f} → {after.fitness:.2f}): the plan is kept where its georeference put it")
    return IcpRefinement(fix if ok else np.eye(4), ok, float(before.inlier_rmse), float(after.inlier_rmse),
                         float(after.fitness), shift, rot, scale, note)
