"""Fixtures of the server tests: a site made from the planar synthetic flight, tokens, an app."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic import DRAWING_M, PX_PER_M, KnownKeyframes, live_factory, make_flight  # noqa: E402

from sitelens.register.track import LiveRegistrar, TrackConf  # noqa: E402
from sitelens.server.auth import create_token  # noqa: E402
from sitelens.server.settings import Settings  # noqa: E402
from sitelens.site import FacadeGeo, Site  # noqa: E402


@pytest.fixture(scope="session")
def flight():
    return make_flight(n=24, width=640, height=360)


@pytest.fixture(scope="session")
def jpegs(flight):
    return [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes() for f in flight.frames]


@pytest.fixture
def site(tmp_path, flight):
    s = Site.init(tmp_path / "site", flight.drawing, PX_PER_M, name="demo",
                  geo=FacadeGeo(lat=47.0, lon=8.0, alt=400.0, azimuth_deg=90.0))
    yield s
    s.close()


@pytest.fixture
def tokens(site):
    return {"operator": create_token(site, "operator"), "viewer": create_token(site, "viewer")}


@pytest.fixture
def settings(site, flight):
    return Settings(site_dirs=(site.root,), registrar_factory=live_factory(flight))


@pytest.fixture
def client(settings):
    from fastapi.testclient import TestClient

    from sitelens.server.app import create_app

    with TestClient(create_app(settings)) as c:
        yield c
