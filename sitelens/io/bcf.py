"""BIM Collaboration Format (BCF) 2.1 and 3.0 archives (``.bcfzip``), written by sitelens.

The XML is written here with :mod:`xml.etree.ElementTree` (the ``bcf-client`` package is GPLv3);
the files follow buildingSMART's published schemas (``tests/fixtures/bcf_schemas``):

``bcf.version``                        ``Version`` (2.1: with ``DetailedVersion``)
``project.bcfp``                       2.1 ``ProjectExtension`` / 3.0 ``ProjectInfo``
``extensions.xml`` (3.0)               the topic types, statuses, labels and users used
``documents.xml`` + ``documents/`` (3.0) the drawing raster, referenced by every topic
``<topic guid>/markup.bcf``            one topic: title, label, author, note, its viewpoint
``<topic guid>/viewpoint.bcfv``        an orthogonal camera looking square at the drawing point, or
                                       (progress issues) a perspective camera where a photo was
                                       taken, with the IFC elements selected and coloured
``<topic guid>/snapshot.png``          the snapshot (a crop of the frame, or of the drawing)

Frames of reference: a BCF viewpoint lives in the model's world coordinates, metres. For a
drawing (a facade elevation) sitelens uses the world frame in which drawing point ``(x, y)``
lies at ``x·a + y·up`` — ``a`` the horizontal unit vector along the facade's compass bearing
(``FacadeGeo.azimuth_deg``; east when the site has no georeference), ``up`` = +Z — i.e. the local
ENU frame at the drawing origin. The camera stands on the facade's outward side (normal
``n = a × up``), looks along ``-n`` with +Z up, so the drawing reads as it does on paper.
"""
from __future__ import annotations

import io
import logging
import math
import re
import uuid
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Iterable, Literal
from xml.etree import ElementTree as ET

import numpy as np

from sitelens.errors import InputError

logger = logging.getLogger(__name__)

BcfVersion = Literal["2.1", "3.0"]
VERSIONS: tuple[str, ...] = ("2.1", "3.0")
#: sitelens' namespace for deterministic GUIDs (uuid5 of site name + annotation id).
GUID_NAMESPACE = uuid.UUID("6f1d3c52-8a57-4bd0-9a43-5b7f0c1e2d11")
TOPIC_TYPE = "Issue"
TOPIC_STATUS = "Open"


@dataclass(frozen=True)
class OrthoView:
    """An orthogonal camera square on the drawing plane.

    ``target_drawing_m``: (x, y) metres, the point the camera looks at; ``height_m``: the
    visible height of the view in metres (BCF ``ViewToWorldScale``); ``aspect``: width/height
    of the view (3.0 ``AspectRatio``); ``azimuth_deg``: compass bearing of the drawing's +x
    axis (90 = east); ``standoff_m``: how far in front of the plane the camera stands.
    """

    target_drawing_m: tuple[float, float]
    height_m: float
    aspect: float = 4 / 3
    azimuth_deg: float = 90.0
    standoff_m: float = 10.0

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a, up, n): drawing +x, drawing +y and the outward normal in world coordinates, (3,) each."""
        az = math.radians(self.azimuth_deg)
        a = np.array([math.sin(az), math.cos(az), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        return a, up, np.cross(a, up)

    def world(self, xy: tuple[float, float] | np.ndarray) -> np.ndarray:
        """Drawing metres (2,) → world metres (3,)."""
        a, up, _ = self.axes()
        return float(xy[0]) * a + float(xy[1]) * up

    def camera(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(viewpoint, direction, up_vector) of the camera in world coordinates, (3,) each."""
        _, up, n = self.axes()
        p = self.world(self.target_drawing_m)
        return p + self.standoff_m * n, -n, up


