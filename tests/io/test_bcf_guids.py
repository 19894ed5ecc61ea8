"""BCF viewpoints of elements whose GlobalId is not an IFC one (a UUID some exporters write):
the archive still validates against buildingSMART's XSDs, with one warning."""
from __future__ import annotations

import io
import logging
import zipfile
from datetime import datetime, timezone
from pathlib import Path
from xml.etree import ElementTree as ET

import pytest
import xmlschema

from sitelens.io.bcf import BcfProject, BcfTopic, PerspectiveView, bcfzip_bytes

SCHEMAS = Path(__file__).resolve().parents[1] / "fixtures" / "bcf_schemas"
UUID = "3f2504e0-4f89-11d3-9a0c-0305e82c3301"
IFC = "3Jm4rKg5z2bA49x2BLo4eY"


def _topic(key: str, components: tuple[str, ...]) -> BcfTopic:
    return BcfTopic(key=key, title=f"{key}: not built", created=datetime(2026, 5, 4, tzinfo=timezone.utc),
                    author="sitelens progress", view=PerspectiveView((0.0, -20.0, 1.6), (0.0, 1.0, 0.0),
                                                                     (0.0, 0.0, 1.0), 45.0),
                    components=components, colour_hex="D7301F")


@pytest.mark.parametrize("version", ["2.1", "3.0"])
def test_a_non_ifc_globalid_is_written_without_ifcguid_and_the_viewpoint_validates(version, caplog):
    topics = [_topic(UUID, (UUID,)), _topic(IFC, (IFC,)), _topic("other", ("{0F9A1B2C-uuid-like}",)),
              _topic("blank", ("  ",))]
    with caplog.at_level(logging.WARNING, logger="sitelens.io.bcf"):
        data = bcfzip_bytes(topics, BcfProject("site", drawing_name="plan.ifc"), version)
    warned = [r for r in caplog.records if r.name == "sitelens.io.bcf"]
    assert len(warned) == 1 and UUID in warned[0].getMessage() and "AuthoringToolId" in warned[0].getMessage()
    schema = xmlschema.XMLSchema(str(SCHEMAS / version / "visinfo.xsd"))
    z = zipfile.ZipFile(io.BytesIO(data))
    vps = [z.read(n) for n in z.namelist() if n.endswith("viewpoint.bcfv")]
    assert len(vps) == 4
    seen = {}
    for vp in vps:
        errors = list(schema.iter_errors(vp.decode("utf-8")))
        assert not errors, f"{version}: {errors[0]}"
        root = ET.fromstring(vp)
        for c in root.iter("Component"):
            seen.setdefault(c.get("IfcGuid") or c.findtext("AuthoringToolId"), []).append(c.get("IfcGuid"))
    assert seen[IFC] == [IFC, IFC]                       # selected and coloured, by IfcGuid
    assert seen[UUID] == [None, None]                    # by AuthoringToolId only
    assert "  " not in seen and "{0F9A1B2C-uuid-like}" in seen


def test_ifc_globalids_alone_give_no_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="sitelens.io.bcf"):
        bcfzip_bytes([_topic(IFC, (IFC,))], BcfProject("site", drawing_name="plan.ifc"))
    assert not [r for r in caplog.records if r.name == "sitelens.io.bcf"]


def test_the_warning_counts_only_the_globalids_written_as_authoringtoolid(caplog):
    """A blank GlobalId is left out of the viewpoint: it was counted among those "written as
    AuthoringToolId" (3 said for 2 written), and alone it warned of nothing written."""
    topics = [_topic(UUID, (UUID, "  ")), _topic("other", ("{0F9A1B2C-uuid-like}", "")), _topic(IFC, (IFC,))]
    with caplog.at_level(logging.WARNING, logger="sitelens.io.bcf"):
        bcfzip_bytes(topics, BcfProject("site", drawing_name="plan.ifc"))
    warned = [r.getMessage() for r in caplog.records if r.name == "sitelens.io.bcf"]
    assert len(warned) == 1 and warned[0].startswith("BCF: 2 component GlobalIds are not IFC GlobalIds"), warned
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sitelens.io.bcf"):
        bcfzip_bytes([_topic(IFC, (IFC, " ")), _topic("blank", ("",))], BcfProject("site", drawing_name="plan.ifc"))
    assert not [r for r in caplog.records if r.name == "sitelens.io.bcf"]
