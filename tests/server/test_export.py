"""GeoJSON / CSV / BCF exports of annotations, as functions and over HTTP with tokens."""
from __future__ import annotations

import csv
import io
import json
import math
import zipfile
from datetime import datetime, timezone
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from sitelens.errors import InputError
from sitelens.geo.earth import EnuFrame
from sitelens.annotations import CSV_COLUMNS, load_annotations, to_csv, to_geojson
from sitelens.server.auth import create_token
from sitelens.site import FacadeGeo, Site
from sitelens.store import AnnotationRow

GEO = FacadeGeo(lat=40.4443, lon=-79.9436, alt=300.0, azimuth_deg=120.0)


def _site(tmp_path, name: str, geo: FacadeGeo | None) -> Site:
    drawing = np.full((400, 800, 3), 255, np.uint8)
    site = Site.init(tmp_path / name, drawing, 40.0, name=name, geo=geo)
    with site.store.session() as s:
        s.add(AnnotationRow(x_m=10.0, y_m=5.0, label="crack", note='says "hi", twice', author="eng",
                            frame="frames/frame_0001.jpg", frame_px=[100.0, 50.0],
                            created=datetime(2026, 12, 13, 9, 0, tzinfo=timezone.utc)))
        s.add(AnnotationRow(x_m=0.0, y_m=0.0, label="origin", created=datetime(2026, 12, 13, 9, 1, tzinfo=timezone.utc)))
    return site


def test_geojson_wgs84_puts_the_point_on_the_facade(tmp_path):
    site = _site(tmp_path, "geo", GEO)
    fc = to_geojson(load_annotations(site), GEO)
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 2
    f0, f1 = fc["features"]
    # RFC 7946: a third coordinate is an ellipsoidal height, which alt_m (the telemetry's datum) is not
    lon, lat = f0["geometry"]["coordinates"]
    alt = f0["properties"]["alt_m"]
    assert fc["sitelens:crs"].startswith("EPSG:4326") and "not above the ellipsoid" in fc["sitelens:height"]
    # back to ENU at the drawing origin: 10 m along bearing 120°, 5 m up
    enu = EnuFrame(GEO.lat, GEO.lon, GEO.alt).to_enu(lat, lon, alt)[0]
    az = math.radians(120.0)
    np.testing.assert_allclose(enu, [10 * math.sin(az), 10 * math.cos(az), 5.0], atol=1e-6)
    assert f0["properties"]["x_m"] == 10.0 and f0["properties"]["label"] == "crack"
    np.testing.assert_allclose(f1["geometry"]["coordinates"], [GEO.lon, GEO.lat], atol=1e-9)
    assert f1["properties"]["alt_m"] == pytest.approx(GEO.alt, abs=1e-6)
    drawing = to_geojson(load_annotations(site), GEO, crs="drawing")
    assert drawing["features"][0]["geometry"]["coordinates"] == [10.0, 5.0]
    assert drawing["features"][0]["properties"]["lat"] == pytest.approx(lat)


def test_geojson_without_georeference_is_in_drawing_metres(tmp_path):
    site = _site(tmp_path, "plain", None)
    fc = to_geojson(load_annotations(site), None)
    assert fc["features"][0]["geometry"]["coordinates"] == [10.0, 5.0]
    assert "drawing metres" in fc["sitelens:crs"]
    assert "lat" not in fc["features"][0]["properties"]
    with pytest.raises(InputError, match="georeference"):
        to_geojson(load_annotations(site), None, crs="wgs84")


def test_csv_round_trips(tmp_path):
    site = _site(tmp_path, "geo", GEO)
    rows = list(csv.DictReader(io.StringIO(to_csv(load_annotations(site), GEO))))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert rows[0]["note"] == 'says "hi", twice' and rows[0]["frame_u_px"] == "100.00"
    assert float(rows[1]["lat"]) == pytest.approx(GEO.lat, abs=1e-9)
    plain = list(csv.DictReader(io.StringIO(to_csv(load_annotations(_site(tmp_path, "p2", None)), None))))
    assert plain[0]["lat"] == "" and float(plain[0]["x_m"]) == 10.0


@pytest.fixture
def client(tmp_path):
    """The export router in a bare app with the state part A's auth reads (sites, settings.auth)."""
    from sitelens.server.exports import router

    site = _site(tmp_path, "geo", GEO)
    app = FastAPI()
    app.state.sites = {"geo": site}
    app.state.settings = SimpleNamespace(auth=True)
    app.include_router(router)
    viewer = create_token(site, "viewer")
    with TestClient(app) as c:
        yield c, viewer


def test_http_exports_need_a_token(client):
    c, viewer = client
    assert c.get("/api/sites/geo/annotations.csv").status_code == 401
    assert c.get("/api/sites/geo/annotations.csv", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert c.get("/api/sites/other/annotations.csv", params={"token": viewer}).status_code == 404
    h = {"Authorization": f"Bearer {viewer}"}
    r = c.get("/api/sites/geo/annotations.csv", headers=h)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert len(list(csv.DictReader(io.StringIO(r.text)))) == 2
    r = c.get("/api/sites/geo/annotations.geojson", headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
    assert len(json.loads(r.content)["features"]) == 2
    for v in ("2.1", "3.0"):
        r = c.get("/api/sites/geo/annotations.bcfzip", params={"version": v}, headers=h)
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
        names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
        assert sum(n.endswith("/markup.bcf") for n in names) == 2
    assert c.get("/api/sites/geo/annotations.bcfzip", params={"version": "2.0"}, headers=h).status_code == 422


def test_rows_stored_before_the_checks_still_export(tmp_path):
    """A control character in a note made the BCF markup unreadable XML, and a point far off
    the facade NaN in GeoJSON (a 500 for the whole site's export); the server refuses both now,
    and what an older server stored still exports."""
    from xml.etree import ElementTree as ET

    from sitelens.annotations import to_bcfzip

    site = _site(tmp_path, "old", GEO)
    with site.store.session() as s:
        s.add(AnnotationRow(x_m=1e300, y_m=1e300, label="far", created=datetime(2026, 12, 13, 9, 2, tzinfo=timezone.utc)))
        s.add(AnnotationRow(x_m=1.0, y_m=1.0, label="ctl", note="see\u0001here\u0000",
                            created=datetime(2026, 12, 13, 9, 3, tzinfo=timezone.utc)))
    records = load_annotations(site)
    fc = json.loads(json.dumps(to_geojson(records, GEO), allow_nan=False))
    far = [f for f in fc["features"] if f["properties"]["label"] == "far"][0]
    assert far["geometry"] is None and "lat" not in far["properties"]
    rows = list(csv.reader(io.StringIO(to_csv(records, GEO))))
    assert "nan" not in "".join(rows[-2]).lower()
    for version in ("2.1", "3.0"):
        z = zipfile.ZipFile(io.BytesIO(to_bcfzip(site, records, version)))
        markups = [ET.fromstring(z.read(n)) for n in z.namelist() if n.endswith(".bcf")]
        assert any(el.text == "seehere" for m in markups for el in m.iter())