@dataclass(frozen=True)
class PerspectiveView:
    """A perspective camera in the BIM model's world coordinates (metres): ``position``, unit
    view ``direction`` and ``up`` vectors, vertical field of view in degrees, aspect w/h."""

    position: tuple[float, float, float]
    direction: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    aspect: float = 4 / 3

    def camera(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(viewpoint, direction, up_vector), (3,) each; the vectors normalised."""
        d, u = np.asarray(self.direction, float), np.asarray(self.up, float)
        return np.asarray(self.position, float), d / np.linalg.norm(d), u / np.linalg.norm(u)


@dataclass(frozen=True)
class BcfTopic:
    """One topic (one annotation). ``key``: a stable id (e.g. the annotation id) for the GUIDs.

    ``snapshot_png``: PNG bytes or None; ``marker_drawing_m``: where to draw a small cross
    (the annotated point) as viewpoint ``Lines``, metres; ``marker_size_m``: its arm length.
    ``components``: IFC GlobalIds the viewpoint selects (and colours ``colour_hex``, "RRGGBB").
    """

    key: str
    title: str
    created: datetime
    author: str
    view: OrthoView | PerspectiveView
    description: str = ""
    labels: tuple[str, ...] = ()
    comment: str = ""
    snapshot_png: bytes | None = None
    marker_drawing_m: tuple[float, float] | None = None
    marker_size_m: float = 0.25
    index: int | None = None
    components: tuple[str, ...] = ()
    colour_hex: str | None = None


@dataclass(frozen=True)
class BcfProject:
    """The project the topics belong to. ``drawing_name``: the file the topics are about (a
    drawing raster, or the IFC for progress issues); ``drawing_png``: the raster, attached in 3.0."""

    name: str
    drawing_name: str = "drawing.png"
    drawing_png: bytes | None = None
    extra_labels: tuple[str, ...] = field(default_factory=tuple)


def guid(project: str, key: str, kind: str) -> str:
    """A deterministic lowercase GUID (both schemas' ``Guid`` pattern) for ``kind`` of ``key``."""
    return str(uuid.uuid5(GUID_NAMESPACE, f"{project}\x00{kind}\x00{key}"))


def _dt(d: datetime) -> str:
    if d.tzinfo is None:
        d = d.replace(tzinfo=timezone.utc)
    return d.isoformat(timespec="seconds")


_NOT_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrib: str) -> ET.Element:
    """A child element; characters XML 1.0 cannot hold (control characters, lone surrogates)
    are left out of its text, which ElementTree would otherwise write as a file no reader opens."""
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = _NOT_XML.sub("", text)
    return el


def _xyz(parent: ET.Element, tag: str, v: np.ndarray) -> None:
    el = _sub(parent, tag)
    for name, val in zip("XYZ", v):
        _sub(el, name, repr(float(round(val, 9)) + 0.0))


def _bytes(root: ET.Element) -> bytes:
    """The document as UTF-8 XML. A carriage return in text (a note's CRLF) is written as
    ``&#13;``: ElementTree writes it raw, and XML readers turn a raw CR into LF, so the note read
    back would not be the note stored (attributes already have it escaped; nothing else writes one)."""
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="utf-8", xml_declaration=True).replace(b"\r", b"&#13;")


def _nonblank(s: str, what: str) -> str:
    s = " ".join(str(s).split())
    if not s:
        raise InputError(f"{what}: must not be empty or blank")
    return s


# -- the files -------------------------------------------------------------------------------
def version_xml(version: BcfVersion) -> bytes:
    root = ET.Element("Version", VersionId=version)
    if version == "2.1":
        _sub(root, "DetailedVersion", "2.1")
    return _bytes(root)


def project_xml(project: BcfProject, version: BcfVersion) -> bytes:
    pid = guid(project.name, "project", "project")
    if version == "2.1":
        root = ET.Element("ProjectExtension")
        p = _sub(root, "Project", ProjectId=pid)
        _sub(p, "Name", project.name)
        _sub(root, "ExtensionSchema", "")
    else:
        root = ET.Element("ProjectInfo")
        p = _sub(root, "Project", ProjectId=pid)
        _sub(p, "Name", project.name)
    return _bytes(root)


def extensions_xml(topics: list[BcfTopic], project: BcfProject) -> bytes:
    """BCF 3.0 ``extensions.xml``: the vocabularies the topics use."""
    root = ET.Element("Extensions")
    _sub(_sub(root, "TopicTypes"), "TopicType", TOPIC_TYPE)
    _sub(_sub(root, "TopicStatuses"), "TopicStatus", TOPIC_STATUS)
    labels = sorted({" ".join(lb.split()) for t in topics for lb in t.labels if lb.strip()} | set(project.extra_labels))
    if labels:
        el = _sub(root, "TopicLabels")
        for lb in labels:
            _sub(el, "TopicLabel", lb)
    users = sorted({_nonblank(t.author, "author") for t in topics})
    if users:
        el = _sub(root, "Users")
        for u in users:
            _sub(el, "User", u)
    return _bytes(root)


