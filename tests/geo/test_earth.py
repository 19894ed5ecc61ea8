import numpy as np
import pytest
from pyproj import Geod

from sitelens.errors import InputError
from sitelens.geo.earth import EnuFrame


def test_origin_maps_to_zero_and_up_is_up():
    f = EnuFrame(47.4692, 8.209, 412.0)
    assert np.allclose(f.to_enu(47.4692, 8.209, 412.0), 0.0, atol=1e-9)
    assert np.allclose(f.to_enu(47.4692, 8.209, 422.0), [[0, 0, 10.0]], atol=1e-6)


def test_round_trip_is_exact_to_a_millimetre():
    f = EnuFrame(-34.2379, -58.8517, 15.0)
    rng = np.random.default_rng(0)
    enu = rng.uniform([-2000, -2000, -50], [2000, 2000, 300], size=(500, 3))
    lat, lon, alt = f.to_geodetic(enu)
    back = f.to_enu(lat, lon, alt)
    assert back.shape == (500, 3)
    assert np.abs(back - enu).max() < 1e-3


def test_east_north_distances_match_the_geodesic():
    f = EnuFrame(41.4207, 2.1622, 100.0)
    g = Geod(ellps="WGS84")
    lon2, lat2, _ = g.fwd(2.1622, 41.4207, 30.0, 500.0)  # 500 m along bearing 30°
    e, n, u = f.to_enu(lat2, lon2, 100.0)[0]
    assert np.hypot(e, n) == pytest.approx(500.0, abs=0.05)
    assert np.degrees(np.arctan2(e, n)) == pytest.approx(30.0, abs=0.01)
    assert u == pytest.approx(-(500.0 ** 2) / (2 * 6.37e6), abs=0.005)  # the earth curves away


def test_vectorised_and_bad_origin():
    f = EnuFrame(0.0, 0.0, 0.0)
    out = f.to_enu(np.zeros(4), np.linspace(0, 0.001, 4), 0.0)
    assert out.shape == (4, 3) and np.all(np.diff(out[:, 0]) > 0)
    with pytest.raises(InputError, match="lat0"):
        EnuFrame(91.0, 0.0, 0.0)
    with pytest.raises(InputError, match="alt0"):
        EnuFrame(1.0, 0.0, float("nan"))
