"""BCF 2.1 / 3.0 export: every XML file of the archive validates against buildingSMART's XSDs."""
from __future__ import annotations

import io
import zipfile
from datetime import datetime, timezone
from pathlib import Path
from xml.etree import ElementTree as ET

import cv2
import numpy as np
import pytest
import xmlschema

from sitelens.errors import InputError
from sitelens.annotations import load_annotations, to_bcfzip
from sitelens.io.bcf import BcfProject, BcfTopic, OrthoView, bcfzip_bytes, guid
from sitelens.site import FacadeGeo, Site
from sitelens.store import AnnotationRow

SCHEMAS = Path(__file__).resolve().parents[1] / "fixtures" / "bcf_schemas"

#: archive member (by its file name) → the schema that defines it, per version.
SCHEMA_OF = {
    "2.1": {"bcf.version": "version.xsd", "project.bcfp": "project.xsd", "markup.bcf": "markup.xsd",
            "viewpoint.bcfv": "visinfo.xsd"},
    "3.0": {"bcf.version": "version.xsd", "project.bcfp": "project.xsd", "markup.bcf": "markup.xsd",
            "viewpoint.bcfv": "visinfo.xsd", "extensions.xml": "extensions.xsd", "documents.xml": "documents.xsd"},
}


@pytest.fixture(scope="module")
def schemas() -> dict[str, dict[str, xmlschema.XMLSchema]]:
    return {v: {f: xmlschema.XMLSchema(str(SCHEMAS / v / f)) for f in set(m.values())} for v, m in SCHEMA_OF.items()}


@pytest.fixture
def annotated_site(tmp_path) -> Site:
    rng = np.random.default_rng(1)
    drawing = cv2.GaussianBlur((rng.random((400, 800, 3)) * 255).astype(np.uint8), (0, 0), 2)
    site = Site.init(tmp_path / "site", drawing, 40.0, name="tepper",
                     geo=FacadeGeo(lat=40.4443, lon=-79.9436, alt=300.0, azimuth_deg=90.0))
    crop = np.full((60, 80, 3), 90, np.uint8)
    (site.root / "snapshots").mkdir()
    cv2.imwrite(str(site.root / "snapshots" / "a1.jpg"), crop)
    with site.store.session() as s:
        s.add(AnnotationRow(x_m=3.5, y_m=4.25, label="crack", note="hairline crack, 40 cm, by the sill",
                            author="engineer", frame="frames/frame_0003.jpg", frame_px=[321.5, 200.0],
                            snapshot="snapshots/a1.jpg", created=datetime(2026, 12, 13, 9, 0, tzinfo=timezone.utc)))
        s.add(AnnotationRow(x_m=12.0, y_m=1.0, label="spalling & <rust>", note="", author="",
                            created=datetime(2026, 12, 13, 9, 5, tzinfo=timezone.utc)))
    return site


def _validate_archive(data: bytes, version: str, schemas) -> dict[str, bytes]:
    z = zipfile.ZipFile(io.BytesIO(data))
    files = {n: z.read(n) for n in z.namelist()}
    checked = 0
    for name, content in files.items():
        base = name.rsplit("/", 1)[-1]
        if base.endswith(".png") or name.startswith("documents/"):
            continue
        assert base in SCHEMA_OF[version], f"unexpected member {name}"
        schema = schemas[version][SCHEMA_OF[version][base]]
        errors = list(schema.iter_errors(content.decode("utf-8")))
        assert not errors, f"{version} {name}: {errors[0]}"
        checked += 1
    assert checked >= 4
    return files


@pytest.mark.parametrize("version", ["2.1", "3.0"])
def test_bcfzip_validates_against_xsd(annotated_site, schemas, version):
    recs = load_annotations(annotated_site)
    data = to_bcfzip(annotated_site, recs, version)
    files = _validate_archive(data, version, schemas)
    assert ET.fromstring(files["bcf.version"]).get("VersionId") == version
    topics = sorted({n.split("/")[0] for n in files if n.endswith("/markup.bcf")})
    assert len(topics) == 2  # one topic per annotation
    if version == "3.0":
        assert {"extensions.xml", "documents.xml"} <= set(files)
        doc = ET.fromstring(files["documents.xml"]).find("Documents/Document")
        assert f"documents/{doc.get('Guid')}" in files
    for t in topics:
        snap = cv2.imdecode(np.frombuffer(files[f"{t}/snapshot.png"], np.uint8), cv2.IMREAD_COLOR)
        assert snap is not None and snap.size > 0
        m = ET.fromstring(files[f"{t}/markup.bcf"])
        assert m.find("Topic").get("Guid") == t


