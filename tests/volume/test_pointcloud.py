"""Point-cloud input (LAS/LAZ with CRS units, PLY) through the same ground/segment/volume stages."""
from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import FormatError, InputError
from sitelens.io.pointcloud import read_point_cloud, write_ply
from sitelens.volume.grid import auto_grid_m, surveyed_density
from sitelens.volume.pipeline import measure_point_cloud

DATA = Path(os.environ.get("SITELENS_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))


def _cone_cloud(rng, R=3.0, H=2.0, c=(500010.0, 4000010.0), density=400):
    """A cone on a gently tilted plane, sampled as a survey cloud would be (metres)."""
    n = int(30 * 30 * density / 4)
    xy = rng.uniform(0, 30, (n, 2)) + np.array(c) - 15
    r = np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1])
    z = 100 + 0.02 * (xy[:, 0] - c[0]) + H * np.clip(1 - r / R, 0, None) + rng.normal(0, 0.01, n)
    return np.column_stack([xy, z]), math.pi * R * R * H / 3


def test_ply_cloud_cone_volume(tmp_path):
    xyz, vol = _cone_cloud(np.random.default_rng(0))
    write_ply(tmp_path / "c.ply", xyz)
    r = measure_point_cloud(tmp_path / "c.ply", grid_m=0.1)
    assert len(r.objects) == 1
    o = r.objects[0]
    assert o.volume_m3 == pytest.approx(vol, rel=0.02)
    assert o.centroid_m[0] == pytest.approx(500010.0, abs=0.1) and o.centroid_m[1] == pytest.approx(4000010.0, abs=0.1)


@pytest.mark.parametrize("R,H,rel,grid", [(6.0, 1.0, 0.05, 0.1), (5.0, 0.5, 0.05, 0.1), (6.0, 1.0, 0.05, 0.5)])
def test_low_wide_pile_keeps_its_flanks(tmp_path, R, H, rel, grid):
    """A spread 1 m high and 12 m across (slope 9.5°), or 0.5 m and 10 m (5.7°): its flank below
    the seed height was taken for ground, which then rose into the pile (1 m × 6 m: 24.0 m³ of
    37.7; 0.5 m × 5 m: not found at all). The flatter one is ~3 % short: its toe, where the rings
    stop falling, lies a little inside the cone's edge."""
    xyz, vol = _cone_cloud(np.random.default_rng(1), R=R, H=H)
    write_ply(tmp_path / "c.ply", xyz)
    r = measure_point_cloud(tmp_path / "c.ply", grid_m=grid)
    assert len(r.objects) == 1
    assert r.objects[0].volume_m3 == pytest.approx(vol, rel=rel)
    # the footprint is where it stands 5 cm above its base
    assert r.objects[0].footprint_m2 == pytest.approx(math.pi * (R * (1 - 0.05 / H)) ** 2, rel=0.1)


@pytest.mark.parametrize("grid", [1.0, 2.0])
def test_cone_on_a_grid_coarser_than_the_base_margin(tmp_path, grid):
    """On cells wider than the 0.6 m margin the base's ring began at the cell across the toe; a
    quadratic fitted to that thin annulus domed up under the object (a cone of 268 m³ measured 193 m³ at 1 m, 166 at 2 m)."""
    rng = np.random.default_rng(6)
    xy = rng.uniform(0, 60, (43_200, 2))
    z = 20 + 4.0 * np.clip(1 - np.hypot(xy[:, 0] - 30, xy[:, 1] - 30) / 8.0, 0, None) + rng.normal(0, 0.02, len(xy))
    write_ply(tmp_path / "c.ply", np.column_stack([xy, z]))
    r = measure_point_cloud(tmp_path / "c.ply", grid_m=grid)
    assert len(r.objects) == 1 and r.objects[0].volume_m3 == pytest.approx(math.pi * 64 * 4 / 3, rel=0.05)


