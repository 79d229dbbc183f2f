"""Database schema (SQLAlchemy 2) and storage: tenants, hashed API keys, participants' bone-ratio states, open streams.

The schema itself is created and upgraded by the Alembic migrations in ``physiopose/service/migrations``
(:func:`physiopose.service.migrate.upgrade`); the ORM classes here mirror it. Every participant query is filtered by
tenant: a participant id is a name inside its tenant, so another tenant using the same id gets a different row.

Backends: SQLite (the embedded default, WAL mode) and PostgreSQL (``postgresql+psycopg://``, several servers). The
code is the same on both: participants are written by compare-and-set on their ``version``
(:mod:`physiopose.service.sharing`), and opening a stream locks its key's row, so that nothing depends on one
backend's locking.
"""

from __future__ import annotations

import json
import os
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import (
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Table,
    Text,
    UniqueConstraint,
    bindparam,
    create_engine,
    delete,
    event,
    func,
    insert,
    select,
    text,
    update,
)
from sqlalchemy.engine import CursorResult, Engine, Result
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, sessionmaker

if TYPE_CHECKING:  # imported where used: the migrations (run by the server's supervisor) need no NumPy or numba
    from physiopose.service.sharing import Snapshot


def utcnow() -> datetime:
    """Naive UTC (stored as such on every backend)."""
    return datetime.now(UTC).replace(tzinfo=None)


def iso(dt: datetime | None) -> str | None:
    return None if dt is None else dt.isoformat(timespec="milliseconds") + "Z"


class TenantGone(LookupError):
    """The tenant a write is for was deleted (``physiopose tenants delete``) while its session ran."""


class Base(DeclarativeBase):
    pass


class Tenant(Base):
    __tablename__ = "tenants"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(128), unique=True, nullable=False)
    created_at: Mapped[datetime] = mapped_column(DateTime, nullable=False, default=utcnow)


class ApiKey(Base):
    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    key_id: Mapped[str] = mapped_column(String(32), unique=True, nullable=False)
    """Public part of the key (``ppk_<key_id>_<secret>``), used to find the row; not secret."""
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), nullable=False, index=True)
    hash: Mapped[str] = mapped_column(String(256), nullable=False)
    """``hmac-sha256$<salt hex>$<digest hex>`` of the secret part (or a legacy ``scrypt$n$r$p$<salt>$<hash>``,
    re-hashed on the key's first successful use); see :mod:`physiopose.service.auth`."""
    label: Mapped[str | None] = mapped_column(String(256), nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, nullable=False, default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("tenant_id", "participant_id", name="uq_participant_tenant"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), nullable=False, index=True)
    participant_id: Mapped[str] = mapped_column(String(128), nullable=False)
    state: Mapped[str] = mapped_column(Text, nullable=False)
    """``BoneRatioState.to_dict()`` as JSON."""
    frames_total: Mapped[int] = mapped_column(BigInteger, nullable=False, default=0)
    """Frames refined for this participant over all sessions, as of the stored state."""
    sessions: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    created_at: Mapped[datetime] = mapped_column(DateTime, nullable=False, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime, nullable=False, default=utcnow)
    version: Mapped[int] = mapped_column(Integer, nullable=False, default=1, server_default="1")
    """Incremented by every write: the compare-and-set of :meth:`Storage.store_learnt` (physiopose.service.sharing)."""


class ActiveStream(Base):
    __tablename__ = "active_streams"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    api_key_id: Mapped[int] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), nullable=False, index=True)
    tenant_id: Mapped[int] = mapped_column(Integer, nullable=False)
    participant_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    worker_pid: Mapped[int] = mapped_column(Integer, nullable=False)
    host: Mapped[str | None] = mapped_column(String(255), nullable=True)
    """Host name of the worker (with ``worker_pid``: a row whose process is gone is stale at once)."""
    started_at: Mapped[float] = mapped_column(Float, nullable=False)
    heartbeat_at: Mapped[float] = mapped_column(Float, nullable=False, index=True)


@dataclass(frozen=True)
class Principal:
    """Who a request is: the tenant and the API key that authenticated it."""

    tenant_id: int
    tenant: str
    api_key_id: int
    key_id: str


