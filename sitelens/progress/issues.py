"""BCF issues for the elements that are behind (due and not built), one topic each, to open in
any BIM tool (BCF 2.1 by default): the viewpoint is the registered photo that shows the element
largest, as a perspective camera in the IFC's own coordinates, with the element selected and
coloured; the snapshot is that photo with the plan drawn over it; the description gives the
evidence (points found against expected, visible area).
"""
from __future__ import annotations

import math
from datetime import datetime, timezone

import cv2
import numpy as np

from sitelens.io.bcf import BcfProject, BcfTopic, PerspectiveView, bcfzip_bytes
from sitelens.io.exif import is_turned, visual_up_camera
from sitelens.progress.status import ElementStatus, ViewCamera

ISSUE_STATES = ("behind", "not_built")     # not_built: no schedule date, and not there


def perspective_in_plan(cam: ViewCamera, plan_from_model: np.ndarray) -> PerspectiveView:
    """A photo's camera as a BCF perspective view in the plan's frame (plan_from_model: 4 × 4
    similarity from the camera's frame; the identity when the camera is in the plan's frame)."""
    A = plan_from_model[:3, :3]
    Rw = cam.R.T                                  # world from camera: columns are the camera axes
    pos = A @ cam.centre + plan_from_model[:3, 3]
    # forward = +z; up = the photo's top as shown (−y, unless EXIF Orientation turns it), and
    # the field of view and aspect of the photo as shown (its snapshot is turned alike)
    d, up = A @ Rw[:, 2], A @ Rw @ np.asarray(visual_up_camera(cam.orientation), float)
    turned = is_turned(cam.orientation)
    fov = math.degrees(2 * math.atan((cam.width / 2 / cam.K[0, 0]) if turned else (cam.height / 2 / cam.K[1, 1])))
    aspect = cam.height / cam.width if turned else cam.width / cam.height
    return PerspectiveView(tuple(pos), tuple(d / np.linalg.norm(d)), tuple(up / np.linalg.norm(up)), fov, aspect)


def progress_topics(elements: list[ElementStatus], states: list[str], best_view: dict[int, int],
                    cams: list[ViewCamera], plan_from_model: np.ndarray, snapshots: dict[int, bytes],
                    colours: np.ndarray, planned: dict[str, str], *, author: str = "sitelens progress",
                    created: datetime | None = None) -> list[BcfTopic]:
    """One topic per element whose state is in ISSUE_STATES. best_view: element index → camera
    index (elements no camera shows get no viewpoint camera of their own and are skipped);
    snapshots: camera index → PNG bytes."""
    created = created or datetime.now(timezone.utc)
    out = []
    for i, (e, st) in enumerate(zip(elements, states)):
        if st not in ISSUE_STATES or i not in best_view:
            continue
        c = best_view[i]
        due = planned.get(e.guid)
        what = f"behind schedule (due {due})" if st == "behind" else "not built"
        ev = f"{e.points} as-built points on it against {e.expected_points:.0f} expected" if e.expected_points else \
            f"{e.points} as-built points on it"
        out.append(BcfTopic(
            key=e.guid, title=f"{e.name or e.ifc_class}: {what}", created=created, author=author,
            view=perspective_in_plan(cams[c], plan_from_model),
            description=f"{e.ifc_class} {e.guid}{' on ' + e.storey if e.storey else ''}: {ev}; "
                        f"{e.visible_area_m2:.1f} of {e.area_m2:.1f} m² seen by the photos. Viewpoint: photo "
                        f"{cams[c].name}.",
            labels=("progress", st), snapshot_png=snapshots.get(c), components=(e.guid,),
            colour_hex="%02X%02X%02X" % tuple(int(x) for x in colours[i]), index=len(out) + 1))
    return out


def png_snapshot(bgr: np.ndarray, max_width: int = 1024) -> bytes:
    """PNG bytes of an image, at most max_width pixels wide."""
    if bgr.shape[1] > max_width:
        bgr = cv2.resize(bgr, (max_width, int(round(bgr.shape[0] * max_width / bgr.shape[1]))),
                         interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError("could not encode a PNG snapshot")
    return buf.tobytes()


def issues_bcfzip(topics: list[BcfTopic], project_name: str, ifc_name: str, version: str = "2.1") -> bytes:
    """The .bcfzip of the topics, about the IFC file ifc_name."""
    return bcfzip_bytes(topics, BcfProject(project_name, drawing_name=ifc_name), version)
