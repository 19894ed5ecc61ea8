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
