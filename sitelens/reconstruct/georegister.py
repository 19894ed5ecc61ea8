"""Geo-registration: WGS84 ↔ local ENU metres, and a robust similarity model → ENU.

Frames: "model" is the arbitrary SfM frame; "enu" is local east-north-up metres around a
site origin (lat, lon, alt; WGS84 ellipsoidal height as the photos give it).
A similarity maps x_enu = scale · R · x_model + t (``enu_from_model``, a 4×4 matrix).
"""
from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np
import pycolmap

from sitelens.geo.similarity import umeyama
from sitelens.io.exif import visual_right_camera, visual_up_camera

HUBER_SCALE = 3.0     # refine_upright: residuals (in σ) beyond which the loss grows linearly

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EnuOrigin:
    """Site origin; ``to_enu``/``to_wgs84`` convert (N, 3) arrays (deg, deg, m) ↔ (N, 3) metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def _frame(self):
        from sitelens.geo.earth import EnuFrame

        return EnuFrame(self.lat_deg, self.lon_deg, self.alt_m)

    def to_enu(self, lat_lon_alt: np.ndarray) -> np.ndarray:
        """(N, 3) latitude°, longitude°, altitude m → (N, 3) east, north, up metres."""
        a = np.atleast_2d(np.asarray(lat_lon_alt, dtype=float))
        return self._frame().to_enu(a[:, 0], a[:, 1], a[:, 2])

    def to_wgs84(self, enu: np.ndarray) -> np.ndarray:
        """(N, 3) east, north, up metres → (N, 3) latitude°, longitude°, altitude m."""
        lat, lon, h = self._frame().to_geodetic(np.atleast_2d(np.asarray(enu, dtype=float)))
        return np.column_stack([lat, lon, h])

    def to_crs(self, enu: np.ndarray, crs) -> np.ndarray:
        """(N, 3) east, north, up metres → (N, 3) x, y in the 2-D pyproj ``crs``, ellipsoidal height m."""
        return self._frame().to_crs(np.atleast_2d(np.asarray(enu, dtype=float)), crs)

    def utm_crs(self):
        """The WGS 84 / UTM zone of the origin (pyproj CRS; ``sitelens.geo.earth.utm_crs``)."""
        from sitelens.geo.earth import utm_crs

        return utm_crs(self.lat_deg, self.lon_deg)

    def to_dict(self) -> dict:
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "alt_m": self.alt_m}


def origin_from_fixes(lat_lon_alt: np.ndarray) -> EnuOrigin:
    """Site origin = per-axis median of the GPS fixes (robust to a stray photo). Longitudes are
    taken as differences from the first fix's, within ±180°: a site on the antimeridian (fixes
    at 179.9995° and −179.9995°) has its origin there, not at 0°."""
    x = np.array(lat_lon_alt, dtype=float).reshape(-1, 3)
    lon0 = x[0, 1]
    x[:, 1] = (x[:, 1] - lon0 + 180.0) % 360.0 - 180.0
    m = np.median(x, axis=0)
    lon = (lon0 + m[1] + 180.0) % 360.0 - 180.0
    return EnuOrigin(float(m[0]), float(lon), float(m[2]))


@dataclass(frozen=True)
class Alignment:
    """A similarity enu_from_model fitted to point pairs, with its residuals.

    enu_from_model: (4, 4) homogeneous similarity; residuals_m: (N,) metres per pair (all
    pairs, inliers or not); inliers: (N,) bool; method: "sim3_ransac" (7 DOF) or
    "levelled_4dof" (model first levelled by the cameras' up vectors, then scale, heading and
    shift: used when the cameras stand on a line, where 7 DOF are not determined).
    """

    enu_from_model: np.ndarray
    residuals_m: np.ndarray
    inliers: np.ndarray
    method: str
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def scale(self) -> float:
        return float(np.cbrt(np.linalg.det(self.enu_from_model[:3, :3])))

    @property
    def residual_median_m(self) -> float:
        return float(np.median(self.residuals_m[self.inliers])) if self.inliers.any() else float("nan")

    def apply(self, x_model: np.ndarray) -> np.ndarray:
        """(N, 3) model → (N, 3) ENU metres."""
        x = np.atleast_2d(x_model)
        return x @ self.enu_from_model[:3, :3].T + self.enu_from_model[:3, 3]

    def as_sim3d(self) -> pycolmap.Sim3d:
        s = self.scale
        return pycolmap.Sim3d(s, pycolmap.Rotation3d(self.enu_from_model[:3, :3] / s), self.enu_from_model[:3, 3])


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector a to unit vector b (3×3)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        axis = np.cross(a, p)
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _residuals(T: np.ndarray, src: np.ndarray, dst: np.ndarray, vertical: bool = True) -> np.ndarray:
    """|T src − dst| per pair (m); east/north only where ``vertical`` is False (no heights)."""
    d = src @ T[:3, :3].T + T[:3, 3] - dst
    return np.linalg.norm(d if vertical else d[:, :2], axis=1)


def _levelled_4dof(src: np.ndarray, dst: np.ndarray, up_model: np.ndarray, threshold_m: float,
                   rng: np.random.Generator, vertical: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Level the model (up_model → +z), then RANSAC a 2-D similarity on east/north and a height shift."""
    R_level = _rotation_to(up_model, np.array([0.0, 0.0, 1.0]))
    lev = src @ R_level.T
    n = len(src)
    pairs = list(itertools.combinations(range(n), 2))
    if len(pairs) > 2000:
        pairs = [tuple(rng.choice(n, 2, replace=False)) for _ in range(2000)]
    best, best_count, best_err = None, -1, np.inf
    for i, j in pairs:
        if np.linalg.norm(lev[i, :2] - lev[j, :2]) < 1e-9:
            continue
        T2 = umeyama(lev[[i, j], :2], dst[[i, j], :2])
        err = np.linalg.norm(lev[:, :2] @ T2[:2, :2].T + T2[:2, 2] - dst[:, :2], axis=1)
        inl = err < threshold_m
        c, e = int(inl.sum()), float(np.median(err))
        if c > best_count or (c == best_count and e < best_err):
            best, best_count, best_err = inl, c, e
    if best is None or best_count < 2:
        raise ValueError("no two distinct camera positions to align")
    T2 = umeyama(lev[best, :2], dst[best, :2])
    s = float(np.sqrt(abs(np.linalg.det(T2[:2, :2]))))
    T = np.eye(4)
    T[:2, :2] = T2[:2, :2]
    T[2, 2] = s
    T[:2, 3] = T2[:2, 2]
    T[2, 3] = float(np.median(dst[best, 2] - s * lev[best, 2]))
    T[:3, :3] = T[:3, :3] @ R_level
    return T, _residuals(T, src, dst, vertical) < threshold_m


