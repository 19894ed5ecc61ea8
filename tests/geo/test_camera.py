import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sitelens.errors import FormatError, InputError
from sitelens.geo.camera import (Intrinsics, R_cam_from_world_dji, R_world_from_cam_dji, dji_angles_from_R,
                                 facade_axes)
from sitelens.site import FacadeGeo

E, N, U = np.eye(3)


def test_yaw0_pitch0_looks_north_with_image_up_up():
    R = R_world_from_cam_dji(0, 0, 0)
    assert np.allclose(R[:, 2], N)  # optical axis
    assert np.allclose(R[:, 0], E)  # image right
    assert np.allclose(R[:, 1], -U)  # image down


def test_nadir_looks_down_with_image_top_along_heading():
    R = R_world_from_cam_dji(0, -90, 0)
    assert np.allclose(R[:, 2], -U)
    assert np.allclose(-R[:, 1], N)  # image top points north
    R = R_world_from_cam_dji(90, -90, 0)
    assert np.allclose(-R[:, 1], E, atol=1e-12)


def test_yaw_is_clockwise_and_pitch_is_elevation_and_roll_is_clockwise_from_behind():
    assert np.allclose(R_world_from_cam_dji(90, 0, 0)[:, 2], E)
    assert np.allclose(R_world_from_cam_dji(-90, 0, 0)[:, 2], -E)
    f = R_world_from_cam_dji(0, 30, 0)[:, 2]
    assert np.allclose(f, [0, np.cos(np.radians(30)), np.sin(np.radians(30))])
    R = R_world_from_cam_dji(0, 0, 90)  # rolled clockwise: the image's right side turns down
    assert np.allclose(R[:, 0], -U) and np.allclose(R[:, 2], N)


def test_matches_an_independent_euler_construction_and_inverts():
    B = np.column_stack([E, -U, N])  # camera axes at yaw = pitch = roll = 0
    rng = np.random.default_rng(1)
    for yaw, pitch, roll in rng.uniform([-180, -89, -45], [180, 89, 45], size=(50, 3)):
        ref = (Rotation.from_euler("z", -yaw, degrees=True) * Rotation.from_euler("x", pitch, degrees=True)).as_matrix() \
            @ B @ Rotation.from_euler("z", roll, degrees=True).as_matrix()
        R = R_world_from_cam_dji(yaw, pitch, roll)
        assert np.allclose(R, ref, atol=1e-12)
        assert np.allclose(R_cam_from_world_dji(yaw, pitch, roll), R.T)
        y2, p2, r2 = dji_angles_from_R(R)
        assert np.allclose(R_world_from_cam_dji(y2, p2, r2), R, atol=1e-9)
        assert p2 == pytest.approx(pitch, abs=1e-9) and r2 == pytest.approx(roll, abs=1e-9)
        assert ((y2 - yaw + 180) % 360 - 180) == pytest.approx(0, abs=1e-9)
    y, p, r = dji_angles_from_R(R_world_from_cam_dji(30, -90, 0))
    assert p == pytest.approx(-90) and r == 0.0 and y == pytest.approx(30)


def test_facade_axes():
    o, a, up, n = facade_axes(FacadeGeo(47.0, 8.0, 400.0, 90.0))
    assert np.allclose(o, 0) and np.allclose(a, E) and np.allclose(up, U) and np.allclose(n, -N)  # faces south
    o, a, up, n = facade_axes(FacadeGeo(47.0, 8.0, 400.0, 0.0))
    assert np.allclose(a, N) and np.allclose(n, E)


def test_intrinsics_json_fov_and_scaling(tmp_path):
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"width": 1280, "height": 720, "fx": 1000.0, "fy": 1001.0, "cx": 639.5, "cy": 359.5}))
    k = Intrinsics.from_json(p)
    assert k.K.tolist() == [[1000.0, 0, 639.5], [0, 1001.0, 359.5], [0, 0, 1]]
    s = k.scaled(640, 360)
    assert (s.fx, s.fy, s.cx, s.cy) == (500.0, 500.5, 319.5, 179.5)
    f = Intrinsics.from_fov(1280, 720, 90.0)
    assert f.fx == pytest.approx(640.0) and f.cx == 639.5
    for bad, field in (({"width": 1280, "height": 720, "fx": 1000, "fy": 1000, "cx": 1}, "cy"),
                       ({"width": 1280, "height": 720, "fx": "x", "fy": 1000, "cx": 1, "cy": 1}, "fx"),
                       ({"width": 12.5, "height": 720, "fx": 1, "fy": 1, "cx": 1, "cy": 1}, "width"),
                       ({"width": 1, "height": 1, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "k1": 0}, "k1")):
        p.write_text(json.dumps(bad))
        with pytest.raises(FormatError, match=field):
            Intrinsics.from_json(p)
    p.write_text("{not json")
    with pytest.raises(FormatError, match="JSON"):
        Intrinsics.from_json(p)
    with pytest.raises(FormatError, match="cannot read"):
        Intrinsics.from_json(tmp_path / "missing.json")
    with pytest.raises(InputError, match="fx"):
        Intrinsics(10, 10, -1.0, 1.0, 5, 5)


def test_intrinsics_json_with_an_integer_too_large_for_a_float(tmp_path):
    """math.isfinite(10**400) raises OverflowError: it escaped as a traceback from site init."""
    p = tmp_path / "camera.json"
    p.write_text('{"width": 1' + "0" * 400 + ', "height": 720, "fx": 1000, "fy": 1000, "cx": 639.5, "cy": 359.5}')
    with pytest.raises(FormatError, match=r"field 'width' must be a finite number, got 1000") as e:
        Intrinsics.from_json(p)
    assert len(str(e.value)) < len(str(p)) + 100
    with pytest.raises(InputError, match="fx must be a finite number"):
        Intrinsics(10, 10, 10 ** 400, 1.0, 5, 5)