def documents_xml(project: BcfProject) -> bytes:
    """BCF 3.0 ``documents.xml`` listing the drawing (stored as ``documents/<guid>``)."""
    root = ET.Element("DocumentInfo")
    if project.drawing_png is not None:
        docs = _sub(root, "Documents")
        d = _sub(docs, "Document", Guid=guid(project.name, "drawing", "document"))
        _sub(d, "Filename", project.drawing_name)
        _sub(d, "Description", "the site drawing (sitelens drawing metres: origin bottom-left, x right, y up)")
    return _bytes(root)


def markup_xml(topic: BcfTopic, project: BcfProject, version: BcfVersion) -> bytes:
    """``markup.bcf`` of one topic, in the element order the schema's sequences demand."""
    tg = guid(project.name, topic.key, "topic")
    vg = guid(project.name, topic.key, "viewpoint")
    cg = guid(project.name, topic.key, "comment")
    author = _nonblank(topic.author, "author")
    title = _nonblank(topic.title, "title")
    labels = [" ".join(lb.split()) for lb in topic.labels if lb.strip()]
    root = ET.Element("Markup")
    header = _sub(root, "Header")
    if version == "2.1":
        f = _sub(header, "File", isExternal="true")
    else:
        f = _sub(_sub(header, "Files"), "File", IsExternal="true")
    _sub(f, "Filename", project.drawing_name)
    t = _sub(root, "Topic", Guid=tg, TopicType=TOPIC_TYPE, TopicStatus=TOPIC_STATUS)
    _sub(t, "Title", title)
    if topic.index is not None:
        _sub(t, "Index", str(int(topic.index)))
    if version == "2.1":
        for lb in labels:
            _sub(t, "Labels", lb)
    elif labels:
        el = _sub(t, "Labels")
        for lb in labels:
            _sub(el, "Label", lb)
    _sub(t, "CreationDate", _dt(topic.created))
    _sub(t, "CreationAuthor", author)
    if topic.description.strip():
        _sub(t, "Description", topic.description)
    comment = topic.comment.strip()
    if version == "3.0" and project.drawing_png is not None:
        refs = _sub(t, "DocumentReferences")
        dr = _sub(refs, "DocumentReference", Guid=guid(project.name, topic.key, "docref"))
        _sub(dr, "DocumentGuid", guid(project.name, "drawing", "document"))
        _sub(dr, "Description", "the site drawing")
    # 2.1: Comment and Viewpoints follow the Topic in Markup; 3.0: they are lists inside the Topic.
    if comment:
        parent = root if version == "2.1" else _sub(t, "Comments")
        c = _sub(parent, "Comment", Guid=cg)
        _sub(c, "Date", _dt(topic.created))
        _sub(c, "Author", author)
        _sub(c, "Comment", comment)
        _sub(c, "Viewpoint", Guid=vg)
    if version == "2.1":
        vp = _sub(root, "Viewpoints", Guid=vg)
    else:
        vp = _sub(_sub(t, "Viewpoints"), "ViewPoint", Guid=vg)
    _sub(vp, "Viewpoint", "viewpoint.bcfv")
    if topic.snapshot_png is not None:
        _sub(vp, "Snapshot", "snapshot.png")
    return _bytes(root)


#: an IFC GlobalId as BCF's ``IfcGuid`` takes it: 22 characters of IFC's base-64 alphabet
IFC_GUID = re.compile(r"[0-9A-Za-z_$]{22}")


def is_ifc_guid(g: str) -> bool:
    """Whether ``g`` is a 22-character IFC GlobalId (BCF's ``IfcGuid`` pattern)."""
    return IFC_GUID.fullmatch(g) is not None


def _component(parent: ET.Element, g: str) -> None:
    """One ``Component``: by ``IfcGuid`` where ``g`` is an IFC GlobalId; else (a UUID an exporter
    wrote as GlobalId) by ``AuthoringToolId`` only, IfcGuid being optional and held to 22 characters
    of IFC's alphabet by both schemas; a blank one is left out (3.0 takes no blank id)."""
    if is_ifc_guid(g):
        _sub(parent, "Component", IfcGuid=g)
    elif g.strip():
        _sub(_sub(parent, "Component"), "AuthoringToolId", g)


def _components(root: ET.Element, topic: BcfTopic, version: BcfVersion) -> None:
    """``Components``: the topic's IFC elements selected, everything visible, them coloured (see
    ``_component`` for a GlobalId that is not an IFC one)."""
    ids = [g for g in topic.components if g.strip()]
    comps = _sub(root, "Components")
    if ids:
        sel = _sub(comps, "Selection")
        for g in ids:
            _component(sel, g)
    _sub(comps, "Visibility", DefaultVisibility="true")
    if topic.colour_hex and ids:
        col = _sub(_sub(comps, "Coloring"), "Color", Color=topic.colour_hex)
        holder = col if version == "2.1" else _sub(col, "Components")
        for g in ids:
            _component(holder, g)


