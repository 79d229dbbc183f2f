"""The database backends: an SQLAlchemy engine for a URL, configured for SQLite or PostgreSQL.

SQLite (the embedded default) runs in WAL mode with a busy timeout, so that several worker processes share one
file; PostgreSQL (``postgresql+psycopg://``, several servers) gets a checked connection pool. The repositories
(:mod:`physiopose.service.db`) run the same statements on both.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, cast

from sqlalchemy import create_engine, event
from sqlalchemy.engine import CursorResult, Engine, Result, make_url


def is_postgres(db_url: str) -> bool:
    return db_url.startswith(("postgresql", "postgres"))


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def make_engine(db_url: str, pool_size: int = 5, max_overflow: int = 5) -> Engine:
    """An engine for ``db_url``; SQLite files get WAL journalling and a busy timeout (several worker processes).

    Other databases (PostgreSQL: ``postgresql+psycopg://``) get a pool of ``pool_size`` connections (plus
    ``max_overflow`` at peaks) per process, checked before use (a database restart or failover costs no request).
    """
    if db_url.startswith("sqlite"):
        url = make_url(db_url)
        if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
            create_private_file(url.database)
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


def create_private_file(database: str) -> None:
    """Create a new SQLite file (and its directory) readable by the owner only: it holds every tenant's data.

    SQLite gives the ``-wal`` and ``-shm`` files the database file's permissions. An existing file is left as it is.
    """
    path = Path(database).expanduser()
    if not path.parent.exists():
        path.parent.mkdir(parents=True, mode=0o700, exist_ok=True)
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass


def rowcount(res: Result[Any]) -> int:
    """Rows an UPDATE or DELETE matched (Session.execute is typed to return a Result; for DML it is a CursorResult)."""
    return cast("CursorResult[Any]", res).rowcount
