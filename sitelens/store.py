"""The site store: SQLAlchemy tables over SQLite (any SQLAlchemy URL later).

Everything a site knows besides its files: registered references, the marker map,
flights with their per-frame registrations, annotations, access tokens and follow-up
requests. Writes go through :meth:`Store.session` so that each command commits whole or
not at all.
"""
from __future__ import annotations

import json
from contextlib import contextmanager
from datetime import datetime, timezone
from typing import Any, Iterator

from sqlalchemy import (JSON, DateTime, Float, ForeignKey, Integer, String, Text, TypeDecorator, UniqueConstraint,
                        create_engine, event)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker


def _now() -> datetime:
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator):
    """A UTC instant that comes back with its offset. SQLite keeps no time zone: a
    ``DateTime(timezone=True)`` read back was naive, so an annotation's ``created`` lost its
    ``Z`` between the answer to its POST and the list (and a browser took it for local time).
    Naive values given are taken as UTC."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)


class Base(DeclarativeBase):
    pass


class ReferenceRow(Base):
    """A reference photo registered to the drawing once: ``H_drawing_from_ref`` (3×3, ref px → drawing m)."""

    __tablename__ = "references"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    image: Mapped[str] = mapped_column(String(512))          # path relative to the site folder
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    H_drawing_from_ref: Mapped[Any] = mapped_column(JSON)
    pairs: Mapped[Any] = mapped_column(JSON)                  # [{"px": [u, v], "drawing_m": [x, y]}]
    residuals_cm: Mapped[Any] = mapped_column(JSON)
    lat: Mapped[float | None] = mapped_column(Float, nullable=True)
    lon: Mapped[float | None] = mapped_column(Float, nullable=True)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), default=_now)


class MarkerRow(Base):
    """One ArUco marker of the site's map: its four corners in drawing metres (TL, TR, BR, BL)."""

    __tablename__ = "markers"
    __table_args__ = (UniqueConstraint("dictionary", "marker_id"),)
    pk: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    dictionary: Mapped[str] = mapped_column(String(32))
    marker_id: Mapped[int] = mapped_column(Integer)
    corners_drawing_m: Mapped[Any] = mapped_column(JSON)


class FlightRow(Base):
    __tablename__ = "flights"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(256))
    source: Mapped[str] = mapped_column(String(32), default="register")   # register | stream
    created: Mapped[datetime] = mapped_column(UTCDateTime(), default=_now)


class RegistrationRow(Base):
    """One frame's registration as JSON (the fields of ``sitelens register``)."""

    __tablename__ = "registrations"
    pk: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    flight_id: Mapped[int] = mapped_column(ForeignKey("flights.id"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    frame: Mapped[str] = mapped_column(String(512))
    ok: Mapped[bool] = mapped_column(Integer)
    result: Mapped[Any] = mapped_column(JSON)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), default=_now)


class AnnotationRow(Base):
    """An annotation at a drawing point (metres), optionally with the frame pixel it came from."""

    __tablename__ = "annotations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    flight_id: Mapped[int | None] = mapped_column(ForeignKey("flights.id"), nullable=True)
    frame: Mapped[str | None] = mapped_column(String(512), nullable=True)
    frame_px: Mapped[Any] = mapped_column(JSON, nullable=True)
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)
    label: Mapped[str] = mapped_column(String(128))
    note: Mapped[str] = mapped_column(Text, default="")
    author: Mapped[str] = mapped_column(String(128), default="")
    snapshot: Mapped[str | None] = mapped_column(String(512), nullable=True)  # relative path of a frame crop
    created: Mapped[datetime] = mapped_column(UTCDateTime(), default=_now)


class TokenRow(Base):
    """A per-site access token (stored as its SHA-256) with a role: operator or viewer."""

    __tablename__ = "tokens"
    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    role: Mapped[str] = mapped_column(String(16))
    label: Mapped[str] = mapped_column(String(128), default="")
    created: Mapped[datetime] = mapped_column(UTCDateTime(), default=_now)


class FollowupRow(Base):
    """A request to re-image a drawing region closer (region in drawing metres, asked GSD in cm/px)."""

    __tablename__ = "followups"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    region_drawing_m: Mapped[Any] = mapped_column(JSON)      # [xmin, ymin, xmax, ymax]
    gsd_cm_per_px: Mapped[float] = mapped_column(Float)
    note: Mapped[str] = mapped_column(Text, default="")
    plan: Mapped[Any] = mapped_column(JSON, nullable=True)    # where the drone would look at it (followups.plan_followup)
    status: Mapped[str] = mapped_column(String(16), default="open")   # open | closed
    closed_by_frame: Mapped[str | None] = mapped_column(String(512), nullable=True)
    created: Mapped[datetime] = mapped_column(UTCDateTime(), default=_now)
    closed: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)


class Store:
    """A site's database. ``Store("sqlite:///path/store.sqlite")``."""

    def __init__(self, url: str) -> None:
        self.url = url
        kw: dict[str, Any] = {"json_serializer": lambda o: json.dumps(o, allow_nan=False)}
        if url.startswith("sqlite"):
            kw["connect_args"] = {"check_same_thread": False, "timeout": 30}
        self.engine = create_engine(url, **kw)
        if url.startswith("sqlite"):
            @event.listens_for(self.engine, "connect")
            def _pragmas(dbapi_conn, _rec) -> None:  # durable commits, concurrent readers
                cur = dbapi_conn.cursor()
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=FULL")
                cur.execute("PRAGMA foreign_keys=ON")
                cur.close()
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    def create_all(self) -> None:
        Base.metadata.create_all(self.engine)

    def open_checked(self, what: str) -> None:
        """Create the tables it lacks (a store of an older version gains the new ones), then
        check the ones it has: SiteError naming ``what`` when the file is not a database, or a
        table lacks a column this version reads (a store another sitelens version wrote)."""
        from sqlalchemy import inspect
        from sqlalchemy.exc import DBAPIError

        from sitelens.errors import SiteError

        try:
            Base.metadata.create_all(self.engine)
            insp = inspect(self.engine)
            for t in Base.metadata.sorted_tables:
                have = {c["name"] for c in insp.get_columns(t.name)}
                missing = [c.name for c in t.columns if c.name not in have]
                if missing:
                    raise SiteError(f"{what}: its table {t.name} lacks column(s) {', '.join(missing)}: a store "
                                    "another sitelens version wrote")
        except DBAPIError as e:
            raise SiteError(f"{what}: not a store sitelens can read ({e.orig})") from None

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A transaction: committed when the block ends, rolled back on any exception."""
        with self._sessions() as s:
            try:
                yield s
                s.commit()
            except BaseException:
                s.rollback()
                raise

    def dispose(self) -> None:
        self.engine.dispose()
