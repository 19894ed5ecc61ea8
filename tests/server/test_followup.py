"""Follow-up geometry: plan where to look at a region, then check a frame from there covers it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.geo.camera import Intrinsics, R_world_from_cam_dji, facade_axes
from sitelens.geo.earth import EnuFrame
from sitelens.geo.homography import normalize
from sitelens.io.telemetry import TelemetryRecord
from sitelens.register.gps import H_frame_from_drawing_plane
from sitelens.register.result import Registration, failed
from sitelens.server.followups import covers, gsd_m_per_px, plan_followup
from sitelens.site import FacadeGeo

GEO = FacadeGeo(lat=40.4443, lon=-79.9436, alt=300.0, azimuth_deg=120.0)
INTR = Intrinsics(1280, 720, 1000.0, 1000.0, 639.5, 359.5)


def registration_from(center_enu: np.ndarray, yaw: float, pitch: float, roll: float = 0.0,
                      intr: Intrinsics = INTR, geo: FacadeGeo = GEO, name: str = "f") -> Registration:
    """The exact registration of a pinhole camera at ``center_enu`` (drawing-origin ENU) with DJI angles."""
    o, a, up, _n = facade_axes(geo)
    R_cam_from_world = R_world_from_cam_dji(yaw, pitch, roll).T
    H_frame_from_drawing = H_frame_from_drawing_plane(intr.K, R_cam_from_world, center_enu, o, a, up)
    return Registration(frame=name, method="features", status="ok", width=intr.width, height=intr.height,
                        H_drawing_from_frame=normalize(np.linalg.inv(H_frame_from_drawing)))


def facing_yaw() -> float:
    _o, _a, _up, n = facade_axes(GEO)
    return math.degrees(math.atan2(-n[0], -n[1])) % 360


def test_frontal_gsd_is_distance_over_focal():
    _o, a, up, n = facade_axes(GEO)
    reg = registration_from(5 * a + 4 * up + 12.0 * n, facing_yaw(), 0.0)
    px = np.array([[0, 0], [640, 360], [1279, 719]], float)
    np.testing.assert_allclose(gsd_m_per_px(reg.H_drawing_from_frame, px), 12.0 / 1000.0, rtol=1e-9)


def test_plan_then_fly_there_covers_the_region():
    _o, a, up, n = facade_axes(GEO)
    region = [3.0, 2.0, 5.0, 3.0]
    # the drone now: 30 m out, looking a little down at another part of the facade
    now_enu = 10 * a + 6 * up + 30 * n
    now = registration_from(now_enu, facing_yaw() + 5, -10.0)
    lat, lon, alt = EnuFrame(GEO.lat, GEO.lon, GEO.alt).to_geodetic(now_enu)
    tel = TelemetryRecord(t_s=1.0, lat=float(lat[0]), lon=float(lon[0]), abs_alt_m=float(alt[0]),
                          gimbal_yaw_deg=facing_yaw() + 5, gimbal_pitch_deg=-10.0, gimbal_roll_deg=0.0)
    assert not covers(region, 0.5, now)
    plan = plan_followup(region, 0.5, now, tel, INTR, GEO)
    assert plan["aim_drawing_m"] == [4.0, 2.5]
    assert plan["distance_m"] == pytest.approx(5.0, abs=1e-4)  # 0.5 cm/px · 1000 px
    assert plan["fits_in_frame"] and plan["frames_needed"] == 1
    assert plan["covered_now"] is False and plan["closer_factor"] > 5
    assert plan["gimbal_pitch_deg"] == 0.0 and plan["gimbal_yaw_deg"] == pytest.approx(facing_yaw(), abs=1e-6)
    target_enu = EnuFrame(GEO.lat, GEO.lon, GEO.alt).to_enu(plan["target"]["lat"], plan["target"]["lon"],
                                                             plan["target"]["alt_m"])[0]
    np.testing.assert_allclose(target_enu, 4.0 * a + 2.5 * up + plan["distance_m"] * n, atol=1e-3)
    np.testing.assert_allclose(plan["move_enu_m"], target_enu - now_enu, atol=1e-3)
    # a frame taken from the planned pose covers the region at the asked GSD, and not at a finer one
    there = registration_from(target_enu, plan["gimbal_yaw_deg"], plan["gimbal_pitch_deg"])
    assert covers(region, 0.5, there)
    assert not covers(region, 0.45, there)
    # ... nor a region that reaches outside its view
    assert not covers([0.0, 2.0, 9.0, 3.0], 0.5, there)


def test_covers_refuses_regions_behind_the_camera_and_failed_frames():
    _o, a, up, n = facade_axes(GEO)
    # 5 m from the facade at x = 100 m, looking 75° to the right of square: a region far to the
    # left, x = 30..32 m, is behind the camera, yet its mirror image lands inside the frame
    reg = registration_from(100 * a + 3 * up + 5 * n, facing_yaw() + 75, 0.0)
    hom = np.column_stack([[30.0, 32.0], [3.0, 3.0], [1.0, 1.0]]) @ np.linalg.inv(reg.H_drawing_from_frame).T
    px = hom[:, :2] / hom[:, 2:3]
    assert ((px >= 0) & (px <= [1280, 720])).all()
    assert not covers([30.0, 2.5, 32.0, 3.5], 50.0, reg)
    assert covers([117.0, 2.5, 120.0, 3.5], 50.0, reg)  # where it looks: in view, well within the GSD
    assert not covers([3.0, 2.0, 5.0, 3.0], 5.0, failed("f", "features", "too_few_inliers", "x"))
    assert not covers([3.0, 2.0, 5.0, 3.0], 5.0, None)


def test_plan_without_georeference_or_intrinsics_says_what_is_missing():
    _o, a, up, n = facade_axes(GEO)
    now = registration_from(4 * a + 2.5 * up + 20 * n, facing_yaw(), 0.0)
    plan = plan_followup([3.0, 2.0, 5.0, 3.0], 1.0, now, None, None, None)
    assert plan["distance_m"] is None and "target" not in plan
    assert any("intrinsics" in s for s in plan["notes"]) and any("georeference" in s for s in plan["notes"])
    assert plan["current_gsd_cm_per_px"] == pytest.approx(2.0, rel=1e-6)  # 20 m / 1000 px
    # the frame centre is (w/2, h/2) as in Registration.center_drawing_m; the principal point is
    # at ((w-1)/2, (h-1)/2): half a pixel, 1 cm at 2 cm/px, per axis
    np.testing.assert_allclose(plan["offset_drawing_m"], [0.0, 0.0], atol=0.011)
    # a big region needs several frames at a fine GSD
    big = plan_followup([0.0, 0.0, 20.0, 10.0], 0.5, now, None, INTR, None)
    assert big["fits_in_frame"] is False and big["frames_needed"] > 1


def test_bad_regions_and_gsd():
    for bad in ([1, 2, 3], [0, 0, 0, 1], ["a", 0, 1, 1], [0, 0, float("nan"), 1]):
        with pytest.raises(InputError, match="region_drawing_m"):
            plan_followup(bad, 1.0)
    with pytest.raises(InputError, match="gsd_cm_per_px"):
        covers([0, 0, 1, 1], 0.0, None)
