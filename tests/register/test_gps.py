import cv2
import numpy as np
import pytest

from sitelens.geo.camera import Intrinsics, R_cam_from_world_dji, facade_axes
from sitelens.geo.earth import EnuFrame
from sitelens.geo.homography import apply_homography
from sitelens.io.telemetry import TelemetryRecord
from sitelens.register.gps import GpsUncertainty, gps_drawing_position, localize_gps
from sitelens.site import FacadeGeo

GEO = FacadeGeo(lat=47.3769, lon=8.5417, alt=470.0, azimuth_deg=110.0)
K = Intrinsics(1280, 720, 1100.0, 1100.0, 639.5, 359.5)


def record_at(x, y, dist, yaw, pitch, roll, geo=GEO, **kw):
    """A telemetry record for a camera at drawing point (x, y), ``dist`` m in front of the facade."""
    o, a, up, n = facade_axes(geo)
    C = o + x * a + y * up + dist * n
    lat, lon, alt = EnuFrame(geo.lat, geo.lon, geo.alt).to_geodetic(C)
    return TelemetryRecord(t_s=0.0, lat=float(lat[0]), lon=float(lon[0]), abs_alt_m=float(alt[0]),
                           gimbal_yaw_deg=yaw, gimbal_pitch_deg=pitch, gimbal_roll_deg=roll, **kw), C


def facing_yaw(geo=GEO):
    """Compass heading of −n: looking straight at the facade."""
    return (geo.azimuth_deg - 90.0) % 360.0


def test_homography_is_exact_for_the_plane():
    yaw, pitch, roll = facing_yaw() + 12.0, -8.0, 2.5
    rec, C = record_at(14.0, 6.0, 22.0, yaw, pitch, roll)
    reg = localize_gps(rec, K, GEO, name="f0")
    assert reg.ok and reg.method == "gps" and (reg.width, reg.height) == (1280, 720)
    # the same plane, projected with OpenCV from K, R, t
    R = R_cam_from_world_dji(yaw, pitch, roll)
    t = -R @ C
    o, a, up, n = facade_axes(GEO)
    xy = np.array([[x, y] for x in np.linspace(2, 26, 7) for y in np.linspace(0, 12, 5)])
    X = o + xy[:, :1] * a + xy[:, 1:] * up
    px, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K.K, None)
    assert np.abs(apply_homography(reg.H_drawing_from_frame, px.reshape(-1, 2)) - xy).max() < 1e-6
    # and the textbook construction H_frame_from_drawing = K [R·a, R·up, R·o + t]
    H_ref = K.K @ np.column_stack([R @ a, R @ up, R @ o + t])
    grid = np.array([[u, v] for u in np.linspace(0, 1279, 9) for v in np.linspace(0, 719, 6)])
    assert np.abs(apply_homography(np.linalg.inv(H_ref), grid) - apply_homography(reg.H_drawing_from_frame, grid)).max() < 1e-6
    # the optical axis looks where the camera points: 22 m away, 12° to the right → x + 22·tan(12°)
    c = reg.center_drawing_m()
    assert c[0] == pytest.approx(14.0 + 22.0 * np.tan(np.radians(12.0)), abs=0.05)


def test_error_estimate_is_realistic_and_grows_with_uncertainty():
    rec, _ = record_at(10.0, 5.0, 20.0, facing_yaw(), -5.0, 0.0)
    reg = localize_gps(rec, K, GEO, name="f")
    # 1.5 m horizontal RMS is 1.06 m along the facade, which shifts the footprint as much; 1° at 20 m is 35 cm
    assert 110.0 < reg.error_estimate_cm < 200.0
    tight = localize_gps(rec, K, GEO, name="f", uncertainty=GpsUncertainty(0.02, 0.02, 0.01))
    assert tight.error_estimate_cm < 10.0
    # Monte Carlo agrees with the finite-difference estimate within 15 %
    rng = np.random.default_rng(0)
    frame = EnuFrame(GEO.lat, GEO.lon, GEO.alt)
    grid = np.array([[u, v] for v in np.linspace(0, 719, 5) for u in np.linspace(0, 1279, 5)])
    truth = apply_homography(reg.H_drawing_from_frame, grid)
    o, a, up, n = facade_axes(GEO)
    C0 = frame.to_enu(rec.lat, rec.lon, rec.abs_alt_m)[0]
    sq = []
    for _ in range(300):
        C = C0 + rng.normal(0, [1.5 / np.sqrt(2), 1.5 / np.sqrt(2), 0.35])
        lat, lon, alt = frame.to_geodetic(C)
        ang = rng.normal(0, 1.0, 3)
        r = TelemetryRecord(0.0, lat=lat[0], lon=lon[0], abs_alt_m=alt[0], gimbal_yaw_deg=rec.gimbal_yaw_deg + ang[0],
                            gimbal_pitch_deg=rec.gimbal_pitch_deg + ang[1], gimbal_roll_deg=ang[2])
        est = localize_gps(r, K, GEO, name="mc")
        sq.append(np.sum((apply_homography(est.H_drawing_from_frame, grid) - truth) ** 2, axis=1))
    mc_cm = 100 * np.sqrt(np.mean(sq))
    assert reg.error_estimate_cm == pytest.approx(mc_cm, rel=0.15)


