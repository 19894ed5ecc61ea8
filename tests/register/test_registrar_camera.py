"""The GPS method's camera: intrinsics of another aspect ratio than the frames are said once."""
from __future__ import annotations

import logging

import numpy as np

from sitelens.geo.camera import Intrinsics
from sitelens.io.telemetry import TelemetryRecord
from sitelens.register.pipeline import Registrar, RegisterConf
from sitelens.site import FacadeGeo, Site


def test_a_camera_of_another_aspect_ratio_is_said_once(tmp_path, caplog):
    geo = FacadeGeo(lat=47.0, lon=8.0, alt=400.0, azimuth_deg=90.0)
    site = Site.init(tmp_path / "s", np.full((200, 400, 3), 255, np.uint8), 20.0, name="s", geo=geo)
    tel = TelemetryRecord(t_s=0.0, lat=47.0, lon=8.0, abs_alt_m=410.0, rel_alt_m=10.0,
                          gimbal_yaw_deg=270.0, gimbal_pitch_deg=0.0, gimbal_roll_deg=0.0)
    frame = np.zeros((360, 640, 3), np.uint8)
    with caplog.at_level(logging.WARNING, logger="sitelens.register.pipeline"):
        same = Registrar(site, RegisterConf(method="gps"), Intrinsics.from_fov(1280, 720, 80.0))
        same.register(frame, name="a", telemetry=tel)
        assert not caplog.records                       # 16:9 scaled to 16:9: nothing to say
        other = Registrar(site, RegisterConf(method="gps"), Intrinsics.from_fov(4000, 3000, 80.0))
        for i in range(3):
            other.register(frame, name=f"f{i}", telemetry=tel)
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and "4000x3000" in said[0] and "640x360" in said[0], said
    site.close()


def test_auto_prefers_features_to_one_marker():
    """One marker's corners fit exactly and give no error estimate (infinite): such a frame is
    registered by features where they succeed, by its marker where they fail; two markers or
    more (a finite estimate) are taken at once."""
    import numpy as np

    from sitelens.register.pipeline import Registrar
    from sitelens.register.result import Registration, failed

    H = np.eye(3)
    one = Registration("f", "fiducial", "ok", 1280, 720, H, inliers=4, error_estimate_cm=float("inf"))
    two = Registration("f", "fiducial", "ok", 1280, 720, H, inliers=8, error_estimate_cm=0.4)
    feat = Registration("f", "features", "ok", 1280, 720, H, inliers=120, error_estimate_cm=6.0)
    lost = failed("f", "features", "too_few_inliers", "no", width=1280, height=720)
    calls = []

    def registrar(fid, features):
        r = object.__new__(Registrar)
        r._markers, r._markers_loaded = object(), True
        r._fiducial = lambda image, name: fid
        r._features = lambda image, name, tel: calls.append(name) or features
        return r

    assert registrar(one, feat)._auto(None, "f", None) is feat
    assert registrar(one, lost)._auto(None, "f", None) is one
    calls.clear()
    assert registrar(two, feat)._auto(None, "f", None) is two and calls == []
    no = failed("f", "fiducial", "no_markers", "none", width=1280, height=720)
    assert registrar(no, lost)._auto(None, "f", None) is lost
