"""ENU conversion and robust similarity alignment."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sitelens.reconstruct.georegister import EnuOrigin, align_similarity


def test_enu_round_trip_and_scale():
    o = EnuOrigin(55.7, 13.2, 30.0)
    lla = np.array([[55.7, 13.2, 30.0], [55.701, 13.2, 30.0], [55.7, 13.201, 35.0]])
    enu = o.to_enu(lla)
    assert np.allclose(enu[0], 0, atol=1e-6)
    assert enu[1, 1] == pytest.approx(111.337, abs=0.05)  # 0.001° of latitude ≈ 111.3 m at 55.7°N
    assert enu[2, 0] == pytest.approx(62.88, abs=0.1) and enu[2, 2] == pytest.approx(5.0, abs=0.01)
    assert np.allclose(o.to_wgs84(enu), lla, atol=1e-9)


def _sim(rng, n=20):
    R = Rotation.random(random_state=3).as_matrix()
    s, t = 7.5, np.array([100.0, -40.0, 3.0])
    src = rng.normal(size=(n, 3)) * [5, 5, 1]
    return src, s * src @ R.T + t, s, R, t


def test_similarity_recovered_with_outliers():
    rng = np.random.default_rng(0)
    src, dst, s, R, t = _sim(rng)
    noisy = dst + rng.normal(0, 0.05, dst.shape)
    noisy[:4] += rng.normal(0, 30, (4, 3))                       # 4 gross GPS errors
    a = align_similarity(src, noisy, threshold_m=0.5)
    assert a.method == "sim3_ransac"
    assert not a.inliers[:4].any() and a.inliers[4:].all()
    assert a.scale == pytest.approx(s, rel=0.01)
    assert np.abs(a.apply(src) - dst)[4:].max() < 0.2
    assert a.residual_median_m < 0.15


def test_collinear_cameras_use_levelled_fit():
    rng = np.random.default_rng(1)
    line = np.column_stack([np.linspace(0, 50, 15), np.zeros(15), np.full(15, 1.6)])  # a street walk, ENU
    yaw = np.radians(30)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    tilt = Rotation.from_euler("x", 40, degrees=True).as_matrix()    # model frame is tilted
    src = (line @ R.T) @ tilt.T / 4.0
    up_model = tilt @ np.array([0, 0, 1.0])
    a = align_similarity(src, line + rng.normal(0, 0.3, line.shape), threshold_m=2.0, up_model=up_model)
    assert a.method == "levelled_4dof"
    assert np.abs(a.apply(src) - line).max() < 0.6
    assert a.scale == pytest.approx(4.0, rel=0.02)


def _ring(rng, n=36, roll_deg=3.0, portrait=()):
    """Cameras on a ring looking inwards, x-axes level up to a random roll (ENU)."""
    from sitelens.synth.photos import look_at

    c, x = [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        ci = np.array([27 * np.cos(a), 27 * np.sin(a), 1.6 + 6 * (i % 3 == 0)])
        R = look_at(ci, np.array([0, 0, 4.0]), rng.uniform(-roll_deg, roll_deg) + (90 if i in portrait else 0))
        c.append(ci)
        x.append(R[0])
    return np.array(c), np.array(x)


def test_upright_prior_levels_the_model_better_than_gps_alone():
    errs_sim, errs_up, tilt_sim, tilt_up = [], [], [], []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        c, x = _ring(rng, portrait=(4, 17))
        gps = c + np.column_stack([rng.normal(0, 2, (len(c), 2)), rng.normal(0, 3, len(c))])
        M = Rotation.random(random_state=seed).as_matrix()
        src, xm = 0.25 * c @ M.T + [3, -1, 2], x @ M.T                # the SfM frame
        a = align_similarity(src, gps, threshold_m=15.0)
        b = align_similarity(src, gps, threshold_m=15.0, x_axes_model=xm)
        assert a.method == "sim3_ransac" and b.method == "sim3_upright"
        for al, e, tl in ((a, errs_sim, tilt_sim), (b, errs_up, tilt_up)):
            e.append(np.linalg.norm(al.apply(src) - c, axis=1).mean())
            up = al.enu_from_model[:3, :3] @ (M @ [0, 0, 1.0])        # the true up, carried through
            tl.append(np.degrees(np.arccos(up[2] / np.linalg.norm(up))))
    # two portrait photos (x-axis vertical) are rejected, not averaged in: tilt stays small
    assert np.mean(tilt_up) < 0.5 * np.mean(tilt_sim)
    assert np.mean(tilt_up) < 1.0
    assert np.mean(errs_up) < 0.9 * np.mean(errs_sim)


def test_upright_prior_declined_for_rolled_photos():
    rng = np.random.default_rng(5)
    c, x = _ring(rng, roll_deg=40.0)                                  # horizons anywhere: no cue
    gps = c + rng.normal(0, 1.0, c.shape)
    b = align_similarity(c, gps, threshold_m=10.0, x_axes_model=x)
    assert b.method == "sim3_ransac"
    assert any("no gravity prior" in n for n in b.notes)


def test_refinements_that_tie_are_told_apart_by_their_cost_under_common_weights(monkeypatch):
    """Each upright refinement weighs by its own σ's; two that keep as many photos and fixes
    are compared under the same weights, and the better fit wins whichever start it came from
    (the 7-DOF start used to win every tie: 0.22 % of the extent off on synthetic seed 1)."""
    import sitelens.reconstruct.georegister as G

    rng = np.random.default_rng(3)
    src = rng.uniform(-30, 30, (30, 3))
    src[:, 2] *= 0.1
    dst = src + rng.normal(0, [1.5, 1.5, 2.5], src.shape)
    x_axes = np.c_[np.cos(np.linspace(0, 6, 30)), np.sin(np.linspace(0, 6, 30)), np.zeros(30)]
    good, bad = np.eye(4), np.eye(4)
    bad[:3, :3] = Rotation.from_euler("x", 2.0, degrees=True).as_matrix()       # tilted by 2°
    fits = iter([G.UprightFit(bad, np.ones(30, bool), 1.6, 1.5, 2.5),          # the 7-DOF start's
                 G.UprightFit(good, np.ones(30, bool), 2.0, 1.5, 2.5)])        # the levelled start's
    monkeypatch.setattr(G, "refine_upright", lambda *a, **k: next(fits))
    notes: list[str] = []
    T, _, method = G._with_gravity(np.eye(4), np.ones(30, bool), src, dst, x_axes, np.array([0, 0, 1.0]),
                                   15.0, np.random.default_rng(0), notes)
    assert method == "sim3_upright" and np.allclose(T, good), notes
    assert "it fits better than from the 7-DOF start" in notes[0]
    assert G._upright_cost(good, src, dst, x_axes, 1.5, 2.5, 1.8) < G._upright_cost(bad, src, dst, x_axes, 1.5, 2.5, 1.8)


def test_upright_refinement_is_least_squares_within_three_sigma_and_robust_beyond():
    """Huber at 3σ: where every residual is within 3σ the refinement is the weighted least-squares
    (Gaussian maximum-likelihood) fit (to a millimetre here; the σ's it reports are re-estimated
    after its last solve; soft-L1, which down-weights residuals from 1σ already, is 14 mm off);
    a fix 20 m off (about 7σ once σ_h grows with it) moves the fit far less than it would move
    least squares."""
    from scipy.optimize import least_squares

    import sitelens.reconstruct.georegister as G

    rng = np.random.default_rng(7)
    c, x = _ring(rng, roll_deg=2.0)
    noise = np.clip(rng.normal(0, 1, c.shape), -1.5, 1.5) * [2.0, 2.0, 3.0]    # all well within 3σ
    gps = c + noise
    fit = G.refine_upright(np.eye(4), c, gps, x)
    assert fit is not None and fit.used.all()
    def least_squares_fit(fixes, f, **kw):
        """The plain weighted least-squares fit of c to fixes at f's σ's, and its residuals (in σ)."""
        w = 1 / np.array([f.sigma_h_m, f.sigma_h_m, f.sigma_v_m])
        k = 1 / np.radians(f.roll_sigma_deg)

        def res(p):
            M = G._matrix_from(p)
            return np.r_[((c @ M[:3, :3].T + M[:3, 3] - fixes) * w).ravel(), k * (x @ (M[:3, :3] / np.exp(p[3])).T)[:, 2]]
        return G._matrix_from(least_squares(res, G._params_from(f.enu_from_model), **kw).x), res

    ls, res = least_squares_fit(gps, fit, xtol=1e-12, ftol=1e-12)
    assert np.abs(res(G._params_from(fit.enu_from_model))).max() < G.HUBER_SCALE
    assert np.abs(ls[:3, 3] - fit.enu_from_model[:3, 3]).max() < 1e-3          # metres
    assert np.abs(ls[:3, :3] - fit.enu_from_model[:3, :3]).max() < 1e-3

    bad = gps.copy()
    bad[0] += [20.0, 0, 0]                                                       # 20 m east
    moved = G.refine_upright(np.eye(4), c, bad, x)
    ls_bad, _ = least_squares_fit(bad, moved)                  # the same fixes, the same σ's

    def shift(T):
        return np.linalg.norm(c @ T[:3, :3].T + T[:3, 3] - (c @ fit.enu_from_model[:3, :3].T + fit.enu_from_model[:3, 3]),
                              axis=1).mean()
    assert shift(moved.enu_from_model) < 0.6 * shift(ls_bad)


def _street(rng, n=12, turn=()):
    """cam_from_world rotations of photos walking north on a straight street, looking north and
    held level, in a rotated and scaled SfM frame; the photos in ``turn`` are portrait shots
    stored as a phone stores them (pixels sideways, EXIF Orientation 6 or 8: the camera frame of
    the stored pixels is rolled ∓90° about the optical axis)."""
    C = np.c_[rng.normal(0, 0.3, n), np.linspace(0, 45, n), np.full(n, 1.6)]
    R_land = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)    # x east, y down, z north
    roll = {6: Rotation.from_euler("z", -90, degrees=True).as_matrix(),  # stored from shown: x = down
            8: Rotation.from_euler("z", 90, degrees=True).as_matrix()}   # x = up
    M = Rotation.from_euler("zx", [40, -90], degrees=True).as_matrix()  # model from ENU
    rots, orient = [], []
    for i in range(n):
        o = turn[i % len(turn)] if turn else 1
        R = (roll[o] if o != 1 else np.eye(3)) @ R_land
        rots.append(R @ M.T)
        orient.append(o)
    return 0.5 * C @ M.T, C, rots, orient, M


@pytest.mark.parametrize("turn", [(6,), (8,), (1, 6, 8)])
def test_portrait_photos_stored_sideways_keep_a_collinear_walk_upright(turn):
    """A straight walk (GPS nearly collinear) is levelled by the photos' up direction; photos
    stored sideways (EXIF Orientation 6/8, which COLMAP does not apply) have that up along their
    camera x-axis. Taken as −y, the model came out tipped 90°."""
    from sitelens.io.exif import visual_up_camera
    from sitelens.reconstruct.georegister import cameras_horizon_model, cameras_up_model

    rng = np.random.default_rng(2)
    src, C, rots, orient, M = _street(rng, turn=turn)
    gps = C + np.c_[rng.normal(0, 0.5, (len(C), 2)), rng.normal(0, 1, len(C))]
    for o, R in zip(orient, rots):   # the stored frame really is rolled: its shown-up is world up
        assert (R.T @ np.asarray(visual_up_camera(o))) @ (M @ [0, 0, 1.0]) == pytest.approx(1.0)
    a = align_similarity(src, gps, threshold_m=15, up_model=cameras_up_model(rots, orient),
                         x_axes_model=cameras_horizon_model(rots, orient))
    up = a.enu_from_model[:3, :3] @ (M @ [0, 0, 1.0]) / a.scale
    assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 3.0
    assert np.linalg.norm(a.apply(src) - C, axis=1).mean() < 1.5
    if len(turn) == 1:               # read as stored upright, all-portrait photos tip the model
        b = align_similarity(src, gps, threshold_m=15, up_model=cameras_up_model(rots),
                             x_axes_model=cameras_horizon_model(rots))
        up_b = b.enu_from_model[:3, :3] @ (M @ [0, 0, 1.0]) / b.scale
        assert np.degrees(np.arccos(np.clip(up_b[2], -1, 1))) > 30.0


def _upside_down_case():
    import json
    from pathlib import Path
    doc = json.loads((Path(__file__).parents[1] / "fixtures" / "georegister" / "upside_down_start.json").read_text())
    rots = [np.array(R) for R in doc["R_cam_from_world"]]
    return np.array(doc["centres_model"]), np.array(doc["gps_enu_m"]), rots


def test_gps_fit_never_keeps_the_cameras_upside_down():
    """Real poses (Lund, two photos cropped) on which the horizon-refined 7-DOF start ended with
    the cameras' mean up 170° from the zenith and won the tie on cost: it is set aside for the
    refined levelled start, which leaves the street's photos upright."""
    from sitelens.reconstruct.georegister import _mean_up_z, cameras_horizon_model, cameras_up_model, upside_down_photos
    c, enu, rots = _upside_down_case()
    up = cameras_up_model(rots)
    a = align_similarity(c, enu, threshold_m=15.0, up_model=up, x_axes_model=cameras_horizon_model(rots))
    assert a.method == "sim3_upright" and a.inliers.all()
    assert _mean_up_z(a.enu_from_model, up) > 0.95
    assert "a fit with the cameras upside down was set aside" in a.notes
    assert upside_down_photos(a.enu_from_model, rots) is None
    assert np.median(a.residuals_m) < 10                                   # Lund's GPS: σ ≈ 5 m


