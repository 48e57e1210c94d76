"""The service database (SQLAlchemy 2): datasets, models, jobs, fit sessions and their frames.

Embedded default: SQLite in the data directory (WAL journal, so readers never wait for the job
threads' writes); the same tables run on Postgres through `SHELLPGA_DATABASE_URL`. What lives
where: arrays (meshes, models) are files in the store (`store.py`), named by id or digest; the
database holds everything else, including every fitted frame, so a restart loses nothing.

Tables:
  datasets      id, name, n, vertices, faces, files (JSON), source, bytes, sha256, created
  models        id (content digest), name, n, vertices, coarse_vertices, K, J, source,
                dataset_id, job_id, bytes, info (JSON: the metadata GET /v1/models/{id} returns),
                created
  jobs          id, kind, state, stage, progress, params (JSON), dataset_id, model_id, result
                (JSON), error, cancel_requested, attempts, source, created, started, finished,
                updated
  fit_sessions  id, model_id, layout (JSON), gamma, level, options (JSON), state, frames (count),
                created, updated   -- for the fits router
  fit_frames    (session_id, frame_index), alpha (JSON), rho, rigid (JSON 4x4), marker_rms,
                fit_rms, fit_residual, rounds, seconds, flags (JSON codes), message, created
                -- one row per fitted frame
  meta          key, value: schema_version
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    create_engine,
    event,
    select,
    text,
)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.types import TypeDecorator

SCHEMA_VERSION = 1


def utcnow() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite stores them naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(_dt.UTC)
        return value

    def process_result_value(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=_dt.UTC)
        return value


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, _dt.datetime: UTCDateTime}


class DatasetRow(Base):
    __tablename__ = "datasets"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    n: Mapped[int] = mapped_column(Integer)
    vertices: Mapped[int] = mapped_column(Integer)
    faces: Mapped[int] = mapped_column(Integer)
    files: Mapped[list[Any]] = mapped_column(JSON)
    source: Mapped[str] = mapped_column(String(16), default="upload")
    bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    created: Mapped[_dt.datetime] = mapped_column(default=utcnow)


class ModelRow(Base):
    __tablename__ = "models"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(256), index=True)
    n: Mapped[int] = mapped_column(Integer)
    vertices: Mapped[int] = mapped_column(Integer)
    coarse_vertices: Mapped[int] = mapped_column(Integer)
    K: Mapped[int] = mapped_column(Integer)
    J: Mapped[int] = mapped_column(Integer)
    source: Mapped[str] = mapped_column(String(16))
    dataset_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    bytes: Mapped[int] = mapped_column(BigInteger)
    info: Mapped[dict[str, Any]] = mapped_column(JSON)
    created: Mapped[_dt.datetime] = mapped_column(default=utcnow)


class JobRow(Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))
    state: Mapped[str] = mapped_column(String(16), index=True)
    stage: Mapped[str] = mapped_column(String(128), default="queued")
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    dataset_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    model_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    source: Mapped[str] = mapped_column(String(16), default="api")
    created: Mapped[_dt.datetime] = mapped_column(default=utcnow)
    started: Mapped[_dt.datetime | None] = mapped_column(nullable=True)
    finished: Mapped[_dt.datetime | None] = mapped_column(nullable=True)
    updated: Mapped[_dt.datetime] = mapped_column(default=utcnow)


class FitSessionRow(Base):
    """A marker-fitting session (the fits router): model, marker layout, gamma, level."""

    __tablename__ = "fit_sessions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    model_id: Mapped[str] = mapped_column(String(64), index=True)
    layout: Mapped[dict[str, Any]] = mapped_column(JSON)
    gamma: Mapped[float] = mapped_column(Float)
    level: Mapped[str] = mapped_column(String(16), default="coarse")
    options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(16), default="open")
    frames: Mapped[int] = mapped_column(Integer, default=0)
    created: Mapped[_dt.datetime] = mapped_column(default=utcnow)
    updated: Mapped[_dt.datetime] = mapped_column(default=utcnow)


class FitFrameRow(Base):
    """One fitted frame of a session: the compressed frame (alpha, rho, rigid) and its errors."""

    __tablename__ = "fit_frames"

    session_id: Mapped[str] = mapped_column(
        String(32), ForeignKey("fit_sessions.id", ondelete="CASCADE"), primary_key=True
    )
    frame_index: Mapped[int] = mapped_column(Integer, primary_key=True)
    alpha: Mapped[list[Any]] = mapped_column(JSON)  # 2J floats (JSON keeps float64 exactly)
    rho: Mapped[float] = mapped_column(Float)
    rigid: Mapped[list[Any]] = mapped_column(JSON)  # 4x4, model frame -> marker frame
    marker_rms: Mapped[float] = mapped_column(Float)
    fit_rms: Mapped[float | None] = mapped_column(Float, nullable=True)
    fit_residual: Mapped[float | None] = mapped_column(Float, nullable=True)
    rounds: Mapped[int | None] = mapped_column(Integer, nullable=True)
    seconds: Mapped[float] = mapped_column(Float)
    # fallback / degenerate codes (core.sequence.FALLBACK_FLAGS, DEGENERATE_FLAGS) and their words
    flags: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    message: Mapped[str | None] = mapped_column(Text, nullable=True)
    # the frame's markers as received: L rows [x, y, z], null for a missing one (NULL: a frame
    # stored before the column existed)
    markers: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    # the first answer was provisional and its exact fit has replaced it (NULL: no)
    refined: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    created: Mapped[_dt.datetime] = mapped_column(default=utcnow)


#: Columns added to existing tables since schema version 1 (`Database.create_all` adds them).
ADDED_COLUMNS = {
    "fit_frames": {"flags": "JSON", "message": "TEXT", "markers": "JSON", "refined": "BOOLEAN"}
}


class MetaRow(Base):
    __tablename__ = "meta"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


def _sqlite_pragmas(dbapi_connection, connection_record):
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")  # durable across process crashes in WAL mode
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.close()


def is_database_busy(exc: BaseException) -> bool:
    """Whether `exc` is SQLite's "database is locked" (or "busy"): another writer held the lock
    past the busy timeout."""
    if not isinstance(exc, OperationalError):
        return False
    message = str(getattr(exc, "orig", exc)).lower()
    return "database is locked" in message or "database is busy" in message


class Database:
    """The engine and a session factory; `session()` is a context manager. busy_seconds: how long
    a write waits for another writer's lock (SQLite) before it fails (`is_database_busy`)."""

    def __init__(self, url: str, busy_seconds: float = 10.0):
        self.url, self.busy_seconds = url, float(busy_seconds)
        kwargs: dict[str, Any] = {"future": True}
        if url.startswith("sqlite"):
            # sqlite3's timeout is SQLite's busy timeout: a locked write is retried until then
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": self.busy_seconds}
        else:
            kwargs["pool_pre_ping"] = True
        self.engine: Engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    def create_all(self) -> None:
        Base.metadata.create_all(self.engine)
        self._add_columns()
        with self.session() as s:
            row = s.get(MetaRow, "schema_version")
            if row is None:
                s.add(MetaRow(key="schema_version", value=str(SCHEMA_VERSION)))
                s.commit()
            elif int(row.value) > SCHEMA_VERSION:
                raise RuntimeError(
                    f"the database {self.url} has schema version {row.value}; this release "
                    f"knows version {SCHEMA_VERSION} (upgrade shellpga)"
                )

    def _add_columns(self) -> None:
        """A database made by an earlier release gets the columns added since (nullable)."""
        from sqlalchemy import inspect

        names = inspect(self.engine)
        with self.engine.begin() as c:
            for table, columns in ADDED_COLUMNS.items():
                have = {col["name"] for col in names.get_columns(table)}
                for column, kind in columns.items():
                    if column not in have:
                        c.execute(text(f"ALTER TABLE {table} ADD COLUMN {column} {kind}"))

    @contextmanager
    def session(self) -> Iterator[Session]:
        s = self._sessions()
        try:
            yield s
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    def ping(self) -> bool:
        try:
            with self.engine.connect() as c:
                c.execute(text("SELECT 1"))
            return True
        except Exception:
            return False

    def dispose(self) -> None:
        self.engine.dispose()


__all__ = [
    "Base",
    "Database",
    "DatasetRow",
    "FitFrameRow",
    "FitSessionRow",
    "JobRow",
    "MetaRow",
    "ModelRow",
    "is_database_busy",
    "select",
    "utcnow",
]