def viewpoint_xml(topic: BcfTopic, project: BcfProject, version: BcfVersion) -> bytes:
    """``viewpoint.bcfv``: the camera (orthogonal on the drawing, or perspective), the selected
    components and, as ``Lines``, a cross at an annotated drawing point."""
    view = topic.view
    root = ET.Element("VisualizationInfo", Guid=guid(project.name, topic.key, "viewpoint"))
    if topic.components:
        _components(root, topic, version)
    perspective = isinstance(view, PerspectiveView)
    if perspective and not (0 < view.fov_deg < 180 and view.aspect > 0):
        raise InputError(f"viewpoint: field of view must be in (0, 180)°, got {view.fov_deg}")
    if not perspective and not (view.height_m > 0 and math.isfinite(view.height_m)):
        raise InputError(f"viewpoint height: must be a positive number of metres, got {view.height_m}")
    cam = _sub(root, "PerspectiveCamera" if perspective else "OrthogonalCamera")
    for tag, v in zip(("CameraViewPoint", "CameraDirection", "CameraUpVector"), view.camera()):
        _xyz(cam, tag, v)
    if perspective:
        _sub(cam, "FieldOfView", repr(float(view.fov_deg)))
    else:
        _sub(cam, "ViewToWorldScale", repr(float(view.height_m)))
    if version == "3.0":
        _sub(cam, "AspectRatio", repr(float(view.aspect)))
    if perspective:
        return _bytes(root)
    if topic.marker_drawing_m is not None:
        x, y = topic.marker_drawing_m
        s = topic.marker_size_m
        lines = _sub(root, "Lines")
        for (x0, y0), (x1, y1) in (((x - s, y), (x + s, y)), ((x, y - s), (x, y + s))):
            ln = _sub(lines, "Line")
            _xyz(ln, "StartPoint", view.world((x0, y0)))
            _xyz(ln, "EndPoint", view.world((x1, y1)))
    return _bytes(root)


def bcfzip_bytes(topics: Iterable[BcfTopic], project: BcfProject, version: str = "2.1") -> bytes:
    """The whole ``.bcfzip`` archive, in memory (one folder per topic, named by its GUID)."""
    if version not in VERSIONS:
        raise InputError(f"version: BCF version must be one of {', '.join(VERSIONS)}, got {version!r}")
    topics = list(topics)
    _nonblank(project.name, "project name")
    keys = [t.key for t in topics]
    if len(set(keys)) != len(keys):
        raise InputError("topics: two topics have the same key")
    # a blank GlobalId is left out of the viewpoint (:func:`_components`): not one written as AuthoringToolId
    odd = list(dict.fromkeys(g for t in topics for g in t.components if g.strip() and not is_ifc_guid(g)))
    if odd:      # one warning for the archive, not one per topic
        logger.warning("BCF: %d component GlobalId%s not IFC GlobalIds (22 characters of 0-9, A-Z, a-z, _ and $), "
                       "e.g. %r: written as AuthoringToolId without IfcGuid; a BIM tool may not find %s in the model",
                       len(odd), "s are" if len(odd) > 1 else " is", odd[0][:64], "them" if len(odd) > 1 else "it")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("bcf.version", version_xml(version))  # type: ignore[arg-type]
        z.writestr("project.bcfp", project_xml(project, version))  # type: ignore[arg-type]
        if version == "3.0":
            z.writestr("extensions.xml", extensions_xml(topics, project))
            z.writestr("documents.xml", documents_xml(project))
            if project.drawing_png is not None:
                z.writestr(f"documents/{guid(project.name, 'drawing', 'document')}", project.drawing_png,
                           compress_type=zipfile.ZIP_STORED)
        for t in topics:
            folder = guid(project.name, t.key, "topic")
            z.writestr(f"{folder}/markup.bcf", markup_xml(t, project, version))  # type: ignore[arg-type]
            z.writestr(f"{folder}/viewpoint.bcfv", viewpoint_xml(t, project, version))  # type: ignore[arg-type]
            if t.snapshot_png is not None:
                z.writestr(f"{folder}/snapshot.png", t.snapshot_png, compress_type=zipfile.ZIP_STORED)  # PNG: compressed already
    return buf.getvalue()
