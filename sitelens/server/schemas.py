"""Pydantic models of the REST API (kept apart from the core dataclasses).

Drawing coordinates are metres (origin bottom-left, x right, y up); frame pixels are
(u right, v down) from the frame's top-left corner.
"""
from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, field_validator, model_validator

from sitelens.text import plain_text  # noqa: F401  (the rule of every stored text; re-exported)


DB_INT_MAX = 2**63 - 1     # SQLite's INTEGER: ids, counters and offsets beyond it are refused (422)
#: JSON numbers as such: pydantic's lax mode would take true for 1 and "2" for 2.0 (a boolean
#: flight_id linked an annotation to flight 1); an integer is still a number of metres
Num = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
#: the finest follow-up GSD asked for (0.1 mm a pixel): finer rounds the plan's distance to 0 m
MIN_GSD_CM_PER_PX = 0.01
def _finite_pair(v: tuple[float, float] | None, what: str) -> tuple[float, float] | None:
    if v is not None and not all(math.isfinite(c) for c in v):
        raise ValueError(f"{what}: coordinates must be finite numbers")
    return v


class GeoOut(BaseModel):
    lat: float
    lon: float
    alt: float
    azimuth_deg: float


class SiteOut(BaseModel):
    name: str
    px_per_m: float
    width_px: int
    height_px: int
    width_m: float
    height_m: float
    geo: GeoOut | None = None
    drawing_url: str
    live_ws: str
    stream_ws: str
    streams: int = 0


class ReferenceOut(BaseModel):
    id: str
    image_url: str
    width: int
    height: int
    H_drawing_from_ref: list[list[float]]
    residuals_cm: Any = None
    lat: float | None = None
    lon: float | None = None


class FlightOut(BaseModel):
    id: int
    name: str
    source: str
    created: datetime
    frames: int
    registered: int


class RegistrationOut(BaseModel):
    index: int
    frame: str
    ok: bool
    result: dict[str, Any]


class FlightDetail(FlightOut):
    registrations: list[RegistrationOut]


class AnnotationIn(BaseModel):
    """An annotation at a drawing point (``drawing_m``) or at a frame pixel (``flight_id`` +
    ``frame_index`` or ``frame`` + ``px``), mapped through that frame's stored homography."""

    model_config = ConfigDict(extra="forbid")
    label: str = Field(min_length=1, max_length=128)
    note: str = Field(default="", max_length=8000)
    author: str = Field(default="", max_length=128)
    drawing_m: tuple[Num, Num] | None = None
    flight_id: Int | None = Field(default=None, ge=0, le=DB_INT_MAX)
    frame_index: Int | None = Field(default=None, ge=0, le=DB_INT_MAX)
    frame: str | None = Field(default=None, max_length=512)
    px: tuple[Num, Num] | None = None

    @field_validator("label", "author", "frame")
    @classmethod
    def _one_line(cls, v, info):
        v = v if v is None else plain_text(v, info.field_name)
        if info.field_name == "label" and not v.strip():
            raise ValueError("label: must not be blank")
        return v

    @field_validator("note")
    @classmethod
    def _lines(cls, v):
        return plain_text(v, "note", lines=True)

    @field_validator("drawing_m")
    @classmethod
    def _dm(cls, v):
        return _finite_pair(v, "drawing_m")

    @field_validator("px")
    @classmethod
    def _px(cls, v):
        return _finite_pair(v, "px")

    @model_validator(mode="after")
    def _one_place(self):
        at_frame = self.px is not None
        if at_frame == (self.drawing_m is not None):
            raise ValueError("give either drawing_m, or px with flight_id and frame_index (or frame)")
        if at_frame and (self.flight_id is None or (self.frame_index is None and self.frame is None)):
            raise ValueError("an annotation at a frame pixel needs flight_id and frame_index (or frame)")
        if not at_frame:         # they were accepted and dropped: the link the user sent was lost unsaid
            given = [k for k in ("flight_id", "frame_index", "frame") if getattr(self, k) is not None]
            if given:
                raise ValueError(f"{', '.join(given)}: only with px (an annotation at a frame pixel); "
                                 "an annotation at drawing_m is placed on the drawing alone")
        return self


class AnnotationOut(BaseModel):
    id: int
    label: str
    note: str
    author: str
    x_m: float
    y_m: float
    flight_id: int | None = None
    frame: str | None = None
    frame_px: list[float] | None = None
    snapshot_url: str | None = None
    created: datetime


class FollowupIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    region_drawing_m: tuple[Num, Num, Num, Num]  # xmin, ymin, xmax, ymax
    gsd_cm_per_px: Num = Field(ge=MIN_GSD_CM_PER_PX, le=1000)
    note: str = Field(default="", max_length=8000)

    @field_validator("note")
    @classmethod
    def _lines(cls, v):
        return plain_text(v, "note", lines=True)

    @field_validator("region_drawing_m")
    @classmethod
    def _region(cls, v):
        if not all(math.isfinite(c) for c in v):
            raise ValueError("region_drawing_m: coordinates must be finite numbers")
        if not (v[2] > v[0] and v[3] > v[1]):
            raise ValueError("region_drawing_m: must be [xmin, ymin, xmax, ymax] with xmax > xmin and ymax > ymin")
        return v


class FollowupOut(BaseModel):
    id: int
    region_drawing_m: list[float]
    gsd_cm_per_px: float
    note: str
    status: Literal["open", "closed"] | str
    closed_by_frame: str | None = None
    created: datetime
    closed: datetime | None = None
    plan: dict[str, Any] | None = None
