"""The service's database: tables, backends and one repository per resource, behind :class:`Storage`.

* :mod:`.tables` — the ORM classes (tenants, hashed API keys, participants' bone-ratio states, open streams); the
  schema itself is created and upgraded by the Alembic migrations in ``physiopose/service/migrations``
  (:func:`physiopose.service.migrate.upgrade`), which these classes mirror;
* :mod:`.backend` — the engine for a URL: SQLite (the embedded default, WAL mode) or PostgreSQL
  (``postgresql+psycopg://``, several servers);
* :mod:`.tenants` — tenants and their API keys (:class:`Principal`);
* :mod:`.participants` — the learnt bone-ratio states, every query filtered by tenant (a participant id is a name
  inside its tenant, so another tenant using the same id gets a different row);
* :mod:`.open_streams` — the open streams that the per-key stream limit counts across worker processes.

The code is the same on both backends: participants are written by compare-and-set on their ``version``
(:mod:`physiopose.service.sharing`), and opening a stream locks its key's row, so that nothing depends on one
backend's locking.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sqlalchemy import text
from sqlalchemy.engine import Engine

from physiopose.service.db.backend import is_postgres, make_engine
from physiopose.service.db.open_streams import OpenStreamRepository
from physiopose.service.db.participants import ParticipantRecord, ParticipantRepository, TenantGone
from physiopose.service.db.tables import ActiveStream, ApiKey, Base, Participant, Tenant, iso, utcnow
from physiopose.service.db.tenants import Principal, TenantRepository

if TYPE_CHECKING:
    from physiopose.service.sharing import Snapshot

__all__ = [
    "ActiveStream",
    "ApiKey",
    "Base",
    "OpenStreamRepository",
    "Participant",
    "ParticipantRecord",
    "ParticipantRepository",
    "Principal",
    "Storage",
    "Tenant",
    "TenantGone",
    "TenantRepository",
    "is_postgres",
    "iso",
    "make_engine",
    "utcnow",
]


class Storage:
    """All database access of the service: one engine and its repositories (synchronous; the app calls it from a
    worker thread).

    :attr:`tenants`, :attr:`participants` and :attr:`streams` are the repositories, which the routers, the
    authenticator and the CLI use. The methods below are the same operations under the names of physiopose 0.2's
    ``Storage`` (each one line), for the callers that still use them: the stream sessions
    (:mod:`physiopose.service.streams`), the heartbeat, the tests and the benchmarks.
    """

    def __init__(self, db_url: str, engine: Engine | None = None):
        self.db_url = db_url
        self.engine = engine or make_engine(db_url)
        self.tenants = TenantRepository(self.engine)
        self.participants = ParticipantRepository(self.engine)
        self.streams = OpenStreamRepository(self.engine)

    def close(self) -> None:
        self.engine.dispose()

    def ping(self) -> None:
        """A round trip to the database (``GET /healthz``)."""
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    # --- tenants and keys: TenantRepository ------------------------------------------------------------------
    def get_or_create_tenant(self, name: str) -> int:
        return self.tenants.get_or_create(name)

    def add_api_key(self, tenant_name: str, key_id: str, hash_text: str, label: str | None = None) -> None:
        self.tenants.add_key(tenant_name, key_id, hash_text, label)

    def update_key_hash(self, key_id: str, old_hash: str, new_hash: str) -> bool:
        return self.tenants.update_key_hash(key_id, old_hash, new_hash)

    def invalid_key_ids(self, api_key_ids: list[int]) -> set[int]:
        return self.tenants.invalid_key_ids(api_key_ids)

    def list_tenants(self) -> list[dict[str, Any]]:
        return self.tenants.list_all()

    def delete_tenant(self, name: str) -> dict[str, int] | None:
        return self.tenants.delete(name)

    def find_key(self, key_id: str) -> tuple[str, Principal] | None:
        return self.tenants.find_key(key_id)

    def list_keys(self, tenant_name: str | None = None) -> list[dict[str, Any]]:
        return self.tenants.list_keys(tenant_name)

    def revoke_key(self, key_id: str) -> bool:
        return self.tenants.revoke_key(key_id)

    # --- participants: ParticipantRepository -----------------------------------------------------------------
    def get_participant(self, tenant_id: int, participant_id: str) -> ParticipantRecord | None:
        return self.participants.get(tenant_id, participant_id)

    def list_participants(self, tenant_id: int) -> list[str]:
        return self.participants.list_ids(tenant_id)

    def put_participant(
        self,
        tenant_id: int,
        participant_id: str,
        state: dict[str, Any],
        frames_total: int | None = None,
        new_session: bool = False,
    ) -> tuple[ParticipantRecord, bool]:
        return self.participants.put(tenant_id, participant_id, state, frames_total, new_session)

    def store_learnt(
        self,
        tenant_id: int,
        participant_id: str,
        state: dict[str, Any],
        frames_total: int,
        since: Snapshot | None,
        new_session: bool = False,
    ) -> Snapshot:
        return self.participants.store_learnt(tenant_id, participant_id, state, frames_total, since, new_session)

    def delete_participant(self, tenant_id: int, participant_id: str) -> bool:
        return self.participants.delete(tenant_id, participant_id)

    # --- open streams: OpenStreamRepository ------------------------------------------------------------------
    def open_stream(
        self,
        stream_id: str,
        principal: Principal,
        participant_id: str | None,
        worker_pid: int,
        limit: int,
        stale_s: float,
    ) -> int | None:
        return self.streams.open(stream_id, principal, participant_id, worker_pid, limit, stale_s)

    def close_stream(self, stream_id: str) -> None:
        self.streams.close(stream_id)

    def heartbeat_streams(self, stream_ids: list[str]) -> None:
        self.streams.heartbeat(stream_ids)

    def purge_dead_streams(self) -> int:
        return self.streams.purge_dead()
