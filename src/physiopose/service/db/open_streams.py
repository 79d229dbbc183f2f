"""Open streams: one row per live ``/v1/stream`` session, so that the per-key stream limit holds across worker
processes and servers.

A worker marks its streams alive (:meth:`OpenStreamRepository.heartbeat`); a row whose heartbeat is older than
``stale_s``, or whose worker process on this host is gone, no longer counts.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from physiopose.service.db.backend import rowcount
from physiopose.service.db.tables import ActiveStream, ApiKey
from physiopose.service.db.tenants import Principal

HOST = socket.gethostname()[:255]
"""This host's name, stored with each of its streams' rows (with the worker's pid: a crashed worker's rows)."""


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this host exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # somebody else's process: alive
        return True
    return True


class OpenStreamRepository:
    """The ``active_streams`` table (synchronous: the app calls it from a worker thread)."""

    def __init__(self, engine: Engine):
        self.Session = sessionmaker(engine, expire_on_commit=False)

    def open(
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
            n = self._count(s, principal.api_key_id)
            if n > limit and self._purge_dead(s, principal.api_key_id):
                n = self._count(s, principal.api_key_id)
            if n > limit:
                s.execute(delete(ActiveStream).where(ActiveStream.id == stream_id))
                return None
            return n

    def close(self, stream_id: str) -> None:
        with self.Session.begin() as s:
            s.execute(delete(ActiveStream).where(ActiveStream.id == stream_id))

    def heartbeat(self, stream_ids: list[str]) -> None:
        """Mark the streams alive now."""
        if not stream_ids:
            return
        with self.Session.begin() as s:
            s.execute(update(ActiveStream).where(ActiveStream.id.in_(stream_ids)).values(heartbeat_at=time.time()))

    def purge_dead(self) -> int:
        """Forget the open streams of this host's dead worker processes (called when a worker starts)."""
        with self.Session.begin() as s:
            return self._purge_dead(s)

    @staticmethod
    def _count(s: Session, api_key_id: int) -> int:
        q = select(func.count()).select_from(ActiveStream).where(ActiveStream.api_key_id == api_key_id)
        return int(s.execute(q).scalar_one())

    @staticmethod
    def _purge_dead(s: Any, api_key_id: int | None = None) -> int:
        """Delete stream rows of this host whose worker process no longer exists (a crash); returns how many."""
        q = select(ActiveStream.worker_pid).where(ActiveStream.host == HOST).distinct()
        if api_key_id is not None:
            q = q.where(ActiveStream.api_key_id == api_key_id)
        dead = [pid for pid in s.scalars(q) if not pid_alive(pid)]
        if not dead:
            return 0
        return rowcount(
            s.execute(delete(ActiveStream).where(ActiveStream.host == HOST, ActiveStream.worker_pid.in_(dead)))
        )
