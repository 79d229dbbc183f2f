"""The database's tables as SQLAlchemy 2 ORM classes: tenants, hashed API keys, participants' bone-ratio states,
open streams.

The schema itself is created and upgraded by the Alembic migrations in ``physiopose/service/migrations``
(:func:`physiopose.service.migrate.upgrade`); these classes mirror it (the migrations' ``env.py`` compares them).
A participant id is a name inside its tenant: the pair (``tenant_id``, ``participant_id``) is unique, so another
tenant using the same id has a different row.
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import BigInteger, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


def utcnow() -> datetime:
    """Naive UTC (stored as such on every backend)."""
    return datetime.now(UTC).replace(tzinfo=None)


def iso(dt: datetime | None) -> str | None:
    """A stored time as ISO 8601 UTC with milliseconds (``2026-12-23T10:00:00.000Z``), None as None."""
    return None if dt is None else dt.isoformat(timespec="milliseconds") + "Z"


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
    """Incremented by every write: the compare-and-set of
    :meth:`physiopose.service.db.participants.ParticipantRepository.store_learnt` (physiopose.service.sharing)."""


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