def test_snapshot_is_the_frame_crop_and_viewpoint_looks_at_the_point(annotated_site, schemas):
    recs = load_annotations(annotated_site)
    files = _validate_archive(to_bcfzip(annotated_site, recs, "2.1"), "2.1", schemas)
    t = guid("tepper", "1", "topic")
    snap = cv2.imdecode(np.frombuffer(files[f"{t}/snapshot.png"], np.uint8), cv2.IMREAD_COLOR)
    assert snap.shape == (60, 80, 3)  # the stored frame crop, not a drawing crop
    m = ET.fromstring(files[f"{t}/markup.bcf"])
    assert m.find("Topic/Title").text == "crack"
    assert m.find("Comment/Comment").text.startswith("hairline crack")
    vp = ET.fromstring(files[f"{t}/viewpoint.bcfv"]).find("OrthogonalCamera")
    p = np.array([float(vp.find(f"CameraViewPoint/{a}").text) for a in "XYZ"])
    d = np.array([float(vp.find(f"CameraDirection/{a}").text) for a in "XYZ"])
    # azimuth 90°: drawing +x = east, +y = up, the facade faces south; the camera looks north at (3.5, ·, 4.25)
    np.testing.assert_allclose(d, [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(p + 10.0 * d, [3.5, 0.0, 4.25], atol=1e-9)
    # the second annotation had no snapshot: a drawing crop of the documented size stands in
    t2 = guid("tepper", "2", "topic")
    snap2 = cv2.imdecode(np.frombuffer(files[f"{t2}/snapshot.png"], np.uint8), cv2.IMREAD_COLOR)
    assert snap2.shape == (400, 400, 3)
    assert ET.fromstring(files[f"{t2}/markup.bcf"]).find("Topic/Title").text == "spalling & <rust>"


def test_schema_check_catches_a_broken_markup(schemas):
    """The validation is not vacuous: a markup without its Title fails the 2.1 and 3.0 schemas."""
    topic = BcfTopic(key="k", title="t", created=datetime(2026, 1, 1, tzinfo=timezone.utc), author="a",
                     view=OrthoView((1.0, 1.0), 3.0))
    for version in ("2.1", "3.0"):
        data = bcfzip_bytes([topic], BcfProject(name="p"), version)
        z = zipfile.ZipFile(io.BytesIO(data))
        markup = z.read(f"{guid('p', 'k', 'topic')}/markup.bcf").decode()
        schema = schemas[version]["markup.xsd"]
        assert schema.is_valid(markup)
        assert not schema.is_valid(markup.replace("<Title>t</Title>", ""))


def test_bad_input():
    topic = BcfTopic(key="k", title="  ", created=datetime(2026, 1, 1, tzinfo=timezone.utc), author="a",
                     view=OrthoView((1.0, 1.0), 3.0))
    with pytest.raises(InputError, match="title"):
        bcfzip_bytes([topic], BcfProject(name="p"), "2.1")
    with pytest.raises(InputError, match="version"):
        bcfzip_bytes([], BcfProject(name="p"), "2.0")


@pytest.mark.parametrize("version", ["2.1", "3.0"])
def test_perspective_viewpoint_with_selected_ifc_elements_validates(schemas, version):
    from sitelens.io.bcf import PerspectiveView

    t = BcfTopic(key="3vB2YO$MX4xv5uCqZZG05x", title="B4 south wall: behind schedule (due 2026-04-30)",
                 created=datetime(2026, 5, 4, 9, tzinfo=timezone.utc), author="sitelens progress",
                 view=PerspectiveView((1.0, -20.0, 1.6), (0.0, 2.0, 0.0), (0.0, 0.0, 1.0), 47.6, 4 / 3),
                 labels=("progress", "behind"), snapshot_png=cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes(),
                 components=("3vB2YO$MX4xv5uCqZZG05x", "0K7w7JJkr2Gu7hGcHFqQ$a"), colour_hex="D7301F")
    files = _validate_archive(bcfzip_bytes([t], BcfProject("site", drawing_name="plan.ifc"), version), version, schemas)
    vp = ET.fromstring(next(v for k, v in files.items() if k.endswith("viewpoint.bcfv")))
    cam = vp.find("PerspectiveCamera")
    assert [float(cam.find(f"CameraDirection/{a}").text) for a in "XYZ"] == [0.0, 1.0, 0.0]   # normalised
    assert float(cam.find("FieldOfView").text) == pytest.approx(47.6)
    assert [c.get("IfcGuid") for c in vp.find("Components/Selection")] == list(t.components)
    mk = ET.fromstring(next(v for k, v in files.items() if k.endswith("markup.bcf")))
    assert mk.find(".//Filename").text == "plan.ifc"
    with pytest.raises(InputError, match="field of view"):
        bcfzip_bytes([BcfTopic(key="k", title="t", created=t.created, author="a",
                               view=PerspectiveView((0, 0, 0), (0, 1, 0), (0, 0, 1), 0.0))], BcfProject("site"))