def test_no_telemetry_statuses():
    rec, _ = record_at(10.0, 5.0, 20.0, facing_yaw(), -5.0, 0.0)
    assert localize_gps(None, K, GEO, name="a").status == "no_telemetry"
    for change, word in ((dict(lat=None, lon=None), "latitude"), (dict(abs_alt_m=None, rel_alt_m=20.0), "absolute altitude"),
                         (dict(gimbal_pitch_deg=None), "pitch"), (dict(gimbal_yaw_deg=None), "yaw")):
        r = localize_gps(TelemetryRecord(**{**rec.__dict__, **change}), K, GEO, name="a")
        assert r.status == "no_telemetry" and word in r.reason and r.H_drawing_from_frame is None
        assert r.to_json()["reason"] == r.reason


def test_attitude_fallbacks_are_reported():
    rec, _ = record_at(10.0, 5.0, 20.0, facing_yaw(), -5.0, None, drone_yaw_deg=facing_yaw())
    r = localize_gps(TelemetryRecord(**{**rec.__dict__, "gimbal_yaw_deg": None}), K, GEO, name="a")
    assert r.ok and "drone yaw" in r.reason and "roll 0" in r.reason
    full = localize_gps(TelemetryRecord(**{**rec.__dict__, "gimbal_roll_deg": 0.0}), K, GEO, name="a")
    assert np.allclose(r.H_drawing_from_frame, full.H_drawing_from_frame)


def test_degenerate_cases():
    behind, _ = record_at(10.0, 5.0, -20.0, facing_yaw(), 0.0, 0.0)
    r = localize_gps(behind, K, GEO, name="b")
    assert r.status == "degenerate" and "behind the facade" in r.reason and r.H_drawing_from_frame is None
    away, _ = record_at(10.0, 5.0, 20.0, (facing_yaw() + 180) % 360, 0.0, 0.0)
    r = localize_gps(away, K, GEO, name="c")
    assert r.status == "degenerate" and "looks away" in r.reason and r.H_drawing_from_frame is None
    # turned 65° sideways (half the field of view is 30.2°): the centre hits, the right corners look past the plane
    oblique, _ = record_at(10.0, 5.0, 20.0, facing_yaw() + 65.0, 0.0, 0.0)
    r = localize_gps(oblique, K, GEO, name="d")
    assert r.status == "degenerate" and "top-right, bottom-right corner" in r.reason
    assert r.H_drawing_from_frame is not None and np.isfinite(r.center_drawing_m()).all()
    grazing, _ = record_at(10.0, 5.0, 20.0, facing_yaw() + 89.5, 0.0, 0.0)
    r = localize_gps(grazing, K, GEO, name="e")
    assert r.status == "degenerate" and "edge-on" in r.reason
    on_plane, _ = record_at(10.0, 5.0, 0.0, facing_yaw(), 0.0, 0.0)
    assert "in the facade plane" in localize_gps(on_plane, K, GEO, name="g").reason


def test_gps_drawing_position():
    rec, _ = record_at(10.0, 5.0, 20.0, facing_yaw(), 0.0, 0.0)
    x, y, d = gps_drawing_position(rec, GEO)
    assert (x, y, d) == pytest.approx((10.0, 5.0, 20.0), abs=1e-6)
    turned, _ = record_at(10.0, 5.0, 20.0, facing_yaw() + 20.0, -10.0, 0.0)
    x, y, d = gps_drawing_position(turned, GEO)
    assert x == pytest.approx(10.0 + 20.0 * np.tan(np.radians(20.0)), abs=1e-6)
    assert y < 5.0 and d == pytest.approx(20.0, abs=1e-6)
    pos_only = TelemetryRecord(0.0, lat=rec.lat, lon=rec.lon)
    x, y, d = gps_drawing_position(pos_only, GEO)
    assert x == pytest.approx(10.0, abs=1e-3) and np.isnan(y) and d == pytest.approx(20.0, abs=0.01)
    assert gps_drawing_position(None, GEO) is None