def test_upside_down_photos_flags_a_flipped_model_not_nadir_photos():
    from sitelens.reconstruct.georegister import upside_down_photos
    _, _, rots = _upside_down_case()
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    # the street's photos as fitted are upright; the same turned over about east are not
    from sitelens.reconstruct.georegister import cameras_horizon_model, cameras_up_model
    c, enu, _ = _upside_down_case()
    a = align_similarity(c, enu, threshold_m=15.0, up_model=cameras_up_model(rots), x_axes_model=cameras_horizon_model(rots))
    assert upside_down_photos(a.enu_from_model, rots) is None
    assert upside_down_photos(flip @ a.enu_from_model, rots) == (8, 8)
    # nadir photos (a drone's): their 'up' lies in the horizontal, so they are not judged
    nadir = [Rotation.from_euler("z", k * 40, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0]) for k in range(8)]
    assert upside_down_photos(np.eye(4), nadir) is None
    assert upside_down_photos(flip, nadir) is None


def test_origin_on_the_antimeridian_lies_there():
    """Fixes either side of 180° (a site in Fiji or the Aleutians): a plain median of the
    longitudes put the origin at 0°, every fix 20 000 km away, "another place"."""
    from sitelens.reconstruct.georegister import origin_from_fixes

    lla = np.array([[-16.5, 179.9995, 10.0], [-16.5, -179.9995, 12.0], [-16.5001, 179.9998, 11.0]])
    o = origin_from_fixes(lla)
    assert o.lat_deg == -16.5 and o.alt_m == 11.0
    assert abs(o.lon_deg - 179.9998) < 1e-9
    enu = o.to_enu(lla)
    assert np.abs(enu[:, :2]).max() < 150           # metres, not megametres
    east = origin_from_fixes(np.array([[0.0, 13.19, 0.0], [0.0, 13.20, 0.0], [0.0, 13.21, 0.0]]))
    assert abs(east.lon_deg - 13.20) < 1e-9