@dataclass(frozen=True)
class UprightFit:
    """Result of ``refine_upright``: the refined similarity and what the prior did.

    enu_from_model: (4, 4); used: (M,) bool, which cameras' x-axes were held horizontal;
    roll_sigma_deg: the spread of those cameras' horizon tilt (robust σ, degrees) after the fit;
    sigma_h_m / sigma_v_m: per-axis GPS noise (m) estimated from the residuals and used as weights.
    """

    enu_from_model: np.ndarray
    used: np.ndarray
    roll_sigma_deg: float
    sigma_h_m: float
    sigma_v_m: float


def _params_from(T: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return np.r_[Rotation.from_matrix(T[:3, :3] / s).as_rotvec(), np.log(s), T[:3, 3]]


def _matrix_from(p: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = np.exp(p[3]) * Rotation.from_rotvec(p[:3]).as_matrix()
    T[:3, 3] = p[4:]
    return T


def refine_upright(T0: np.ndarray, src: np.ndarray, dst: np.ndarray, x_axes_model: np.ndarray, *,
                   max_roll_deg: float = 10.0, min_cameras: int = 5, min_roll_sigma_deg: float = 0.5,
                   max_roll_sigma_deg: float = 5.0, vertical: bool = True) -> UprightFit | None:
    """Refine a similarity with the gravity cue of upright photos (OpenSfM's "horizontal" prior).

    A photo held upright has its horizontal image axis level, whatever its pitch; so each
    camera's such axis (``x_axes_model``: row 0 of R_cam_from_world for a photo stored upright,
    the stored y-axis for a portrait photo stored sideways, ``cameras_horizon_model``; unit
    vectors in the model frame) should have no up component once in ENU. Jointly with the GPS pairs (src model points → dst ENU metres,
    inliers only), this least-squares fit minimises
    Σ |W (s R c_i + t − g_i)|² + Σ ((R x_j)_up / σ_roll)², with W = diag(1/σ_h, 1/σ_h, 1/σ_v)
    and σ_h, σ_v, σ_roll estimated from the residuals (two rounds), each residual under a Huber
    loss at ``HUBER_SCALE`` σ: least squares (the Gaussian maximum likelihood) within 3σ, and
    only linear growth beyond. (Soft-L1 at 3σ, used before, down-weights residuals from 1σ
    already: with exact SfM on the synthetic seeds 1/2/3 it left the centres 0.884 / 1.105 /
    0.777 % of the extent off, Huber 0.879 / 1.040 / 0.751 %.) Cameras tilted more than
    ``max_roll_deg`` (deliberately rolled shots; portrait photos whose pixels were turned
    without an EXIF Orientation to say so) are left out. Returns None when
    fewer than ``min_cameras`` look upright or their horizons spread more than
    ``max_roll_sigma_deg`` (no usable gravity cue): the 7-DOF fit then stands.
    vertical=False: the fixes carry no heights (dst's up a placeholder): only their east and
    north are fitted (σ_v infinite), so the tilt is the horizons' alone (where they fix it:
    ``horizons_fix_tilt``) and the vertical shift stays T0's. (Fitted as measured, heights all
    at 0 m levelled a site on a 5 % slope: σ_v came out 0, and the made-up heights outweighed
    the horizons, 2.9° off.)
    """
    from scipy.optimize import least_squares

    x_axes = np.asarray(x_axes_model, float)
    x_axes = x_axes / np.linalg.norm(x_axes, axis=1, keepdims=True)

    def tilts_deg(T: np.ndarray) -> np.ndarray:
        R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
        return np.degrees(np.arcsin(np.clip((x_axes @ R.T)[:, 2], -1, 1)))

    def sigmas(T: np.ndarray) -> tuple[float, float]:
        r = src @ T[:3, :3].T + T[:3, 3] - dst
        dof = max(len(src) - 7 / 3, 1.0)       # 7 parameters shared by 3 axes
        sh = float(np.sqrt((r[:, :2] ** 2).sum() / (2 * dof)))
        sv = float(np.sqrt((r[:, 2] ** 2).sum() / dof)) if vertical else math.inf
        return max(sh, 1e-3), max(sv, 1e-3)

    T = T0
    used = np.abs(tilts_deg(T)) < max_roll_deg
    if used.sum() < min_cameras:
        return None
    sigma_roll = 2.0
    sh, sv = sigmas(T)
    for _ in range(2):
        w = np.array([1 / sh, 1 / sh, 1 / sv])
        xs = x_axes[used]
        k = 1.0 / np.radians(sigma_roll)

        def residuals(p: np.ndarray) -> np.ndarray:
            M = _matrix_from(p)
            R = M[:3, :3] / np.exp(p[3])
            return np.r_[((src @ M[:3, :3].T + M[:3, 3] - dst) * w).ravel(), k * (xs @ R.T)[:, 2]]

        T = _matrix_from(least_squares(residuals, _params_from(T), loss="huber", f_scale=HUBER_SCALE).x)
        tilt = tilts_deg(T)
        used = np.abs(tilt) < max_roll_deg
        if used.sum() < min_cameras:
            return None
        mad = float(np.median(np.abs(tilt[used] - np.median(tilt[used]))))
        sigma_roll = max(1.4826 * mad, min_roll_sigma_deg)
        used &= np.abs(tilt) < 4 * sigma_roll + min_roll_sigma_deg
        sh, sv = sigmas(T)
    if sigma_roll > max_roll_sigma_deg:
        return None
    return UprightFit(T, used, sigma_roll, sh, sv)


def _upright_cost(T: np.ndarray, src: np.ndarray, dst: np.ndarray, x_axes: np.ndarray,
                  sigma_h_m: float, sigma_v_m: float, sigma_roll_deg: float) -> float:
    """``refine_upright``'s robust cost (Huber, ``HUBER_SCALE`` σ) of T over all pairs and
    cameras at the given weights: GPS residuals in σ_h / σ_v, horizon tilts in σ_roll."""
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    xs = x_axes / np.linalg.norm(x_axes, axis=1, keepdims=True)
    r = np.abs(np.r_[((src @ T[:3, :3].T + T[:3, 3] - dst) / [sigma_h_m, sigma_h_m, sigma_v_m]).ravel(),
                     (xs @ R.T)[:, 2] / np.radians(sigma_roll_deg)])
    k = HUBER_SCALE
    return float(np.where(r <= k, r**2, 2 * k * r - k**2).sum())


#: fits at most, each taking the heights of fixes without altitude from the one before
MISSING_ALTITUDE_ROUNDS = 50

#: the up component (ENU) below which the cameras' mean up counts as upside down (120° from the zenith)
UPSIDE_DOWN_Z = -0.5

#: the up component (ENU) below which a photo's top counts as towards the ground (107° from the zenith)
TOP_DOWN_Z = -0.3


def _mean_up_z(T: np.ndarray, up_model: np.ndarray) -> float:
    """Up component (ENU) of the cameras' mean up direction under T."""
    u = T[:3, :3] @ up_model
    return float(u[2] / np.linalg.norm(u))


def _with_gravity(T: np.ndarray, inl: np.ndarray, src: np.ndarray, dst: np.ndarray, x_axes: np.ndarray,
                  up_model: np.ndarray | None, threshold_m: float, rng: np.random.Generator,
                  notes: list[str], vertical: bool = True) -> tuple[np.ndarray, np.ndarray, str]:
    """The 7-DOF GPS fit T, refined by the horizon of upright photos (``refine_upright``).

    GPS fixes along a street barely fix the rotation about it: the 7-DOF fit can come out
    turned, even upside down, where the photos' horizons cannot be level. The levelled 4-DOF
    fit (cameras' mean up → ENU up) is then tried as a second start. A refined fit that leaves
    the cameras' mean up over 120° from the zenith is set aside when another does not (the
    horizon prior holds an upside-down horizon as level as an upright one); of the rest, the
    one that keeps more photos upright and more GPS fixes within threshold wins, and between
    those that tie, the one with the lower cost under common weights.
    Without an upright cue, a 7-DOF fit that leaves the cameras' mean up pointing down is
    replaced by the levelled fit. Returns (T, inliers, method) and appends to notes.
    """
    starts = [("sim3", T, inl)]
    if up_model is not None:
        try:
            T_l, inl_l = _levelled_4dof(src, dst, up_model, threshold_m, rng, vertical)
            starts.append(("levelled", T_l, inl_l))
        except ValueError:
            pass
    found = []
    for label, T0, inl0 in starts:
        if inl0.sum() < 3:
            continue
        up = refine_upright(T0, src[inl0], dst[inl0], x_axes[inl0], vertical=vertical)
        if up is None:
            continue
        inl_up = _residuals(up.enu_from_model, src, dst, vertical) < threshold_m
        found.append((int(up.used.sum()) + int(inl_up.sum()), label, up, inl_up))
    if found and up_model is not None:
        # the horizon prior holds an upside-down camera's horizon as level as an upright one's:
        # a start that came out upside down stays so. Photos are taken the right way up, so such
        # a fit gives way to one that is not (Lund 05–12 with two photos cropped: the 7-DOF
        # start ended with the cameras' mean up 170° from the zenith and won on the cost)
        right = [f for f in found if _mean_up_z(f[2].enu_from_model, up_model) >= UPSIDE_DOWN_Z]
        if right and len(right) < len(found):
            notes.append("a fit with the cameras upside down was set aside")
            found = right
    if found:
        # most photos upright and GPS fixes within threshold; between refinements that tie, the
        # one that fits better under common weights (each refinement weighs by its own σ's, so
        # its own cost is no measure: on synthetic seed 1 the 7-DOF start stopped at σ_roll
        # 1.58° with a higher common cost than the levelled start's 1.95°, and 0.22 % of the
        # extent farther from the truth)
        top = max(f[0] for f in found)
        tied = [f for f in found if f[0] == top]
        if len(tied) > 1:
            sh, sv, sr = (float(np.mean([getattr(f[2], k) for f in tied]))
                          for k in ("sigma_h_m", "sigma_v_m", "roll_sigma_deg"))
            tied.sort(key=lambda f: _upright_cost(f[2].enu_from_model, src, dst, x_axes, sh, sv, sr))
        _, label, up, inl_up = tied[0]
        by_score = len(tied) == 1 and len(found) > 1
        notes.append(f"horizon of {int(up.used.sum())} upright photos held level (tilt σ {up.roll_sigma_deg:.2f}°); "
                     f"GPS weights σ_h {up.sigma_h_m:.2f} m, "
                     + (f"σ_v {up.sigma_v_m:.2f} m" if vertical else "no heights")
                     + (("; started from the levelled fit (the 7-DOF fit left the photos tilted)" if by_score else
                         "; started from the levelled fit (it fits better than from the 7-DOF start)")
                        if label == "levelled" else ""))
        return up.enu_from_model, inl_up, "sim3_upright"
    notes.append("photos not held upright (horizons spread or tilted): no gravity prior")
    if up_model is not None and len(starts) > 1 and _mean_up_z(T, up_model) < 0 and starts[1][2].sum() >= 3:
        notes.append("the 7-DOF fit turned the cameras upside down: levelled by the cameras' up direction instead")
        return starts[1][1], starts[1][2], "levelled_4dof"
    return T, inl, "sim3_ransac"


def align_similarity(points_model: np.ndarray, points_enu: np.ndarray, *, threshold_m: float,
                     up_model: np.ndarray | None = None, x_axes_model: np.ndarray | None = None,
                     seed: int = 0, vertical: bool = True, points: str = "camera positions") -> Alignment:
    """Robust similarity enu_from_model from (N, 3) model points to (N, 3) ENU metres (N ≥ 3).

    threshold_m: inlier distance (≈ 3 × the positions' noise). Uses pycolmap's LO-RANSAC
    (``estimate_sim3d_robust``) then a least-squares refit on the inliers; falls back to the
    levelled 4-DOF fit when the points are nearly collinear and ``up_model`` is given.
    x_axes_model: (N, 3) the photos' horizontal image axes in the model frame (row 0 of
    R_cam_from_world for a photo stored upright; ``cameras_horizon_model``), one per point,
    when the points are camera centres: the fit is then refined with the horizon prior
    of upright photos (``refine_upright``), which pins the model's tilt far better than noisy
    GPS heights can; a refined fit with the cameras upside down gives way (``_with_gravity``).
    vertical=False: points_enu carry no heights (their up a placeholder, e.g. 0): residuals and
    inliers are east/north only, and the tilt comes from the horizons (``refine_upright``).
    points: what the points are, in the notes ("camera positions", "control points").
    """
    src = np.asarray(points_model, dtype=float)
    dst = np.asarray(points_enu, dtype=float)
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"need at least 3 point pairs, got {len(src)}")
    rng = np.random.default_rng(seed)
    sv = np.linalg.svd(dst - dst.mean(0), compute_uv=False)
    collinear = sv[0] <= 0 or sv[1] / sv[0] < 0.1
    notes: list[str] = []
    if collinear and up_model is not None:
        T, inl = _levelled_4dof(src, dst, up_model, threshold_m, rng, vertical)
        method = "levelled_4dof"
        notes.append(f"{points} nearly collinear: model levelled by the cameras' up direction")
    else:
        if collinear:
            notes.append(f"{points} nearly collinear and no up direction: rotation about the line is weak")
        opts = pycolmap.RANSACOptions()
        opts.max_error = float(threshold_m)
        opts.random_seed = seed
        sim = pycolmap.estimate_sim3d_robust(src, dst, opts)
        if sim is None:
            T = umeyama(src, dst)
        else:
            T = np.eye(4)
            T[:3, :] = sim["tgt_from_src"].matrix()
        inl = _residuals(T, src, dst, vertical) < threshold_m
        if inl.sum() >= 3:
            T = umeyama(src[inl], dst[inl])
            inl = _residuals(T, src, dst, vertical) < threshold_m
        method = "sim3_ransac"
        if x_axes_model is not None and inl.sum() >= 3:
            T, inl, method = _with_gravity(T, inl, src, dst, np.asarray(x_axes_model, float), up_model,
                                           threshold_m, rng, notes, vertical)
    res = _residuals(T, src, dst, vertical)
    return Alignment(enu_from_model=T, residuals_m=res, inliers=inl, method=method, notes=tuple(notes))


#: the least share (of the photos) of the horizons' weaker horizontal direction for them to fix
#: the tilt about every horizontal axis (``horizons_fix_tilt``)
HORIZON_SPREAD_MIN = 0.2


def horizons_fix_tilt(x_axes_model: np.ndarray, up_model: np.ndarray, min_share: float = HORIZON_SPREAD_MIN) -> bool:
    """Whether the photos' horizons (``cameras_horizon_model``, (N, 3) in the model frame), held
    level, fix the model's tilt about every horizontal axis. Level horizons say nothing of a turn
    about their own direction: the tilt about an axis at heading α is held by Σ sin²(φ_j − α)
    over the horizons' headings φ_j, which is the second eigenvalue of Σ x_h x_hᵀ (x_h: each
    horizon in the plane across ``up_model``). Photos facing every way: about N/2; all facing one
    way (along a street): about 0. True when it is at least ``min_share`` × N."""
    x = np.asarray(x_axes_model, float)
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    u = np.asarray(up_model, float) / np.linalg.norm(up_model)
    xh = x - np.outer(x @ u, u)
    lam = np.linalg.eigvalsh(xh.T @ xh)          # ascending: ~0 (along up), weaker, stronger
    return bool(lam[-2] >= min_share * len(x))


def cameras_tops_model(cam_from_world_rotations: list[np.ndarray], orientations: list[int] | None = None) -> np.ndarray:
    """(N, 3) unit: the way each photo's top points as shown, in the model frame: the −y camera
    axis of a photo stored upright, the −x axis of one stored turned (EXIF Orientation 6)…
    (``visual_up_camera``); orientations: each photo's EXIF Orientation, all 1 when None."""
    o = orientations or [1] * len(cam_from_world_rotations)
    return np.array([R.T @ np.asarray(visual_up_camera(k), float) for R, k in zip(cam_from_world_rotations, o)])


def cameras_up_model(cam_from_world_rotations: list[np.ndarray], orientations: list[int] | None = None) -> np.ndarray:
    """Mean 'up' direction of the photos as shown, in the model frame, unit (3,): the mean of
    ``cameras_tops_model``."""
    u = cameras_tops_model(cam_from_world_rotations, orientations).sum(0)
    return u / np.linalg.norm(u)


def cameras_horizon_model(cam_from_world_rotations: list[np.ndarray], orientations: list[int] | None = None) -> np.ndarray:
    """(N, 3) each photo's horizontal image axis as shown (its x-axis, or y for a photo stored
    turned), in the model frame: the horizon of an upright photo, for ``refine_upright``."""
    o = orientations or [1] * len(cam_from_world_rotations)
    return np.array([R.T @ np.asarray(visual_right_camera(k), float) for R, k in zip(cam_from_world_rotations, o)])


def upside_down_photos(enu_from_model: np.ndarray, cam_from_world_rotations: list[np.ndarray],
                       orientations: list[int] | None = None, max_view_z: float = 0.9,
                       min_photos: int = 3) -> tuple[int, int] | None:
    """(upside down, considered) when more than half of the photos that do not look straight
    down or up (viewing direction's ENU up component within ±max_view_z: not nadir drone photos
    or soffit shots, whose top lies in the horizontal) have their top (as shown, by their EXIF
    Orientation) towards the ground (up component below ``TOP_DOWN_Z``), else None. Photos are
    taken the right way up: most of them upside down means a model folded in mapping, or one
    turned over by its alignment (a mirrored survey, swapped axes)."""
    R = enu_from_model[:3, :3] / np.cbrt(np.linalg.det(enu_from_model[:3, :3]))
    o = orientations or [1] * len(cam_from_world_rotations)
    up_z = np.array([(R @ Rc.T @ np.asarray(visual_up_camera(k), float))[2] for Rc, k in zip(cam_from_world_rotations, o)])
    view_z = np.array([(R @ Rc.T @ np.array([0.0, 0.0, 1.0]))[2] for Rc in cam_from_world_rotations])
    level = np.abs(view_z) < max_view_z
    n_down = int((level & (up_z < TOP_DOWN_Z)).sum())
    if level.sum() >= min_photos and n_down > level.sum() / 2:
        return n_down, int(level.sum())
    return None


def folded_note(down: tuple[int, int]) -> str:
    """The georegistration note (and warning) for ``upside_down_photos``' finding."""
    return (f"{down[0]} of the {down[1]} photos not looking straight down or up come out upside down after the "
            "GPS fit: the model may be folded or mirrored (look at it in the viewer; another --seed may map it right)")


@dataclass(frozen=True)
class GeoRegistration:
    """Result of geo-registering a model.

    method: "gps" | "gcp" | "none"; origin: the site origin of the ENU frame (None for "none");
    alignment: the fitted similarity (None for "none"); per_image_residual_m: image name →
    distance (m) between its aligned camera centre and its GPS fix (gps) or control point name
    → distance between triangulated and surveyed position (gcp); reason: why "none".
    """

    method: str
    origin: EnuOrigin | None
    alignment: Alignment | None
    per_item_residual_m: dict[str, float]
    outliers: tuple[str, ...] = ()
    reason: str | None = None
    gps_noise_hint_m: float | None = None       # σ (m) of the GPS fixes: stated in EXIF, or assumed
    gps_noise_source: str | None = None          # "exif" (median of the photos' stated accuracy) | "rtk" (the
                                                 # same, of an RTK drone's XMP) | "assumed"
    fixes_enu: dict[str, np.ndarray] = field(default_factory=dict)   # name → (3,) ENU of its GPS fix
    not_used: dict[str, str] = field(default_factory=dict)           # control point → why it is not in the fit
    threshold_m: float | None = None              # the GPS fit's RANSAC inlier distance (m)
    upside_down: tuple[int, int] | None = None    # (upside down, considered) photos when most are: folded
    heights_relative: bool = False                # no GPS fix had an altitude: no vertical datum

    def to_dict(self) -> dict:
        a = self.alignment
        return {
            "method": self.method,
            "residual_median_m": (a.residual_median_m if a is not None else None),
            "residual_max_inlier_m": (float(a.residuals_m[a.inliers].max()) if a is not None and a.inliers.any() else None),
            "inliers": (int(a.inliers.sum()) if a is not None else 0),
            "pairs": (len(a.residuals_m) if a is not None else 0),
            "fit": (a.method if a is not None else None),
            "scale": (a.scale if a is not None else None),
            "enu_from_sfm": (a.enu_from_model.tolist() if a is not None else None),
            "origin": (self.origin.to_dict() if self.origin else None),
            "per_item_residual_m": self.per_item_residual_m,
            "outliers": list(self.outliers),
            "not_used": dict(self.not_used),
            "notes": list(a.notes) if a is not None else [],
            "reason": self.reason,
            "gps_sigma_m": self.gps_noise_hint_m,
            "gps_sigma_source": self.gps_noise_source,
            "gps_threshold_m": self.threshold_m,
        }


def none_registration(reason: str, not_used: dict[str, str] | None = None) -> GeoRegistration:
    logger.warning("no geo-registration: %s", reason)
    return GeoRegistration("none", None, None, {}, reason=reason, not_used=dict(not_used or {}))


def register_to_gps(rec: pycolmap.Reconstruction, fixes: dict[str, tuple[float, float, float | None]], *,
                    threshold_m: float = 15.0, min_pairs: int = 3, seed: int = 0,
                    gps_sigma_m: float = 5.0, upright_prior: bool = True,
                    orientations: dict[str, int] | None = None) -> GeoRegistration:
    """Fit enu_from_model between registered camera centres and their EXIF GPS fixes.

    fixes: image name → (lat°, lon°, alt m or None). A photo more than 5 km from the fixes'
    median is "another place": listed in outliers and not used. Identical fixes on every photo
    (spread < 1 m) give method "none" with that reason. upright_prior: refine with the
    horizon of upright photos (``refine_upright``) where they are upright. orientations: image
    name → EXIF Orientation (1 when not given): a portrait photo stored sideways has its up and
    horizon along the camera's x and y axes, not y and x. Does not modify ``rec``.
    """
    names = [rec.images[i].name for i in sorted(rec.reg_image_ids())]
    have = [n for n in names if n in fixes]
    if len(have) < min_pairs:
        return none_registration(f"only {len(have)} registered photos carry GPS (need {min_pairs})")
    lla = np.array([[fixes[n][0], fixes[n][1], np.nan if fixes[n][2] is None else fixes[n][2]] for n in have])
    no_alt = np.isnan(lla[:, 2])
    if no_alt.all():
        lla[:, 2] = 0.0
    else:
        lla[no_alt, 2] = np.nanmedian(lla[:, 2])
    origin = origin_from_fixes(lla)
    enu = origin.to_enu(lla)
    far = np.linalg.norm(enu[:, :2], axis=1) > 5000.0
    outliers = [n for n, f in zip(have, far) if f]
    if outliers:
        logger.warning("GPS of %d photos is > 5 km from the others (another place?): %s", len(outliers), ", ".join(outliers))
    keep = ~far
    have = [n for n, k in zip(have, keep) if k]
    enu = enu[keep]
    no_alt = no_alt[keep]
    if len(have) < min_pairs:
        return none_registration(f"only {len(have)} registered photos carry usable GPS (need {min_pairs})")
    spread = float(np.linalg.norm(enu[:, :2] - np.median(enu[:, :2], axis=0), axis=1).max())
    if spread < 1.0:
        return none_registration(f"all {len(have)} GPS fixes coincide (spread {spread:.2f} m): "
                                 "no scale or heading can be taken from them")
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    centres = np.array([by_name[n].projection_center() for n in have])
    rots = [by_name[n].cam_from_world().rotation.matrix() for n in have]
    turns = [(orientations or {}).get(n, 1) for n in have]
    up = cameras_up_model(rots, turns)
    horizon = cameras_horizon_model(rots, turns) if upright_prior else None
    # no heights at all, and the photos' horizons fix the tilt about every horizontal axis: fitted
    # east/north only, tilted by the horizons (with every fix put at 0 m and fitted as if
    # measured, a site on a 5 % slope came out level, 2.9° off); the heights are the fit's, its
    # cameras at 0 m (median). Horizons all alike (photos along a street, facing one way) leave
    # the pitch about them free: the fixes' common height holds it, as for a partial lack
    by_horizons = bool(no_alt.all()) and horizon is not None and horizons_fix_tilt(horizon, up)
    a = align_similarity(centres, enu, threshold_m=threshold_m, up_model=up, x_axes_model=horizon, seed=seed,
                         vertical=not by_horizons)
    if by_horizons:
        T = a.enu_from_model.copy()
        T[2, 3] -= float(np.median(a.apply(centres)[:, 2]))
        a = replace(a, enu_from_model=T)
    elif no_alt.any():
        # a fix without altitude holds its photo horizontally only: its height is taken from the
        # fit itself and the fit made again, until the heights settle (the median altitude put
        # in at first would tilt a street that climbs: 5.8° on Lund with 3 of 8 photos without one).
        # Their residuals (reported, and the inlier test) are then horizontal
        for _ in range(MISSING_ALTITUDE_ROUNDS):
            z = a.apply(centres[no_alt])[:, 2]
            if np.abs(z - enu[no_alt, 2]).max() < 0.01:
                break
            enu[no_alt, 2] = z
            a = align_similarity(centres, enu, threshold_m=threshold_m, up_model=up, x_axes_model=horizon, seed=seed)
    if no_alt.any():
        enu[no_alt, 2] = a.apply(centres[no_alt])[:, 2]      # their residuals: horizontal
        res_now = _residuals(a.enu_from_model, centres, enu)
        a = replace(a, residuals_m=res_now, inliers=res_now < threshold_m)
        a = replace(a, notes=a.notes + ((f"{int(no_alt.sum())} GPS fixes without altitude: held horizontally only",)
                                        if not no_alt.all() else
                                        ("no GPS fix has an altitude: heights are relative (the cameras at 0 m on "
                                         "average), not above sea level; the GPS residuals are horizontal",)))
    if a.inliers.sum() < min_pairs:
        return none_registration(f"GPS alignment found only {int(a.inliers.sum())} consistent photos "
                                 f"within {threshold_m} m")
    down = upside_down_photos(a.enu_from_model, rots, turns)
    if down is not None:
        a = replace(a, notes=a.notes + (folded_note(down),))
    res = {n: float(r) for n, r in zip(have, a.residuals_m)}
    outliers += [n for n, i in zip(have, a.inliers) if not i]
    return GeoRegistration("gps", origin, a, res, tuple(outliers), fixes_enu=dict(zip(have, enu)), upside_down=down,
                           heights_relative=bool(no_alt.all()), gps_noise_hint_m=gps_sigma_m, threshold_m=threshold_m)
