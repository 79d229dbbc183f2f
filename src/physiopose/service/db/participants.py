"""Participants: a tenant's learnt bone-ratio states, written by compare-and-set on their ``version``.

Every query is filtered by tenant. Concurrent writers of one participant (streams and refine jobs on any worker of
any server) lose no update: a write matches only the version it read, and a session whose participant changed since
it read it adds what it learnt to the stored state instead of replacing it (:mod:`physiopose.service.sharing`).
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import Table, bindparam, delete, insert, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import sessionmaker

from physiopose.service.db.backend import is_sqlite, rowcount
from physiopose.service.db.tables import Participant, Tenant, utcnow

if TYPE_CHECKING:  # imported where used: the migrations (run by the server's supervisor) need no NumPy or numba
    from physiopose.service.sharing import Snapshot


class TenantGone(LookupError):
    """The tenant a write is for was deleted (``physiopose tenants delete``) while its session ran."""


@dataclass
class ParticipantRecord:
    """A participant's stored row."""

    participant_id: str
    state: dict[str, Any]
    """``BoneRatioState.to_dict()``."""
    frames_total: int
    sessions: int
    created_at: datetime
    updated_at: datetime
    version: int = 1

    def snapshot(self) -> Snapshot:
        """What a session that resumes this state has read (:class:`physiopose.service.sharing.Snapshot`)."""
        from physiopose.service.sharing import Snapshot

        return Snapshot(self.version, self.state, self.frames_total)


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


def _record(row: Any) -> ParticipantRecord:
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


class ParticipantRepository:
    """The ``participants`` table (synchronous: the app calls it from a worker thread)."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.Session = sessionmaker(engine, expire_on_commit=False)

    def get(self, tenant_id: int, participant_id: str) -> ParticipantRecord | None:
        with self.Session() as s:
            p = s.scalar(
                select(Participant).where(
                    Participant.tenant_id == tenant_id, Participant.participant_id == participant_id
                )
            )
            return None if p is None else _record(p)

    def list_ids(self, tenant_id: int) -> list[str]:
        """The tenant's participant ids, sorted."""
        with self.Session() as s:
            return list(
                s.scalars(
                    select(Participant.participant_id)
                    .where(Participant.tenant_id == tenant_id)
                    .order_by(Participant.participant_id)
                )
            )

    def put(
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

        return self._compare_and_set(tenant_id, participant_id, replace, new_session)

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

    def delete(self, tenant_id: int, participant_id: str) -> bool:
        """Forget the participant (True), or False if the tenant has no such participant."""
        with self.Session.begin() as s:
            res = s.execute(
                delete(Participant).where(
                    Participant.tenant_id == tenant_id, Participant.participant_id == participant_id
                )
            )
            return rowcount(res) > 0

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
                    row = None if found is None else _record(found)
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
                if not is_sqlite(self.engine) or "locked" not in str(exc):
                    raise
            time.sleep(random.uniform(0, 0.002 * min(attempt + 1, 20)))  # another writer won: back off, retry
        raise RuntimeError(f"could not store participant {participant_id!r}: too many concurrent writers")