@dataclass
class ParticipantRecord:
    participant_id: str
    state: dict[str, Any]
    frames_total: int
    sessions: int
    created_at: datetime
    updated_at: datetime
    version: int = 1

    def snapshot(self) -> Snapshot:
        """What a session that resumes this state has read (:class:`physiopose.service.sharing.Snapshot`)."""
        from physiopose.service.sharing import Snapshot

        return Snapshot(self.version, self.state, self.frames_total)


def is_postgres(db_url: str) -> bool:
    return db_url.startswith(("postgresql", "postgres"))


def make_engine(db_url: str, pool_size: int = 5, max_overflow: int = 5) -> Engine:
    """An engine for ``db_url``; SQLite files get WAL journalling and a busy timeout (several worker processes).

    Other databases (PostgreSQL: ``postgresql+psycopg://``) get a pool of ``pool_size`` connections (plus
    ``max_overflow`` at peaks) per process, checked before use (a database restart or failover costs no request).
    """
    if db_url.startswith("sqlite"):
        from sqlalchemy.engine import make_url

        url = make_url(db_url)
        if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
            _create_private(url.database)
        engine = create_engine(db_url, connect_args={"timeout": 30, "check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")  # readers never block the writer; durable across a process crash
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        return engine
    if is_postgres(db_url):
        return create_engine(
            db_url,
            pool_pre_ping=True,
            pool_size=pool_size,
            max_overflow=max_overflow,
            pool_recycle=1800,
            connect_args={"connect_timeout": 10, "application_name": "physiopose"},
        )
    return create_engine(db_url, pool_pre_ping=True, pool_size=pool_size, max_overflow=max_overflow)


def _create_private(database: str) -> None:
    """Create a new SQLite file (and its directory) readable by the owner only: it holds every tenant's data.

    SQLite gives the ``-wal`` and ``-shm`` files the database file's permissions. An existing file is left as it is.
    """
    from pathlib import Path

    path = Path(database).expanduser()
    if not path.parent.exists():
        path.parent.mkdir(parents=True, mode=0o700, exist_ok=True)
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass


HOST = socket.gethostname()[:255]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # somebody else's process: alive
        return True
    return True


def _rowcount(res: Result[Any]) -> int:
    """Rows an UPDATE or DELETE matched (Session.execute is typed to return a Result; for DML it is a CursorResult)."""
    return cast("CursorResult[Any]", res).rowcount


_PARTICIPANTS = cast("Table", Participant.__table__)
_P = _PARTICIPANTS.c
_SELECT_PARTICIPANT = select(
    _P.id, _P.participant_id, _P.state, _P.frames_total, _P.sessions, _P.created_at, _P.updated_at, _P.version
).where(_P.tenant_id == bindparam("tenant"), _P.participant_id == bindparam("participant"))
"""One participant's row by tenant and name (Core statements built once: a live stream stores its participant
every ``store_every`` frames, and building ORM statements per store cost 0.9 ms of CPU, SQLite's work 0.1)."""
_INSERT_PARTICIPANT = insert(_PARTICIPANTS)
_TENANTS = cast("Table", Tenant.__table__)
_TENANT_EXISTS = select(_TENANTS.c.id).where(_TENANTS.c.id == bindparam("tenant"))
_UPDATE_PARTICIPANT = (
    update(_PARTICIPANTS)
    .where(_P.id == bindparam("row_id"), _P.version == bindparam("old_version"))
    .values(
        state=bindparam("new_state"),
        frames_total=bindparam("new_frames"),
        sessions=bindparam("new_sessions"),
        updated_at=bindparam("now"),
        version=bindparam("new_version"),
    )
)
"""The compare-and-set write: matches no row when another writer changed the version since it was read."""


def _participant_record(row: Any) -> ParticipantRecord:
    """A participants row (Core row or ORM object) as a record."""
    return ParticipantRecord(
        row.participant_id,
        json.loads(row.state),
        int(row.frames_total),
        int(row.sessions),
        row.created_at,
        row.updated_at,
        int(row.version),
    )


class Storage:
    """All database access of the service (synchronous; the app calls it from a worker thread)."""

    def __init__(self, db_url: str, engine: Engine | None = None):
        self.db_url = db_url
        self.engine = engine or make_engine(db_url)
        self.Session = sessionmaker(self.engine, expire_on_commit=False)
        self._lock = threading.Lock()

    def close(self) -> None:
        self.engine.dispose()

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    # --- tenants and keys ------------------------------------------------------------------------------------
    def get_or_create_tenant(self, name: str) -> int:
        with self.Session.begin() as s:
            t = s.scalar(select(Tenant).where(Tenant.name == name))
            if t is None:
                t = Tenant(name=name)
                s.add(t)
                s.flush()
            return t.id

    def add_api_key(self, tenant_name: str, key_id: str, hash_text: str, label: str | None = None) -> None:
        tenant_id = self.get_or_create_tenant(tenant_name)
        with self.Session.begin() as s:
            s.add(ApiKey(key_id=key_id, tenant_id=tenant_id, hash=hash_text, label=label))

    def update_key_hash(self, key_id: str, old_hash: str, new_hash: str) -> bool:
        """Replace a key's stored hash if it is still ``old_hash`` (re-hashing a legacy key)."""
        with self.Session.begin() as s:
            res = s.execute(
                update(ApiKey).where(ApiKey.key_id == key_id, ApiKey.hash == old_hash).values(hash=new_hash)
            )
            return _rowcount(res) > 0

    def invalid_key_ids(self, api_key_ids: list[int]) -> set[int]:
        """Those of ``api_key_ids`` (``api_keys.id``) that are revoked or no longer exist."""
        if not api_key_ids:
            return set()
        with self.Session() as s:
            valid = set(s.scalars(select(ApiKey.id).where(ApiKey.id.in_(api_key_ids), ApiKey.revoked_at.is_(None))))
        return set(api_key_ids) - valid

    def list_tenants(self) -> list[dict[str, Any]]:
        with self.Session() as s:
            rows = s.execute(select(Tenant.name, Tenant.created_at).order_by(Tenant.name)).all()
            out = []
            for name, created in rows:
                tid = s.scalar(select(Tenant.id).where(Tenant.name == name))
                out.append(
                    {
                        "tenant": name,
                        "created_at": iso(created),
                        "keys": s.scalar(select(func.count()).select_from(ApiKey).where(ApiKey.tenant_id == tid)),
                        "participants": s.scalar(
                            select(func.count()).select_from(Participant).where(Participant.tenant_id == tid)
                        ),
                    }
                )
            return out

    def delete_tenant(self, name: str) -> dict[str, int] | None:
        """Delete a tenant with all its keys, participants and stream rows; counts deleted, or None if unknown.

        Explicit deletes, not only the foreign keys' ON DELETE CASCADE (SQLite enforces those only with
        ``PRAGMA foreign_keys=ON``, which another client of the file may not have set).
        """
        with self.Session.begin() as s:
            tid = s.scalar(select(Tenant.id).where(Tenant.name == name))
            if tid is None:
                return None
            key_ids = select(ApiKey.id).where(ApiKey.tenant_id == tid)
            streams = _rowcount(s.execute(delete(ActiveStream).where(ActiveStream.api_key_id.in_(key_ids))))
            participants = _rowcount(s.execute(delete(Participant).where(Participant.tenant_id == tid)))
            keys = _rowcount(s.execute(delete(ApiKey).where(ApiKey.tenant_id == tid)))
            s.execute(delete(Tenant).where(Tenant.id == tid))
            return {"keys": keys, "participants": participants, "streams": streams}

    def find_key(self, key_id: str) -> tuple[str, Principal] | None:
        """``(stored hash, principal)`` of an unrevoked key, or None."""
        with self.Session() as s:
            row = s.execute(
                select(ApiKey, Tenant)
                .join(Tenant, Tenant.id == ApiKey.tenant_id)
                .where(ApiKey.key_id == key_id, ApiKey.revoked_at.is_(None))
            ).first()
            if row is None:
                return None
            key, tenant = row
            return key.hash, Principal(tenant.id, tenant.name, key.id, key.key_id)

    def list_keys(self, tenant_name: str | None = None) -> list[dict[str, Any]]:
        with self.Session() as s:
            q = select(ApiKey, Tenant).join(Tenant, Tenant.id == ApiKey.tenant_id).order_by(ApiKey.id)
            if tenant_name is not None:
                q = q.where(Tenant.name == tenant_name)
            return [
                {
                    "key_id": k.key_id,
                    "tenant": t.name,
                    "label": k.label,
                    "created_at": iso(k.created_at),
                    "revoked_at": iso(k.revoked_at),
                }
                for k, t in s.execute(q).all()
            ]

    def revoke_key(self, key_id: str) -> bool:
        with self.Session.begin() as s:
            res = s.execute(
                update(ApiKey).where(ApiKey.key_id == key_id, ApiKey.revoked_at.is_(None)).values(revoked_at=utcnow())
            )
            return _rowcount(res) > 0

    # --- participants ----------------------------------------------------------------------------------------
    def get_participant(self, tenant_id: int, participant_id: str) -> ParticipantRecord | None:
        with self.Session() as s:
            p = s.scalar(
                select(Participant).where(
                    Participant.tenant_id == tenant_id, Participant.participant_id == participant_id
                )
            )
            return None if p is None else _participant_record(p)

    def list_participants(self, tenant_id: int) -> list[str]:
        with self.Session() as s:
            return list(
                s.scalars(
                    select(Participant.participant_id)
                    .where(Participant.tenant_id == tenant_id)
                    .order_by(Participant.participant_id)
                )
            )

    def put_participant(
        self,
        tenant_id: int,
        participant_id: str,
        state: dict[str, Any],
        frames_total: int | None = None,
        new_session: bool = False,
    ) -> tuple[ParticipantRecord, bool]:
        """Set a participant's state, inserting it or replacing the stored one (``PUT /v1/participants``).

        ``frames_total`` None keeps the stored count. Returns ``(record, created)``.
        """

        def replace(row: ParticipantRecord | None) -> tuple[dict[str, Any], int]:
            return state, frames_total if frames_total is not None else (row.frames_total if row else 0)

        record, created = self._compare_and_set(tenant_id, participant_id, replace, new_session)
        return record, created

    def store_learnt(
        self,
        tenant_id: int,
        participant_id: str,
        state: dict[str, Any],
        frames_total: int,
        since: Snapshot | None,
        new_session: bool = False,
    ) -> Snapshot:
        """Store what a session has learnt (a stream's periodic store, a refine job's result).

        ``since``: what this session last wrote or, resuming, read (None: it starts afresh and replaces the row).
        If the row changed since, the session's learning since ``since`` is added to it instead of replacing it
        (:mod:`physiopose.service.sharing`). Returns the session's next ``since``.
        """
        from physiopose.service.sharing import Snapshot, merge_learnt

        merged = False

        def learn(row: ParticipantRecord | None) -> tuple[dict[str, Any], int]:
            nonlocal merged
            merged = row is not None and since is not None and row.version != since.version
            if not merged:
                return state, frames_total
            assert row is not None and since is not None
            return merge_learnt(row.state, state, since.state), row.frames_total + frames_total - since.frames_total

        record, _created = self._compare_and_set(tenant_id, participant_id, learn, new_session)
        return Snapshot(None if merged else record.version, state, frames_total)

    def _compare_and_set(
        self,
        tenant_id: int,
        participant_id: str,
        compute: Callable[[ParticipantRecord | None], tuple[dict[str, Any], int]],
        new_session: bool,
    ) -> tuple[ParticipantRecord, bool]:
        """Write ``compute(current row)`` if the row is still the one read (its version), else read and compute
        again: atomic on every backend, so concurrent writers from any process lose no update."""
        for attempt in range(200):
            now = utcnow()
            try:
                with self.engine.begin() as conn:
                    found = conn.execute(
                        _SELECT_PARTICIPANT, {"tenant": tenant_id, "participant": participant_id}
                    ).first()
                    row = None if found is None else _participant_record(found)
                    state, frames = compute(row)
                    payload = json.dumps(state, allow_nan=False)
                    sessions = (row.sessions if row else 0) + (1 if new_session else 0)
                    if found is None or row is None:
                        conn.execute(
                            _INSERT_PARTICIPANT,
                            {
                                "tenant_id": tenant_id,
                                "participant_id": participant_id,
                                "state": payload,
                                "frames_total": frames,
                                "sessions": sessions,
                                "created_at": now,
                                "updated_at": now,
                                "version": 1,
                            },
                        )
                        return ParticipantRecord(participant_id, state, frames, sessions, now, now, 1), True
                    res = conn.execute(
                        _UPDATE_PARTICIPANT,
                        {
                            "row_id": found.id,
                            "old_version": row.version,
                            "new_state": payload,
                            "new_frames": frames,
                            "new_sessions": sessions,
                            "now": now,
                            "new_version": row.version + 1,
                        },
                    )
                    if res.rowcount == 1:
                        rec = ParticipantRecord(
                            participant_id, state, frames, sessions, row.created_at, now, row.version + 1
                        )
                        return rec, False
            except IntegrityError:  # a concurrent insert of the same participant: read it and write again ...
                # ... unless the tenant is gone (deleted while its streams ran): no retry can succeed, and 200 of
                # them held this worker's store thread for seconds (other tenants' stores waited)
                with self.engine.connect() as conn:
                    if conn.execute(_TENANT_EXISTS, {"tenant": tenant_id}).first() is None:
                        raise TenantGone(f"tenant {tenant_id} no longer exists") from None
            except OperationalError as exc:  # SQLite: another process holds the write lock past the busy timeout
                if not self.db_url.startswith("sqlite") or "locked" not in str(exc):
                    raise
            time.sleep(random.uniform(0, 0.002 * min(attempt + 1, 20)))  # another writer won: back off, retry
        raise RuntimeError(f"could not store participant {participant_id!r}: too many concurrent writers")

    def delete_participant(self, tenant_id: int, participant_id: str) -> bool:
        with self.Session.begin() as s:
            res = s.execute(
                delete(Participant).where(
                    Participant.tenant_id == tenant_id, Participant.participant_id == participant_id
                )
            )
            return _rowcount(res) > 0

    # --- open streams (the per-key limit across worker processes) ---------------------------------------------
    def open_stream(
        self,
        stream_id: str,
        principal: Principal,
        participant_id: str | None,
        worker_pid: int,
        limit: int,
        stale_s: float,
    ) -> int | None:
        """Register an open stream; returns the key's number of open streams, or None if that exceeds ``limit``.

        The key's row is locked first (``SELECT ... FOR UPDATE`` on PostgreSQL; SQLite has one writer at a time), so
        that streams of one key opening at once on several servers are counted one after the other.
        """
        now = time.time()
        with self.Session.begin() as s:
            s.execute(select(ApiKey.id).where(ApiKey.id == principal.api_key_id).with_for_update())
            s.execute(
                delete(ActiveStream).where(
                    ActiveStream.api_key_id == principal.api_key_id, ActiveStream.heartbeat_at < now - stale_s
                )
            )
            s.add(
                ActiveStream(
                    id=stream_id,
                    api_key_id=principal.api_key_id,
                    tenant_id=principal.tenant_id,
                    participant_id=participant_id,
                    worker_pid=worker_pid,
                    host=HOST,
                    started_at=now,
                    heartbeat_at=now,
                )
            )
            s.flush()
            n = s.execute(
                select(func.count()).select_from(ActiveStream).where(ActiveStream.api_key_id == principal.api_key_id)
            ).scalar_one()
            if n > limit and self._purge_dead(s, principal.api_key_id):
                n = s.execute(
                    select(func.count())
                    .select_from(ActiveStream)
                    .where(ActiveStream.api_key_id == principal.api_key_id)
                ).scalar_one()
            if n > limit:
                s.execute(delete(ActiveStream).where(ActiveStream.id == stream_id))
                return None
            return int(n)

    @staticmethod
    def _purge_dead(s: Any, api_key_id: int | None = None) -> int:
        """Delete stream rows of this host whose worker process no longer exists (a crash); returns how many."""
        q = select(ActiveStream.worker_pid).where(ActiveStream.host == HOST).distinct()
        if api_key_id is not None:
            q = q.where(ActiveStream.api_key_id == api_key_id)
        dead = [pid for pid in s.scalars(q) if not _pid_alive(pid)]
        if not dead:
            return 0
        return _rowcount(
            s.execute(delete(ActiveStream).where(ActiveStream.host == HOST, ActiveStream.worker_pid.in_(dead)))
        )

    def purge_dead_streams(self) -> int:
        """Forget the open streams of this host's dead worker processes (called when a worker starts)."""
        with self.Session.begin() as s:
            return self._purge_dead(s)

    def close_stream(self, stream_id: str) -> None:
        with self.Session.begin() as s:
            s.execute(delete(ActiveStream).where(ActiveStream.id == stream_id))

    def heartbeat_streams(self, stream_ids: list[str]) -> None:
        if not stream_ids:
            return
        with self.Session.begin() as s:
            s.execute(update(ActiveStream).where(ActiveStream.id.in_(stream_ids)).values(heartbeat_at=time.time()))
