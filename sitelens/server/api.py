"""The REST API: sites, drawing, references, flights with registrations, annotations, follow-ups.

All routes sit under ``/api/sites/{site}``; reading needs a viewer (or operator) token,
creating annotations and follow-ups an operator token (see :mod:`sitelens.server.auth`).
Files are served only from inside the site folder (:meth:`Site.resolve`).

An annotation is committed to the site's store before the answer is sent, then pushed to every
viewer of the site (``{"type": "annotation", ...}``). One posted at a frame pixel is mapped to
drawing metres through that frame's stored ``H_drawing_from_frame``; when the frame's image is
still in the server's recent-frame buffer, a crop around the pixel is saved as its snapshot.
"""
from __future__ import annotations

import logging
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Path as PathParam, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, Response
from sqlalchemy import func, select, update

from sitelens.errors import SiteError
from sitelens.geo.homography import apply_homography
from sitelens.register.result import Registration
from sitelens.server.auth import Access, require_operator, require_viewer, token_role, request_token
from sitelens.server.schemas import (DB_INT_MAX, AnnotationIn, AnnotationOut, FlightDetail, FlightOut, FollowupIn,
                                     FollowupOut, GeoOut, ReferenceOut, RegistrationOut, SiteOut)
from sitelens.site import Site
from sitelens.store import AnnotationRow, FlightRow, FollowupRow, ReferenceRow, RegistrationRow

logger = logging.getLogger(__name__)

SNAPSHOT_PX = (320, 240)


def followups_module() -> Any:
    """Part B's follow-up geometry (``sitelens.server.followups``), or None when absent."""
    try:
        from sitelens.server import followups
    except ImportError:
        return None
    return followups


# -- helpers --------------------------------------------------------------------------------
def _site_out(name: str, site: Site, streams: int) -> SiteOut:
    c = site.config
    w, h = site.drawing_size_m
    return SiteOut(name=name, px_per_m=c.px_per_m, width_px=c.width_px, height_px=c.height_px, width_m=w,
                   height_m=h, geo=None if c.geo is None else GeoOut(**vars(c.geo)),
                   drawing_url=f"/api/sites/{name}/drawing", live_ws=f"/api/sites/{name}/live",
                   stream_ws=f"/api/sites/{name}/stream", streams=streams)


def _safe_file(site: Site, rel: str, what: str) -> Path:
    try:
        p = site.resolve(rel)
    except SiteError:
        raise HTTPException(status_code=404, detail=f"{what}: not found") from None
    if not p.is_file():
        raise HTTPException(status_code=404, detail=f"{what}: not found")
    return p


def _annotation_out(site_name: str, r: AnnotationRow) -> AnnotationOut:
    return AnnotationOut(id=r.id, label=r.label, note=r.note or "", author=r.author or "", x_m=r.x_m, y_m=r.y_m,
                         flight_id=r.flight_id, frame=r.frame, frame_px=r.frame_px,
                         snapshot_url=None if not r.snapshot else f"/api/sites/{site_name}/annotations/{r.id}/snapshot",
                         created=r.created)


def _followup_out(r: FollowupRow, plan: dict[str, Any] | None = None) -> FollowupOut:
    return FollowupOut(id=r.id, region_drawing_m=list(r.region_drawing_m), gsd_cm_per_px=r.gsd_cm_per_px,
                       note=r.note or "", status=r.status, closed_by_frame=r.closed_by_frame, created=r.created,
                       closed=r.closed, plan=plan)


def _frame_registration(request: Request, access: Access, flight_id: int, index: int | None,
                        name: str | None) -> tuple[dict[str, Any], str, int | None, bytes | None]:
    """The stored registration JSON of one frame (+ its name, index, JPEG when still buffered)."""
    rt = request.app.state.runtime[access.site_name]

    def same(found: str) -> str:
        # given both, they must name one frame: the name was dropped unsaid where they did not
        if index is not None and name is not None and found != name:
            raise HTTPException(status_code=422, detail=f"flight {flight_id}: frame_index {index} is frame "
                                                        f"{found!r}, not frame {name!r}; give one of the two")
        return found

    item = rt.recent.get(flight_id, index=index, name=name if index is None else None)
    if item is not None:
        return item["registration"], same(item["name"]), item["index"], item["jpeg"]
    with access.site.store.session() as s:
        q = select(RegistrationRow).where(RegistrationRow.flight_id == flight_id)
        q = q.where(RegistrationRow.index == index) if index is not None else q.where(RegistrationRow.frame == name)
        row = s.scalars(q.order_by(RegistrationRow.pk.desc()).limit(1)).first()
        if row is None:
            raise HTTPException(status_code=404, detail=f"flight {flight_id}: no registered frame "
                                                        f"{index if index is not None else name!r}")
        return row.result, same(row.frame), row.index, None


