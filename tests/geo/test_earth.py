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


@pytest.mark.parametrize("lat, lon, epsg", [
    (55.698, 13.194, 32633),     # Lund
    (-34.24, -58.85, 32721),     # south of the equator: 327zz
    (60.0, 4.0, 32631),          # regular zones: no Norway exception (as OpenDroneMap)
    (10.0, 180.0, 32660),        # the antimeridian is in zone 60
    (-10.0, -180.0, 32701),
    (85.0, 20.0, 5041),          # beyond UTM: UPS North and South
    (-81.0, 20.0, 5042),
])
def test_utm_crs_is_the_regular_zone_of_the_point(lat, lon, epsg):
    from sitelens.geo.earth import utm_crs

    assert utm_crs(lat, lon).to_epsg() == epsg


def test_to_crs_agrees_with_proj_and_keeps_ellipsoidal_height():
    from pyproj import Transformer

    from sitelens.geo.earth import utm_crs

    f = EnuFrame(55.698, 13.194, 60.0)
    rng = np.random.default_rng(1)
    enu = rng.uniform([-800, -800, -20], [800, 800, 80], size=(50, 3))
    crs = utm_crs(55.698, 13.194)
    xyz = f.to_crs(enu, crs)
    lat, lon, alt = f.to_geodetic(enu)
    lon2, lat2 = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(xyz[:, 0], xyz[:, 1])
    assert np.allclose(lat2, lat, atol=1e-8) and np.allclose(lon2, lon, atol=1e-8)
    assert np.allclose(xyz[:, 2], alt, atol=1e-9)
    # UTM is conformal, scale ≈ 0.9996–1.0004 here: distances within 0.1 % of ENU's near the origin
    d_enu = np.linalg.norm(enu[1:, :2] - enu[:-1, :2], axis=1)
    d_utm = np.linalg.norm(xyz[1:, :2] - xyz[:-1, :2], axis=1)
    assert np.allclose(d_utm / d_enu, 1.0, atol=1e-3)


def test_to_crs_in_us_feet_gives_feet_and_reads_back_in_metres(tmp_path):
    """A LAS in a state plane in US feet (EPSG:2227): x, y, z in feet in the file, and
    sitelens' own reader (by the header's CRS) gives back the ENU distances and heights."""
    from pyproj import CRS

    from sitelens.io.pointcloud import read_point_cloud
    from sitelens.reconstruct.export import write_las
    from sitelens.reconstruct.georegister import EnuOrigin

    origin = EnuOrigin(37.77, -122.42, 20.0)                       # San Francisco
    enu = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 50.0, 10.0]])
    doc = write_las(tmp_path / "p.las", enu, np.zeros((3, 3), np.uint8), origin, crs=CRS.from_epsg(2227))
    assert doc["epsg"] == 2227 and doc["srs"] == "EPSG:2227"
    pc = read_point_cloud(tmp_path / "p.las")
    ft = 1200 / 3937
    assert pc.unit_to_m == pytest.approx((ft, ft))
    d = pc.xyz_m - pc.xyz_m[0]
    assert np.hypot(d[1, 0], d[1, 1]) == pytest.approx(100.0, rel=2e-4)        # grid scale ≈ 1
    assert d[2, 2] == pytest.approx(10.0, abs=2e-3)                           # 1/1000 ft resolution
    # LAS 1.4's CRS record is OGC WKT1 (WKT2 only from LAS 1.5), the header flags WKT; each point
    # is one return (LAS numbers them from 1, and the per-return counts add up to the points)
    import laspy
    las = laspy.read(tmp_path / "p.las")
    wkt = [v for v in las.header.vlrs if v.record_id == 2112]
    assert len(wkt) == 1 and wkt[0].string.startswith("PROJCS[") and las.header.global_encoding.wkt
    assert set(las.return_number) == {1} and set(las.number_of_returns) == {1}
    assert las.header.number_of_points_by_return[0] == 3


def test_origin_given_as_numpy_scalars():
    """numpy 2 writes repr(np.float64(55.7)) as 'np.float64(55.7)': in the PROJ pipeline that
    put the origin thousands of km away, silently."""
    lla = np.array([[55.70583, 13.19321, 60.0]])
    for origin in (lla[0], lla[0].astype(np.float32), (np.int64(55), np.int64(13), np.int64(60))):
        f = EnuFrame(*origin)
        assert type(f.lat0) is float and f.lat0 == pytest.approx(float(origin[0]))
        assert np.allclose(f.to_enu(*[float(v) for v in origin]), 0.0, atol=1e-6)
    assert np.allclose(EnuFrame(*lla[0]).to_enu(55.70583, 13.19421, 60.0), [[62.8, 0, -0.0003]], atol=0.1)
