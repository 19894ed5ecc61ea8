"""Annotation exports over HTTP: BCF (2.1 / 3.0), GeoJSON and CSV of a site's annotations.

``GET /api/sites/{site}/annotations.bcfzip?version=2.1|3.0``
``GET /api/sites/{site}/annotations.geojson?crs=auto|wgs84|drawing``
``GET /api/sites/{site}/annotations.csv``

Each needs a viewer (or operator) token of the site. The work is blocking (store reads, PNG
encoding), so the routes are plain ``def``: FastAPI runs them in its thread pool, off the loop.
"""
from __future__ import annotations

import logging
from typing import Literal
from urllib.parse import quote

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import Response

from sitelens.errors import SitelensError
from sitelens.annotations import geojson_bytes, load_annotations, to_bcfzip, to_csv
from sitelens.server.auth import Access, require_viewer

logger = logging.getLogger(__name__)

router = APIRouter(tags=["exports"])


def _attachment(name: str) -> dict[str, str]:
    """Headers of a download named ``name`` (RFC 6266): an ASCII ``filename`` for old clients
    and the name itself as UTF-8 in ``filename*``. Headers are Latin-1, so a site named
    "Łódź-hall" put raw into them was a 500, and a '"' in a name broke the quoting."""
    ascii_name = "".join(c if " " <= c <= "~" and c not in '"\\' else "_" for c in name)
    return {"Content-Disposition": f"attachment; filename=\"{ascii_name}\"; filename*=UTF-8''{quote(name, safe='')}",
            "Cache-Control": "no-store"}


@router.get("/api/sites/{site}/annotations.bcfzip", response_class=Response,
            responses={200: {"content": {"application/zip": {}}}})
def annotations_bcfzip(version: Literal["2.1", "3.0"] = Query("2.1", description="BCF version"),
                       access: Access = Depends(require_viewer)) -> Response:
    """Every annotation of the site as a BCF archive: one topic each, with its snapshot and an orthogonal viewpoint."""
    try:
        data = to_bcfzip(access.site, load_annotations(access.site), version)
    except SitelensError as e:
        raise HTTPException(status_code=422, detail=str(e)) from None
    return Response(data, media_type="application/zip",
                    headers=_attachment(f"{access.site_name}-annotations-bcf{version.replace('.', '')}.bcfzip"))


@router.get("/api/sites/{site}/annotations.geojson", response_class=Response,
            responses={200: {"content": {"application/geo+json": {}}}})
def annotations_geojson(crs: Literal["auto", "wgs84", "drawing"] = Query(
        "auto", description="wgs84: RFC 7946 lon/lat/alt (needs a facade georeference); drawing: drawing metres; "
                            "auto: wgs84 when the site is georeferenced"),
        access: Access = Depends(require_viewer)) -> Response:
    """The annotations as a GeoJSON FeatureCollection of points."""
    try:
        data = geojson_bytes(load_annotations(access.site), access.site, crs)
    except SitelensError as e:
        raise HTTPException(status_code=422, detail=str(e)) from None
    return Response(data, media_type="application/geo+json",
                    headers=_attachment(f"{access.site_name}-annotations.geojson"))


@router.get("/api/sites/{site}/annotations.csv", response_class=Response,
            responses={200: {"content": {"text/csv": {}}}})
def annotations_csv(access: Access = Depends(require_viewer)) -> Response:
    """The annotations as CSV: id, created, label, note, author, x_m, y_m, lat, lon, alt_m, frame, …"""
    data = to_csv(load_annotations(access.site), access.site.config.geo)
    return Response(data.encode("utf-8"), media_type="text/csv; charset=utf-8",
                    headers=_attachment(f"{access.site_name}-annotations.csv"))