def _write_snapshot(site: Site, jpeg: bytes, px: tuple[float, float], ann_id: int) -> str | None:
    """Save a crop (≤ SNAPSHOT_PX) of the frame around ``px``; returns its path relative to the site."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None
    h, w = img.shape[:2]
    cw, ch = min(SNAPSHOT_PX[0], w), min(SNAPSHOT_PX[1], h)
    x0 = int(np.clip(px[0] - cw / 2, 0, w - cw))
    y0 = int(np.clip(px[1] - ch / 2, 0, h - ch))
    crop = img[y0:y0 + ch, x0:x0 + cw]
    ok, buf = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        return None
    rel = f"snapshots/annotation_{ann_id:06d}.jpg"
    dest = site.resolve(rel)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".snap-", dir=dest.parent)
    with os.fdopen(fd, "wb") as f:
        f.write(buf.tobytes())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, dest)
    return rel


def create_annotation(request: Request, access: Access, body: AnnotationIn) -> AnnotationOut:
    """Map, store (committed) and return one annotation. Runs in a worker thread."""
    frame_name = None
    frame_px = None
    jpeg = None
    if body.px is not None:
        reg_json, frame_name, _, jpeg = _frame_registration(request, access, body.flight_id, body.frame_index,
                                                            body.frame)
        H = reg_json.get("H_drawing_from_frame")
        if not reg_json.get("ok") or H is None:
            raise HTTPException(status_code=422, detail=f"frame {frame_name!r} is not registered "
                                                        f"({reg_json.get('reason') or reg_json.get('status')}); "
                                                        "annotate on the drawing instead")
        w, h = reg_json.get("width") or 0, reg_json.get("height") or 0
        if w and h and not (0 <= body.px[0] <= w and 0 <= body.px[1] <= h):
            raise HTTPException(status_code=422, detail=f"px {list(body.px)} is outside the {w}x{h} frame")
        x_m, y_m = apply_homography(np.asarray(H, float), np.asarray([body.px], float))[0]
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            raise HTTPException(status_code=422, detail="that pixel does not map onto the drawing plane")
        frame_px = [float(body.px[0]), float(body.px[1])]
    else:
        x_m, y_m = body.drawing_m
    _check_near_drawing(access.site, [(x_m, y_m)], "drawing_m" if body.px is None else f"px {list(body.px)}")
    with access.site.store.session() as s:
        row = AnnotationRow(flight_id=body.flight_id if body.px is not None else None, frame=frame_name,
                            frame_px=frame_px, x_m=float(x_m), y_m=float(y_m), label=body.label, note=body.note,
                            author=body.author)
        s.add(row)
        s.flush()
        if jpeg is not None:
            try:
                row.snapshot = _write_snapshot(access.site, jpeg, body.px, row.id)
            except OSError as e:
                logger.warning("annotation %d: no snapshot: %s", row.id, e)
    return _annotation_out(access.site_name, row)


def close_covered_followups(site_name: str, site: Site, reg: Registration, frame_name: str) -> list[dict[str, Any]]:
    """Close the open follow-ups that ``reg`` covers at their asked resolution; returns their events.

    Called from a stream's worker thread after each registered frame; needs part B's
    ``sitelens.server.followups.covers`` (no-op without it).
    """
    fm = followups_module()
    if fm is None or not hasattr(fm, "covers"):
        return []
    events = []
    with site.store.session() as s:
        for row in s.scalars(select(FollowupRow).where(FollowupRow.status == "open")).all():
            if fm.covers(tuple(row.region_drawing_m), row.gsd_cm_per_px, reg):
                # closed only if still open: two streams of the site both read it open, and each
                # closed it (two 'closed' events, the store keeping whichever frame came last)
                done = s.execute(update(FollowupRow).where(FollowupRow.id == row.id, FollowupRow.status == "open")
                                 .values(status="closed", closed_by_frame=frame_name,
                                         closed=datetime.now(timezone.utc)).execution_options(
                                             synchronize_session=False))
                if done.rowcount == 1:
                    s.refresh(row)
                    events.append(row)
    return [{"type": "followup", "action": "closed", "site": site_name,
             "followup": _followup_out(r).model_dump(mode="json")} for r in events]


# -- routes ---------------------------------------------------------------------------------
def build_router() -> APIRouter:
    router = APIRouter(prefix="/api")

    @router.get("/sites", response_model=list[SiteOut], summary="The sites this token may read")
    def list_sites(request: Request) -> list[SiteOut]:
        state = request.app.state
        token = request_token(request)
        if state.settings.auth and token is None:
            raise HTTPException(status_code=401, detail="this needs a token (Authorization: Bearer, or ?token=)")
        out = []
        for name, site in state.sites.items():
            if not state.settings.auth or token_role(site, token) is not None:
                out.append(_site_out(name, site, state.runtime[name].streams))
        if state.settings.auth and not out:
            raise HTTPException(status_code=403, detail="the token is not valid for any site served here")
        return out

    @router.get("/sites/{site}", response_model=SiteOut)
    def get_site(request: Request, access: Access = Depends(require_viewer)) -> SiteOut:
        return _site_out(access.site_name, access.site, request.app.state.runtime[access.site_name].streams)

    @router.get("/sites/{site}/drawing", response_class=FileResponse, summary="The drawing raster (PNG)")
    def drawing(access: Access = Depends(require_viewer)) -> FileResponse:
        return FileResponse(_safe_file(access.site, access.site.config.drawing, "drawing"))

    @router.get("/sites/{site}/references", response_model=list[ReferenceOut])
    def references(access: Access = Depends(require_viewer)) -> list[ReferenceOut]:
        with access.site.store.session() as s:
            rows = s.scalars(select(ReferenceRow).order_by(ReferenceRow.id)).all()
        return [ReferenceOut(id=r.id, image_url=f"/api/sites/{access.site_name}/references/{r.id}/image",
                             width=r.width, height=r.height, H_drawing_from_ref=r.H_drawing_from_ref,
                             residuals_cm=r.residuals_cm, lat=r.lat, lon=r.lon) for r in rows]

    @router.get("/sites/{site}/references/{ref_id}/image", response_class=FileResponse)
    def reference_image(ref_id: str, access: Access = Depends(require_viewer)) -> FileResponse:
        with access.site.store.session() as s:
            row = s.get(ReferenceRow, ref_id)
        if row is None:
            raise HTTPException(status_code=404, detail=f"reference {ref_id!r}: not found")
        return FileResponse(_safe_file(access.site, row.image, f"reference {ref_id!r} image"))

    def _flight_rows(s, where=None) -> list[FlightOut]:
        counts = (select(RegistrationRow.flight_id, func.count(RegistrationRow.pk),
                         func.coalesce(func.sum(RegistrationRow.ok), 0))
                  .group_by(RegistrationRow.flight_id))
        n = {fid: (int(c), int(k)) for fid, c, k in s.execute(counts)}
        q = select(FlightRow).order_by(FlightRow.id)
        if where is not None:
            q = q.where(where)
        return [FlightOut(id=f.id, name=f.name, source=f.source, created=f.created,
                          frames=n.get(f.id, (0, 0))[0], registered=n.get(f.id, (0, 0))[1]) for f in s.scalars(q)]

    @router.get("/sites/{site}/flights", response_model=list[FlightOut])
    def flights(access: Access = Depends(require_viewer)) -> list[FlightOut]:
        with access.site.store.session() as s:
            return _flight_rows(s)

    @router.get("/sites/{site}/flights/{flight_id}", response_model=FlightDetail)
    def flight(flight_id: int = PathParam(ge=0, le=DB_INT_MAX), offset: int = Query(0, ge=0, le=DB_INT_MAX),
               limit: int = Query(1000, ge=1, le=10000),
               access: Access = Depends(require_viewer)) -> FlightDetail:
        with access.site.store.session() as s:
            found = _flight_rows(s, FlightRow.id == flight_id)
            if not found:
                raise HTTPException(status_code=404, detail=f"flight {flight_id}: not found")
            regs = s.scalars(select(RegistrationRow).where(RegistrationRow.flight_id == flight_id)
                             .order_by(RegistrationRow.index, RegistrationRow.pk).offset(offset).limit(limit)).all()
            return FlightDetail(**found[0].model_dump(), registrations=[
                RegistrationOut(index=r.index, frame=r.frame, ok=bool(r.ok), result=r.result) for r in regs])

    @router.get("/sites/{site}/flights/{flight_id}/frames/{index}.jpg", summary="A recent frame (while buffered)")
    def frame_image(request: Request, flight_id: int, index: int, access: Access = Depends(require_viewer)) -> Response:
        item = request.app.state.runtime[access.site_name].recent.get(flight_id, index=index)
        if item is None:
            raise HTTPException(status_code=404, detail=f"flight {flight_id} frame {index}: not in the recent-frame buffer")
        data = item["jpeg"]
        kind = "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"   # the stream takes both
        return Response(data, media_type=kind, headers={"Cache-Control": "max-age=60"})

    @router.get("/sites/{site}/live/latest", summary="The last registered frame of the site, if any")
    def latest(request: Request, access: Access = Depends(require_viewer)) -> dict[str, Any]:
        last = request.app.state.runtime[access.site_name].last_registration
        return {"site": access.site_name, "latest": last}

    @router.get("/sites/{site}/streams", summary="Live streams of the site and the last ones that ended")
    def streams(request: Request, access: Access = Depends(require_viewer)) -> dict[str, Any]:
        rt = request.app.state.runtime[access.site_name]
        w = rt.writer
        return {"live": [s.stats() for s in list(rt.live.values())], "ended": list(rt.ended),
                "registrations_stored": w.written if w else 0, "registrations_not_stored": w.failed if w else 0}

    @router.get("/sites/{site}/annotations", response_model=list[AnnotationOut])
    def annotations(access: Access = Depends(require_viewer)) -> list[AnnotationOut]:
        with access.site.store.session() as s:
            rows = s.scalars(select(AnnotationRow).order_by(AnnotationRow.id)).all()
        return [_annotation_out(access.site_name, r) for r in rows]

    @router.post("/sites/{site}/annotations", response_model=AnnotationOut, status_code=201,
                 summary="Annotate at a drawing point or a frame pixel (committed before the answer)")
    async def post_annotation(request: Request, body: AnnotationIn,
                              access: Access = Depends(require_operator)) -> AnnotationOut:
        out = await run_in_threadpool(create_annotation, request, access, body)
        await request.app.state.hub.publish(access.site_name, {
            "type": "annotation", "site": access.site_name, "annotation": out.model_dump(mode="json")})
        return out

    @router.get("/sites/{site}/annotations/{ann_id}/snapshot", response_class=FileResponse)
    def snapshot(ann_id: int = PathParam(ge=0, le=DB_INT_MAX), access: Access = Depends(require_viewer)) -> FileResponse:
        with access.site.store.session() as s:
            row = s.get(AnnotationRow, ann_id)
        if row is None or not row.snapshot:
            raise HTTPException(status_code=404, detail=f"annotation {ann_id}: no snapshot")
        return FileResponse(_safe_file(access.site, row.snapshot, f"annotation {ann_id} snapshot"))

    @router.get("/sites/{site}/followups", response_model=list[FollowupOut])
    def followups(request: Request, access: Access = Depends(require_viewer)) -> list[FollowupOut]:
        plans = request.app.state.followup_plans
        with access.site.store.session() as s:
            rows = s.scalars(select(FollowupRow).order_by(FollowupRow.id)).all()
        return [_followup_out(r, plans.get((access.site_name, r.id)) or r.plan) for r in rows]

    @router.post("/sites/{site}/followups", response_model=FollowupOut, status_code=201,
                 summary="Ask the drone to re-image a drawing region closer")
    async def post_followup(request: Request, body: FollowupIn,
                            access: Access = Depends(require_operator)) -> FollowupOut:
        out = await run_in_threadpool(_create_followup, request, access, body)
        await request.app.state.hub.publish(access.site_name, {
            "type": "followup", "action": "opened", "site": access.site_name, "followup": out.model_dump(mode="json")})
        return out

    return router


def _check_near_drawing(site: Site, points_m: list[tuple[float, float]], what: str) -> None:
    """422 unless every point (drawing metres) lies on the drawing or within one drawing's size
    of it: a point farther off is no place on this site's plan (and far enough, none that
    WGS84 or the exports can hold)."""
    from sitelens.register.site_setup import far_off_drawing

    w, h = site.drawing_size_m
    off = far_off_drawing(site, np.asarray(points_m, float))
    if off is not None:
        x, y = points_m[off]
        raise HTTPException(status_code=422, detail=f"{what}: ({x:.6g}, {y:.6g}) m lies far off the "
                                                    f"{w:.6g} x {h:.6g} m drawing")


def _create_followup(request: Request, access: Access, body: FollowupIn) -> FollowupOut:
    plan = None
    x0, y0, x1, y1 = body.region_drawing_m
    _check_near_drawing(access.site, [(x0, y0), (x1, y1)], "region_drawing_m")
    fm = followups_module()
    last = request.app.state.runtime[access.site_name].last_registration
    if fm is not None and hasattr(fm, "plan_followup"):
        from sitelens.server.stream import telemetry_record
        try:
            reg = tel = None
            if last is not None:
                reg = Registration.from_json(last["registration"])
                tel = telemetry_record({"frame": int(last.get("index") or 0), **last.get("telemetry", {})})
            plan = fm.plan_followup(tuple(body.region_drawing_m), body.gsd_cm_per_px, reg, tel,
                                    access.site.intrinsics(), access.site.config.geo)
        except Exception as e:  # the request stands without a plan; say why
            logger.warning("follow-up plan failed: %s", e)
            plan = {"error": f"{type(e).__name__}: {e}"}
    with access.site.store.session() as s:
        row = FollowupRow(region_drawing_m=list(body.region_drawing_m), gsd_cm_per_px=body.gsd_cm_per_px,
                          note=body.note, plan=plan)
        s.add(row)
        s.flush()
    if plan is not None:
        request.app.state.followup_plans[(access.site_name, row.id)] = plan
    return _followup_out(row, plan)