def test_a_wall_sided_block_gets_no_flank(tmp_path):
    """A 4 m × 4 m × 2 m block on flat ground: its foot is no flank, its footprint stays its own."""
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 30, (90_000, 2))
    inside = (np.abs(xy[:, 0] - 15) < 2) & (np.abs(xy[:, 1] - 15) < 2)
    z = 50 + 2.0 * inside + rng.normal(0, 0.01, len(xy))
    write_ply(tmp_path / "b.ply", np.column_stack([xy, z]))
    r = measure_point_cloud(tmp_path / "b.ply", grid_m=0.1)
    assert len(r.objects) == 1
    assert r.objects[0].footprint_m2 == pytest.approx(16.0, rel=0.1)
    assert r.objects[0].volume_m3 == pytest.approx(32.0, rel=0.05)


def test_a_block_on_a_mound_keeps_the_mound_out(tmp_path):
    """The same block on a mound's top, whose ground falls 0.25 m over the 2 m around it: the
    ground falls away from its foot as from a low heap's, but its rim is steep (segment.heaps'
    rim-slope guard), so the mound is no flank of it and stays ground. Without the guard the
    mound was its flank and counted in: 41.0–41.2 m³ over 49.5–49.8 m², against 33.7–34.0 m³
    over 25–26 m² with it (the rest is the mound's top under the block, above the base fitted
    around it)."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 30, (90_000, 2))
    dx, dy = np.abs(xy[:, 0] - 15), np.abs(xy[:, 1] - 15)
    out = np.hypot(np.clip(dx - 2, 0, None), np.clip(dy - 2, 0, None))   # metres outside the block
    z = 50 + 0.25 * np.clip(1 - out / 2, 0, None) + 2.0 * ((dx < 2) & (dy < 2)) + rng.normal(0, 0.01, len(xy))
    write_ply(tmp_path / "b.ply", np.column_stack([xy, z]))
    r = measure_point_cloud(tmp_path / "b.ply", grid_m=0.1)
    assert len(r.objects) == 1 and not r.segmentation.flank.any()
    assert r.objects[0].volume_m3 == pytest.approx(32.0, rel=0.08)
    assert r.objects[0].footprint_m2 < 30


def test_auto_grid_follows_the_clouds_density():
    assert auto_grid_m(3.0) == 1.0          # a LiDAR tile: about 4 points a 1 m cell
    assert auto_grid_m(25.0) == 0.5
    assert auto_grid_m(218.0) == 0.1        # a photogrammetric cloud
    assert auto_grid_m(1e6) == 0.1 and auto_grid_m(0.01) == 5.0 and auto_grid_m(0.0) == 5.0
    rng = np.random.default_rng(3)
    dense = rng.uniform(0, 40, (160_000, 2))                     # 100 points/m² over 40 m × 40 m
    fringe = rng.uniform(-200, 240, (200, 2))                    # a few strays far out do not count
    assert surveyed_density(np.concatenate([dense, fringe])) == pytest.approx(100.0, rel=0.1)
    # a sparse fringe over more squares than the core (the far edge of a drone survey) holds few of
    # the points, and does not set the density: the median over squares said 0.5 points/m²
    wide = rng.uniform(-130, 170, (45_000, 2))
    wide = wide[(np.abs(wide - 20) > 20).any(axis=1)][:18_000]              # 0.2 points/m², 10 % of them
    assert surveyed_density(np.concatenate([dense, wide])) == pytest.approx(100.0, rel=0.1)


def test_sparse_cloud_is_measured_on_a_grid_it_fills(tmp_path, capsys, caplog):
    """3 points/m² (a LiDAR tile's density): the default 0.10 m grid left 97 % of its cells empty and
    found nothing; the grid now follows the cloud's density, and a --grid that is too fine is warned of."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 60, (10_800, 2))
    r = np.hypot(xy[:, 0] - 30, xy[:, 1] - 30)
    z = 20 + 4.0 * np.clip(1 - r / 8.0, 0, None) + rng.normal(0, 0.02, len(xy))
    write_ply(tmp_path / "sparse.ply", np.column_stack([xy, z]))
    assert main(["volume", str(tmp_path / "sparse.ply"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["grid_m"] == 1.0 and doc["density_per_m2"] == pytest.approx(3.0, rel=0.2)
    assert len(doc["objects"]) == 1 and doc["objects"][0]["volume_m3"] == pytest.approx(math.pi * 64 * 4 / 3, rel=0.1)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert main(["volume", str(tmp_path / "sparse.ply"), "--grid", "0.1", "--json"]) == 0
    said = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(said) == 1 and "sparse.ply" in said[0] and "most cells are empty" in said[0] \
        and "--grid 1.00 suits this cloud" in said[0], said


def _write_las(path: Path, xyz_units: np.ndarray, epsg: int | None) -> None:
    import laspy
    import pyproj

    h = laspy.LasHeader(point_format=3, version="1.4")
    h.offsets = np.floor(xyz_units.min(0))
    h.scales = [0.001] * 3
    if epsg:
        h.add_crs(pyproj.CRS.from_epsg(epsg))
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz_units.T
    las.write(str(path))


def test_las_in_us_feet_is_converted_to_metres(tmp_path):
    xyz, vol = _cone_cloud(np.random.default_rng(1), c=(1000.0, 2000.0), density=150)
    ft = 1200 / 3937  # US survey foot
    _write_las(tmp_path / "ft.laz", xyz / ft, 2227)  # NAD83 / California zone 3 (ftUS)
    pc = read_point_cloud(tmp_path / "ft.laz")
    assert pc.unit_to_m[0] == pytest.approx(ft, rel=1e-6)
    assert np.abs(pc.xyz_m - xyz).max() < 0.002
    r = measure_point_cloud(tmp_path / "ft.laz", grid_m=0.15)
    assert len(r.objects) == 1 and r.objects[0].volume_m3 == pytest.approx(vol, rel=0.03)


def test_bad_point_clouds(tmp_path, capsys):
    (tmp_path / "x.laz").write_bytes(b"not a las file at all")
    with pytest.raises(FormatError, match="x.laz"):
        read_point_cloud(tmp_path / "x.laz")
    with pytest.raises(InputError, match="does not exist"):
        read_point_cloud(tmp_path / "none.ply")
    (tmp_path / "e.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    assert main(["volume", str(tmp_path / "e.ply")]) == 2
    assert "e.ply" in capsys.readouterr().err


@pytest.mark.skipif(not (DATA / "lidar_autzen" / "autzen_trim.laz").exists(), reason="shared data not present")
def test_real_lidar_tile_in_feet():
    pc = read_point_cloud(DATA / "lidar_autzen" / "autzen_trim.laz")
    assert pc.unit_to_m[0] == pytest.approx(0.3048, rel=1e-5)  # its CRS is in feet
    span = pc.xyz_m.max(0) - pc.xyz_m.min(0)
    assert 300 < span[0] < 400 and 150 < span[1] < 200  # metres, not feet
    r = measure_point_cloud(DATA / "lidar_autzen" / "autzen_trim.laz")
    assert r.grid.cell == 1.0 and 2 < r.extra["density_per_m2"] < 4   # the grid follows its ~3 points/m²
    assert r.ground.plane[2] > 0.99 and len(r.objects) >= 3  # houses and trees stand on flat ground


def test_too_few_points_is_refused(tmp_path):
    from sitelens.errors import InputError

    write_ply(tmp_path / "tiny.ply", np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]))
    with pytest.raises(InputError, match="tiny.ply: only 3 points"):
        measure_point_cloud(tmp_path / "tiny.ply", grid_m=0.1)


def test_segmented_ply_is_in_the_clouds_own_coordinates(tmp_path):
    import open3d as o3d

    from sitelens.volume.report import write_outputs

    xyz, _ = _cone_cloud(np.random.default_rng(2), density=100)
    write_ply(tmp_path / "c.ply", xyz)
    r = measure_point_cloud(tmp_path / "c.ply", grid_m=0.25)
    paths = write_outputs(r, tmp_path / "out")
    header = paths["ply"].read_bytes().split(b"end_header")[0]
    assert b"property double x" in header  # float64: UTM coordinates keep their millimetres
    pts = np.asarray(o3d.io.read_point_cloud(str(paths["ply"])).points)
    lo, hi = xyz.min(0), xyz.max(0)
    assert np.all(pts.min(0) >= lo - 0.25) and np.all(pts.max(0) <= hi + 0.25)
    assert pts[:, 2].min() > 99  # heights too (the local frame starts at 0)
    # the cells are the grid's centres: the local offset to the origin is exact
    o = np.array(r.extra["origin_m"])
    frac = (pts[:, :2] - o[:2] - np.array([r.grid.x0, r.grid.y0])) / r.grid.cell - 0.5
    assert np.abs(frac - np.round(frac)).max() < 1e-6
    top = pts[np.argmax(pts[:, 2])]
    c = r.objects[0].centroid_m
    assert math.dist(top[:2], c[:2]) < 0.5  # the cone's apex sits over the centroid volume.json gives


@pytest.mark.skipif(not (DATA / "lidar_autzen" / "autzen_trim.laz").exists(), reason="shared data not present")
def test_las_whose_crs_only_its_geokeys_tell_keeps_their_units(tmp_path):
    """A user-defined projection (GeoKey 3072 = 32767) gives laspy no CRS; with feet in
    ProjLinearUnits (3076 = 9002) the tile was read as metres, 3.28 times too large."""
    import laspy

    las = laspy.read(str(DATA / "lidar_autzen" / "autzen_trim.laz"))
    las.header.vlrs = laspy.vlrs.vlrlist.VLRList([v for v in las.header.vlrs if hasattr(v, "geo_keys")
                                                  or type(v).__name__.startswith("GeoDouble")
                                                  or type(v).__name__.startswith("GeoAscii")])
    for k in las.header.vlrs[0].geo_keys:
        if k.id == 3072:
            k.value_offset = 32767            # user-defined: no EPSG code laspy could build a CRS from
    las.write(str(tmp_path / "keys.las"))
    pc = read_point_cloud(tmp_path / "keys.las")
    ref = read_point_cloud(DATA / "lidar_autzen" / "autzen_trim.laz")
    assert pc.crs is None and pc.unit_to_m == pytest.approx((0.3048, 0.3048))
    assert np.abs(pc.xyz_m - ref.xyz_m).max() < 1e-6


def _las_with_geokeys(path: Path, keys: dict[int, int], z) -> None:
    """A small LAS 1.2 file whose GeoKey directory holds keys (id → short value)."""
    import laspy
    from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct

    h = laspy.LasHeader(point_format=3, version="1.2")
    h.scales, h.offsets = [0.01] * 3, [500000, 4000000, 0]
    v = GeoKeyDirectoryVlr()
    v.geo_keys_header.key_directory_version, v.geo_keys_header.key_revision = 1, 1
    v.geo_keys_header.number_of_keys = len(keys)
    v.geo_keys = [GeoKeyEntryStruct(k, 0, 1, val) for k, val in keys.items()]
    h.vlrs.append(v)
    las = laspy.LasData(h)
    las.x, las.y = 500000 + np.arange(len(z)), 4000000 + np.arange(len(z))
    las.z = np.asarray(z, float)
    las.write(str(path))


def test_las_heights_in_the_unit_its_vertical_geokey_names(tmp_path):
    """UTM 15N (metres, an EPSG code laspy builds the CRS from) with VerticalUnits = foot
    (4099 = 9002): the heights were taken in metres, 3.28 times too high."""
    _las_with_geokeys(tmp_path / "ft.las", {1024: 1, 3072: 32615, 3076: 9001, 4099: 9002}, [500, 510])
    pc = read_point_cloud(tmp_path / "ft.las")
    assert "UTM zone 15N" in pc.crs and pc.unit_to_m == pytest.approx((1.0, 0.3048))
    assert pc.xyz_m[:, 2] == pytest.approx([152.4, 155.448])
    assert pc.xyz_m[1, 0] - pc.xyz_m[0, 0] == pytest.approx(1.0)        # x stays in metres
    _las_with_geokeys(tmp_path / "m.las", {1024: 1, 3072: 32615, 3076: 9001}, [500, 510])   # no vertical key
    assert read_point_cloud(tmp_path / "m.las").xyz_m[:, 2] == pytest.approx([500, 510])
    _las_with_geokeys(tmp_path / "odd.las", {1024: 1, 3072: 32615, 3076: 9001, 4099: 9122}, [500, 510])
    with pytest.raises(InputError, match="GeoKey 4099 names unit EPSG:9122"):   # degrees: not a length
        read_point_cloud(tmp_path / "odd.las")
