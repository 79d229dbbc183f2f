"""Run the bundled Alembic migrations programmatically (no alembic.ini)."""

from __future__ import annotations

from pathlib import Path

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"


def alembic_config(db_url: str):  # -> alembic.config.Config
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", db_url.replace("%", "%%"))
    return cfg


MIGRATION_LOCK = 0x70687973696F  # "physio": the PostgreSQL advisory lock held while migrating


def upgrade(db_url: str, revision: str = "head") -> None:
    """Bring the database at ``db_url`` to ``revision`` (creating the SQLite file if needed).

    On PostgreSQL the migration holds an advisory lock, so several servers started at once migrate one after the
    other (the later ones find the schema at head and do nothing). SQLite serialises writers by itself.
    """
    from alembic import command

    from physiopose.service.db.backend import is_postgres, make_engine

    cfg = alembic_config(db_url)
    if not is_postgres(db_url):
        command.upgrade(cfg, revision)
        return
    from sqlalchemy import text

    engine = make_engine(db_url, pool_size=1, max_overflow=0)
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": MIGRATION_LOCK})
            conn.commit()
            try:
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, revision)
                conn.commit()
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": MIGRATION_LOCK})
                conn.commit()
    finally:
        engine.dispose()


def current_revision(db_url: str) -> str | None:
    from alembic.runtime.migration import MigrationContext

    from physiopose.service.db.backend import make_engine

    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()


def head_revision() -> str | None:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