def _slope_site(n: int = 30, yaw_spread: float = 2 * np.pi, seed: int = 0):
    """Upright photos 1.6 m over a 5 % slope (up to the east): model-frame centres and horizons,
    their GPS (3 m horizontal noise) with no heights (0 m), the model's up, the true rotation."""
    rng = np.random.default_rng(seed)
    e, nn = rng.uniform(-30, 30, n), rng.uniform(-20, 20, n)
    C = np.column_stack([e, nn, 0.05 * e + 1.6])
    yaw = rng.uniform(0, yaw_spread, n)
    x_enu = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)])   # level horizons
    R = Rotation.from_rotvec([0.3, -0.5, 1.1]).as_matrix()
    src, x_model = ((C - [3.0, -2.0, 5.0]) @ R) / 0.37, x_enu @ R
    dst = C + np.column_stack([rng.normal(0, 3, (n, 2)), np.zeros(n)])
    dst[:, 2] = 0.0
    return src, x_model, dst, np.array([0, 0, 1.0]) @ R, R


def test_fixes_without_any_height_leave_the_tilt_to_the_horizons():
    """Photos whose GPS carries no altitude, on a 5 % slope: fitted with every fix at 0 m as if
    measured, the site came out level (2.9° off, σ_v 0 m). Without heights the fit is east/north
    only and the horizons of the upright photos tilt it: the slope comes back."""
    from sitelens.reconstruct.georegister import horizons_fix_tilt

    src, x_model, dst, up_model, R = _slope_site()
    kw = dict(threshold_m=15.0, up_model=up_model, x_axes_model=x_model)

    def tilt_deg(a):
        Rf = a.enu_from_model[:3, :3] / a.scale
        return float(np.degrees(np.arccos(np.clip((Rf @ R.T @ [0, 0, 1.0])[2], -1, 1))))

    assert horizons_fix_tilt(x_model, up_model)
    assert tilt_deg(align_similarity(src, dst, **kw)) > 2.0         # the made-up heights level it
    a = align_similarity(src, dst, vertical=False, **kw)
    assert tilt_deg(a) < 0.3 and a.inliers.all()
    h = a.apply(src)
    assert np.polyfit(h[:, 0], h[:, 2], 1)[0] == pytest.approx(0.05, abs=0.005)
    assert np.allclose(a.residuals_m, np.linalg.norm(h[:, :2] - dst[:, :2], axis=1))   # east/north only
    assert "no heights" in a.notes[-1]


def test_horizons_facing_one_way_do_not_fix_the_tilt():
    """Level horizons say nothing of a turn about their own direction: photos all facing one way
    (along a street) leave the pitch about them free, photos facing every way do not."""
    from sitelens.reconstruct.georegister import horizons_fix_tilt

    _, x_street, _, up_street, _ = _slope_site(yaw_spread=0.1)
    _, x_round, _, up_round, _ = _slope_site()
    assert not horizons_fix_tilt(x_street, up_street) and horizons_fix_tilt(x_round, up_round)
